"""Simulators: whole flights with their truth (:mod:`pipeline.sim.flight`)."""
