# The default flight of `make demo`: the paper's camera (1600x1200, 7.4 um, 56.2 mm) at ~8 m,
# two 100 Hz cameras, 100 Hz laser range finders (0.1 mm), wing modes 1.3-9 Hz.
# Every key not given here takes its default from pipeline/sim/flight.py DEFAULTS
# (documented in docs/simulator.md).
scenario:
  flight_id: demo-001
  seed: 20261214
  start_utc: "2024-06-01T10:00:00"
  duration_s: 5.0
  bag: {format: ros2-mcap, parts: 2, encoding: mono8}
