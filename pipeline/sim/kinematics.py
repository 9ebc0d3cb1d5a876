"""Truth kinematics of a simulated flight: aircraft with turbulence, vibrating wings.

Everything here is an analytic function of GPS time ``t_gps_s`` so that the truth can be
evaluated exactly at frame, range, POS and pulse instants.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.frames import R_ecef_ned, R_ned_body, ecef2geodetic, geodetic2ecef


@dataclass(frozen=True)
class Mode:
    """One wing vibration mode: translation (m) and rotation (rad) amplitudes in ``body``."""

    freq_hz: float
    translation_m: tuple = (0.0, 0.0, 0.0)
    rotation_rad: tuple = (0.0, 0.0, 0.0)
    phase_rad: float = 0.0


@dataclass(frozen=True)
class Aircraft:
    """Straight flight along ``heading_rad`` at ``speed_mps`` with sinusoidal turbulence."""

    lat0_rad: float
    lon0_rad: float
    alt0_m: float
    heading_rad: float
    speed_mps: float
    t0_gps_s: float
    turbulence: tuple = ()  # Modes: translation -> NED offsets, rotation -> (roll, pitch, yaw)

    def _sum(self, t, attr):
        out = np.zeros((np.size(t), 3))
        for m in self.turbulence:
            out += np.outer(np.sin(2 * np.pi * m.freq_hz * (t - self.t0_gps_s) + m.phase_rad), getattr(m, attr))
        return out

    def state(self, t_gps_s):
        """Body origin in ECEF (N, 3) m, geodetic (lat, lon, alt), and roll, pitch, heading (rad)."""
        t = np.atleast_1d(np.asarray(t_gps_s, float))
        along = self.speed_mps * (t - self.t0_gps_s)
        ned = np.stack(
            [along * np.cos(self.heading_rad), along * np.sin(self.heading_rad), np.zeros_like(t)], -1
        ) + self._sum(t, "translation_m")
        p0 = geodetic2ecef(self.lat0_rad, self.lon0_rad, self.alt0_m)
        p_ecef = p0 + R_ecef_ned(self.lat0_rad, self.lon0_rad).apply(ned)
        lat, lon, alt = ecef2geodetic(p_ecef)
        att = self._sum(t, "rotation_rad")
        heading = np.angle(np.exp(1j * (self.heading_rad + att[:, 2])))
        return p_ecef, lat, lon, alt, att[:, 0], att[:, 1], heading


@dataclass(frozen=True)
class Wing:
    """Nominal pose of a target in ``body`` plus vibration modes applied in ``body``."""

    R_body_tgt0: Rotation
    t_body_tgt0: np.ndarray
    modes: tuple = field(default_factory=tuple)

    def pose(self, t_gps_s, t0_gps_s):
        """``R_body_tgt`` (Rotation of N) and ``t_body_tgt`` (N, 3) at the given times."""
        t = np.atleast_1d(np.asarray(t_gps_s, float)) - t0_gps_s
        dt = np.zeros((t.size, 3))
        dr = np.zeros((t.size, 3))
        for m in self.modes:
            s = np.sin(2 * np.pi * m.freq_hz * t + m.phase_rad)
            dt += np.outer(s, m.translation_m)
            dr += np.outer(s, m.rotation_rad)
        return Rotation.from_rotvec(dr) * self.R_body_tgt0, self.t_body_tgt0 + dt


def R_ecef_body(lat, lon, roll, pitch, heading) -> Rotation:
    """Body attitude in ECEF from geodetic position and POS attitude."""
    return R_ecef_ned(lat, lon) * R_ned_body(roll, pitch, heading)
