# A small, fast flight for the end-to-end tests: a 320x240 camera with a short lens.
scenario:
  flight_id: small
  seed: 7
  duration_s: 1.6
  bag: {format: ros2-sqlite3, parts: 1, encoding: mono8}
  camera: {width: 320, height: 240, fx: 1500.0, fy: 1500.0, cx: 160.3, cy: 119.6, rate_hz: 100.0}
  radar: {prf_hz: 500.0}
