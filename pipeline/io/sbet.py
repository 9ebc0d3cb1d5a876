"""Applanix SBET trajectory files (ICD section 4).

A headerless binary file of records of 17 little-endian float64::

    0 time  1 latitude  2 longitude  3 altitude  4-6 x/y/z_velocity  7 roll  8 pitch
    9 platform_heading  10 wander_angle  11-13 x/y/z_acceleration  14-16 x/y/z_angular_rate

Only time, position and attitude are used. The velocity, acceleration and angular-rate
fields differ in frame between POS products, so they are never read into the result
(ICD section 4); `write_sbet` fills them with zeros.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline import frames as _frames
from pipeline.errors import InputError

__all__ = ["Sbet", "read_sbet", "write_sbet", "R_ned_body", "wrap_angle_rad", "SBET_FIELDS", "RECORD_BYTES"]

#: Field names of one SBET record, in file order.
SBET_FIELDS = (
    "time",
    "latitude",
    "longitude",
    "altitude",
    "x_velocity",
    "y_velocity",
    "z_velocity",
    "roll",
    "pitch",
    "platform_heading",
    "wander_angle",
    "x_acceleration",
    "y_acceleration",
    "z_acceleration",
    "x_angular_rate",
    "y_angular_rate",
    "z_angular_rate",
)
_N_FIELDS = len(SBET_FIELDS)
#: Bytes per record (17 float64).
RECORD_BYTES = 8 * _N_FIELDS
_COL = {name: i for i, name in enumerate(SBET_FIELDS)}
_USED = ("time", "latitude", "longitude", "altitude", "roll", "pitch", "platform_heading", "wander_angle")


@dataclass(frozen=True)
class Sbet:
    """SBET time, position and attitude, one row per record.

    Attributes
    ----------
    t_gps_s : (N,) float64
        GPS seconds since the start of the flight's GPS week, strictly increasing.
    lat_rad, lon_rad : (N,) float64
        Geodetic WGS84 latitude and longitude of the body origin, rad.
    alt_m : (N,) float64
        Height of the body origin above the WGS84 ellipsoid, m.
    roll_rad, pitch_rad : (N,) float64
        Attitude angles of body in NED, rad (see `R_ned_body`).
    heading_rad : (N,) float64
        True heading = platform_heading - wander_angle, wrapped to (-pi, pi], rad.
    """

    t_gps_s: np.ndarray
    lat_rad: np.ndarray
    lon_rad: np.ndarray
    alt_m: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    heading_rad: np.ndarray

    def __len__(self) -> int:
        return int(self.t_gps_s.shape[0])

    def R_ned_body(self) -> Rotation:
        """Attitude of every record as one `Rotation` of length N (see module `R_ned_body`)."""
        return R_ned_body(self.roll_rad, self.pitch_rad, self.heading_rad)


def wrap_angle_rad(angle_rad):
    """Wrap angles to (-pi, pi].

    Parameters
    ----------
    angle_rad : array_like
        Angles, rad.

    Returns
    -------
    numpy.ndarray
        The same angles in (-pi, pi], rad.
    """
    a = np.asarray(angle_rad, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi  # [-pi, pi)
    return np.where(w <= -np.pi, w + 2.0 * np.pi, w)


def R_ned_body(roll_rad, pitch_rad, heading_rad) -> Rotation:
    """Attitude ``R_ned_body = Rz(heading) @ Ry(pitch) @ Rx(roll)`` (ICD section 4, aerospace z-y-x).

    Parameters
    ----------
    roll_rad, pitch_rad, heading_rad : float or array_like (N,)
        Roll, pitch and true heading, rad.

    Returns
    -------
    scipy.spatial.transform.Rotation
        Maps body (FRD) coordinates into NED: ``p_ned = R_ned_body.apply(p_body)``.
    """
    # One source of truth for the convention: pipeline.frames (intrinsic 'ZYX').
    roll, pitch, heading = np.broadcast_arrays(
        np.asarray(roll_rad, float), np.asarray(pitch_rad, float), np.asarray(heading_rad, float)
    )
    return _frames.R_ned_body(roll, pitch, heading)


def _map_records(path: Path) -> np.ndarray:
    if not path.is_file():
        raise InputError(
            path, "file", str(path), "SBET file does not exist", fix="check the 'sbet' path in the flight config"
        )
    size = path.stat().st_size
    if size == 0:
        raise InputError(path, "file size", 0, "SBET file is empty")
    if size % RECORD_BYTES:
        raise InputError(
            path,
            "file size",
            size,
            f"not a multiple of the {RECORD_BYTES}-byte SBET record "
            f"({size // RECORD_BYTES} whole records + {size % RECORD_BYTES} bytes)",
            fix="file is truncated or not an SBET (17 little-endian float64 per record)",
        )
    return np.memmap(path, dtype="<f8", mode="r").reshape(-1, _N_FIELDS)


def _first_bad(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def read_sbet(path) -> Sbet:
    """Read and validate an SBET file.

    Parameters
    ----------
    path : str or path-like
        SBET file (17 little-endian float64 per record, no header).

    Returns
    -------
    Sbet
        Time, position and attitude; velocity, acceleration and rate fields are not read.

    Raises
    ------
    InputError
        Naming the file, the record and field (e.g. ``"record 12 latitude"``) and the
        value, for: a missing or empty file, a size that is not a multiple of 136 bytes,
        non-finite values in a used field, ``|latitude| > pi/2``, longitude outside
        ``[-2 pi, 2 pi]``, ``|roll| > pi``, ``|pitch| > pi/2``, and time that is not
        strictly increasing (the first offending record).
    """
    path = Path(path)
    rec = _map_records(path)

    cols = {name: np.array(rec[:, _COL[name]], dtype=np.float64) for name in _USED}
    del rec

    for name in _USED:
        i = _first_bad(~np.isfinite(cols[name]))
        if i is not None:
            raise InputError(path, f"record {i} {name}", float(cols[name][i]), "value is not finite")
    limits = (
        ("latitude", lambda v: np.abs(v) > np.pi / 2, "|latitude| > pi/2 rad"),
        ("longitude", lambda v: np.abs(v) > 2 * np.pi, "longitude outside [-2 pi, 2 pi] rad"),
        ("roll", lambda v: np.abs(v) > np.pi, "|roll| > pi rad"),
        ("pitch", lambda v: np.abs(v) > np.pi / 2, "|pitch| > pi/2 rad"),
    )
    for name, bad, what in limits:
        i = _first_bad(bad(cols[name]))
        if i is not None:
            raise InputError(path, f"record {i} {name}", float(cols[name][i]), f"{what}: not an SBET in radians?")
    t = cols["time"]
    i = _first_bad(np.diff(t) <= 0)
    if i is not None:
        k = i + 1
        kind = "repeats" if t[k] == t[i] else "goes backwards from"
        raise InputError(
            path,
            f"record {k} time",
            float(t[k]),
            f"time not strictly increasing: {kind} record {i} time {float(t[i])!r}",
        )

    return Sbet(
        t_gps_s=t,
        lat_rad=cols["latitude"],
        lon_rad=cols["longitude"],
        alt_m=cols["altitude"],
        roll_rad=cols["roll"],
        pitch_rad=cols["pitch"],
        heading_rad=wrap_angle_rad(cols["platform_heading"] - cols["wander_angle"]),
    )


def write_sbet(path, t_gps_s, lat, lon, alt, roll, pitch, heading, wander=0.0) -> None:
    """Write an SBET file (for the simulator and tests).

    Parameters
    ----------
    path : str or path-like
        Output file (overwritten).
    t_gps_s : (N,) float
        GPS seconds of week.
    lat, lon : (N,) float
        Geodetic latitude and longitude, rad.
    alt : (N,) float
        Ellipsoidal height, m.
    roll, pitch, heading : (N,) float
        Attitude, rad; `heading` is the true heading.
    wander : float or (N,) float, optional
        Wander angle, rad. ``platform_heading = heading + wander`` is stored, so that
        reading gives back `heading` (wrapped to (-pi, pi]).

    Notes
    -----
    Velocity, acceleration and angular-rate fields are written as zeros.
    """
    t = np.asarray(t_gps_s, dtype=np.float64)
    if t.ndim != 1:
        raise ValueError(f"t_gps_s: expected shape (N,), got {t.shape}")
    n = t.shape[0]
    rec = np.zeros((n, _N_FIELDS), dtype="<f8")

    def col(name, v):
        v = np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))
        rec[:, _COL[name]] = v

    col("time", t)
    col("latitude", lat)
    col("longitude", lon)
    col("altitude", alt)
    col("roll", roll)
    col("pitch", pitch)
    wander = np.broadcast_to(np.asarray(wander, dtype=np.float64), (n,))
    col("platform_heading", np.asarray(heading, dtype=np.float64) + wander)
    col("wander_angle", wander)
    rec.tofile(Path(path))
