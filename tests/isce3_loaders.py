"""What ISCE3's HDF5 loaders of an orbit and an attitude check and do, re-implemented from its source.

isce3 is not on PyPI (conda-forge only), so the tests read the products the way it does with this
re-implementation. Source: isce-framework/isce3 @ e065414add5faaf0695864446b5bdfab88722666
(2024-10-15); every step cites its file and lines there:

- ``cxx/isce3/core/Serialization.h``: ``loadFromH5(IGroup&, Orbit&)`` 59-123 and
  ``loadFromH5(IGroup&, Attitude&)`` 217-236;
- ``cxx/isce3/io/Serialization.h``: ``getRefEpoch`` 268-295 (the epoch cut out of ``units``);
  ``cxx/isce3/io/IH5.cpp`` 373-400 (a string attribute or dataset must be a scalar; fixed or
  variable length, trailing NULs stripped);
- ``cxx/isce3/core/DateTime.h`` 165 (``TOL_SECONDS = 1e-9``), 170-172 (``ISOFMT8601``) and
  ``DateTime.cpp`` 272-280 (``DateTime + TimeDelta``), 337-349 (difference, ``isClose``),
  409-439 (``strptime``: the ISO 8601 regex must match the whole string);
- ``cxx/isce3/core/TimeDelta.cpp`` 17-63 (a double becomes whole seconds + a fraction in [0, 1));
- ``cxx/isce3/core/detail/BuildOrbit.cpp`` 11-46 (>= 2 state vectors, uniform spacing: every
  interval within 1e-9 s of the first; the orbit keeps first time + spacing + size);
- ``cxx/isce3/core/Linspace.h`` 56 (``time(i) = first + i * spacing``), ``Linspace.icc`` 77-89
  (``search``);
- ``cxx/isce3/core/detail/InterpolateOrbit.icc`` 11-109 (4-point Hermite from position and
  velocity), 157-193 (only the time span is checked; ``Orbit.h`` 26-31 border modes, the
  Python binding's default is ``Error``: ``python/extensions/pybind_isce3/core/Orbit.cpp`` 107-113);
- ``cxx/isce3/core/Quaternion.h`` 46-49 (every quaternion (w, x, y, z) normalised on construction);
- ``cxx/isce3/core/Attitude.cpp`` 11-50 (>= 2 samples, sizes equal, time strictly increasing),
  52-74 (interpolation: bounds check, ``lower_bound``, slerp);
- ``python/packages/isce3/core/serialization.py`` 20-74 (the Python twin: ``orbitType`` read as
  ``[...].tobytes().decode()``, so it must be a fixed-length string).
"""

from __future__ import annotations

import datetime as dt
import re

import numpy as np

#: DateTime.h 165
TOL_SECONDS = 1e-9
#: DateTime.h 170-172
ISOFMT8601 = r"[1-9][0-9]{3}-[0-1][0-9]-[0-3][0-9](|(T| )[0-2][0-9]:[0-5][0-9]:[0-6][0-9](|(\.|\:|\,)([0-9]*)))"


class Isce3Error(Exception):
    """What ISCE3 would throw (std::runtime_error, invalid_argument, InvalidArgument, ...)."""


def _read_str(ds) -> str:
    v = ds[()]
    return v.decode() if isinstance(v, bytes) else str(v)


def get_ref_epoch(dataset) -> dt.datetime:
    """io/Serialization.h 268-295 and DateTime.cpp 409-434: the epoch of ``units``."""
    if "units" not in dataset.attrs:  # dset.read(unitAttr, "units") throws without it
        raise Isce3Error(f"{dataset.name}: no units attribute")
    units = dataset.attrs["units"]
    units = units.decode() if isinstance(units, bytes) else units
    if not isinstance(units, str):
        raise Isce3Error(f"{dataset.name}: units is not a scalar string: {units!r}")
    utc_ref = ""
    pos = units.rfind("-")  # find_last_of('-')
    if pos != -1:
        utc_ref = units[pos - 7 : pos - 7 + 30].rstrip(" ")
    if not re.fullmatch(ISOFMT8601, utc_ref):  # std::regex_match: the whole string
        raise Isce3Error(f"ISO-8601 incompatible or bad value for datetime string! ({utc_ref!r} from {units!r})")
    if ":" not in utc_ref:
        utc_ref = utc_ref[:10] + "T00:00:00"
    s = utc_ref[:10] + "T" + utc_ref[11:19] + utc_ref[19:].replace(":", ".").replace(",", ".")
    return dt.datetime.fromisoformat(s)


def _split(t):
    """TimeDelta.cpp 17-35 (and DateTime + TimeDelta, DateTime.cpp 272-280, with an epoch of zero
    fraction): whole seconds and a fraction in [0, 1)."""
    t = np.asarray(t, np.float64)
    whole = np.floor(t)
    return whole.astype(np.int64), t - whole


def _delta(a, b):
    """DateTime.cpp 337-343 and TimeDelta::getTotalSeconds: (a - b) of two split times, s."""
    return (a[0] - b[0]).astype(np.float64) + (a[1] - b[1])


class Orbit:
    """isce3.core.Orbit as ``Orbit.load_from_h5`` builds it: epoch, first time, spacing, size."""

    def __init__(self, epoch, first, spacing, position, velocity, interp_method, orbit_type):
        self.reference_epoch, self.first, self.spacing = epoch, first, spacing
        self.position, self.velocity = position, velocity
        self.interp_method, self.type = interp_method, orbit_type

    @property
    def size(self) -> int:
        return len(self.position)

    def time(self, i):
        """Linspace.h 56: ``first + i * spacing`` (not the stored times)."""
        return self.first + np.asarray(i) * self.spacing

    @property
    def start_time(self):
        return self.first

    @property
    def end_time(self):
        return self.time(self.size - 1)

    @staticmethod
    def load_from_h5(group) -> "Orbit":
        """Serialization.h 59-123."""
        time_ds, pos_ds, vel_ds = group["time"], group["position"], group["velocity"]
        if time_ds.ndim != 1 or pos_ds.ndim != 2 or vel_ds.ndim != 2:  # 67-73
            raise Isce3Error("unexpected orbit state vector dims")
        if pos_ds.shape[1] != 3 or vel_ds.shape[1] != 3:  # 74-76
            raise Isce3Error("unexpected orbit position/velocity vector size")
        size = time_ds.shape[0]
        if pos_ds.shape[0] != size or vel_ds.shape[0] != size:  # 77-80
            raise Isce3Error("mismatched orbit state vector component sizes")
        time = time_ds[()].astype(np.float64)  # 83-88: read as double
        pos, vel = pos_ds[()].astype(np.float64), vel_ds[()].astype(np.float64)
        epoch = get_ref_epoch(time_ds)  # 91
        dts = _split(time)  # 94-99: epoch + TimeDelta(time[i])
        # BuildOrbit.cpp 21-40: at least two, uniformly spaced within TOL_SECONDS of the first interval
        if size < 2:
            raise Isce3Error("at least two state vectors are required")
        spacing = float(_delta(_split(time[1]), _split(time[0])))
        d = _delta((dts[0][1:], dts[1][1:]), (dts[0][:-1], dts[1][:-1])) - spacing
        bad = np.flatnonzero(~(np.abs(d) < TOL_SECONDS))
        if bad.size:
            i = int(bad[0])
            raise Isce3Error(
                f"non-uniform spacing between state vectors encountered - interval between "
                f"state vector at position {i} and state vector at position {i + 1} is "
                f"{time[i + 1] - time[i]:f} s, expected {spacing:f} s"
            )
        first = float(_delta(_split(time[0]), _split(0.0)))  # BuildOrbit.cpp 43-45
        method = "Hermite"  # 101-115
        if "interpMethod" in group:
            method = _read_str(group["interpMethod"])
        if method not in ("Hermite", "Legendre"):
            raise Isce3Error(f"unexpected orbit interpolation method '{method}'")
        orbit_type = _read_str(group["orbitType"]) if "orbitType" in group else "Undefined"  # 117-121
        # the Python twin reads orbitType as raw bytes (serialization.py 41-44)
        if "orbitType" in group:
            group["orbitType"][...].tobytes().decode().rstrip("\x00")
        return Orbit(epoch, first, spacing, pos, vel, method, orbit_type)

    def interpolate(self, t, border="error"):
        """InterpolateOrbit.icc 157-193 and 11-109 (Hermite), vectorised over ``t``.

        ``border="error"`` (the Python binding's default) raises outside the span; ``"fillnan"``
        returns NaN there. Inside the span nothing else is checked: NaN rows give NaN.
        """
        if self.interp_method != "Hermite":
            raise NotImplementedError("only the Hermite method is re-implemented")
        t = np.atleast_1d(np.asarray(t, np.float64))
        n = self.size
        if n < 4:  # minStateVecs(Hermite)
            raise Isce3Error("OrbitInterpSizeError")
        out = (t < self.start_time) | (t > self.end_time)
        if out.any() and border == "error":
            raise Isce3Error(f"OrbitInterpDomainError: {t[out][0]!r} outside [{self.start_time!r}, {self.end_time!r}]")
        # Linspace.icc 77-89: search; InterpolateOrbit.icc 18-19
        search = np.where(
            t < self.start_time,
            0,
            np.where(t > self.end_time, n, ((t - self.first) / self.spacing + 1).astype(np.int64)),
        )
        idx = np.clip(search - 2, 0, n - 4)
        ti = self.time(idx[:, None] + np.arange(4))  # (M, 4)
        f1 = t[:, None] - ti
        inv = np.zeros((t.size, 4, 4))
        for i in range(4):
            for j in range(4):
                if i != j:
                    inv[:, i, j] = 1.0 / (ti[:, i] - ti[:, j])
        f0 = 1.0 - 2.0 * inv.sum(2) * (t[:, None] - ti)
        h = np.ones((t.size, 4))
        for i in range(4):
            for j in range(4):
                if j != i:
                    h[:, i] *= (t - ti[:, j]) / (ti[:, i] - ti[:, j])
        rows = idx[:, None] + np.arange(4)
        P, V = self.position[rows], self.velocity[rows]  # (M, 4, 3)
        pos = np.sum((h * h)[:, :, None] * (P * f0[:, :, None] + V * f1[:, :, None]), axis=1)
        hdot = np.zeros((t.size, 4))
        for i in range(4):
            for j in range(4):
                if j == i:
                    continue
                prod = 1.0 / (ti[:, i] - ti[:, j])
                for k in range(4):
                    if k not in (i, j):
                        prod = prod * (t - ti[:, k]) / (ti[:, i] - ti[:, k])
                hdot[:, i] += prod
        g1 = h + 2.0 * hdot * (t[:, None] - ti)
        g0 = 2.0 * (f0 * hdot - inv.sum(2) * h)
        vel = np.sum(h[:, :, None] * (P * g0[:, :, None] + V * g1[:, :, None]), axis=1)
        pos[out], vel[out] = np.nan, np.nan
        return pos, vel


class Attitude:
    """isce3.core.Attitude as ``Attitude.load_from_h5`` builds it."""

    def __init__(self, epoch, time, quaternions):
        self.reference_epoch, self.time, self.quaternions = epoch, time, quaternions

    @staticmethod
    def load_from_h5(group) -> "Attitude":
        """Serialization.h 217-236, Quaternion.h 46-49, Attitude.cpp 25-50."""
        epoch = get_ref_epoch(group["time"])
        time = group["time"][()].astype(np.float64).ravel()
        packed = group["quaternions"][()].astype(np.float64).ravel()  # read flattened
        n = packed.size // 4
        q = packed[: 4 * n].reshape(n, 4)  # rows of (w, x, y, z)
        with np.errstate(invalid="ignore"):
            q = q / np.linalg.norm(q, axis=1, keepdims=True)  # normalised on construction
        if time.size < 2:
            raise Isce3Error("Require at least two attitudes.")
        if time.size != n:
            raise Isce3Error("size mismatch")
        if not np.all(time[1:] > time[:-1]):
            raise Isce3Error("time must be strictly increasing")
        return Attitude(epoch, time, q)

    def interpolate(self, t):
        """Attitude.cpp 52-74: quaternion (w, x, y, z) at time ``t`` by slerp (scalar ``t``)."""
        n = self.time.size
        if t < self.time[0] or t > self.time[n - 1]:
            raise Isce3Error("time out of bounds")
        i = int(np.searchsorted(self.time[1 : n - 1], t, side="left")) + 1  # lower_bound(begin+1, end-1)
        tq = (t - self.time[i - 1]) / (self.time[i] - self.time[i - 1])
        q0, q1 = self.quaternions[i - 1], self.quaternions[i]
        return _slerp(q0, q1, tq)


def _slerp(q0, q1, s):
    """Eigen's ``QuaternionBase::slerp`` (Eigen/src/Geometry/Quaternion.h; isce3's Quaternion is an
    Eigen quaternion): shortest path, linear when nearly parallel. Rows (w, x, y, z)."""
    d = float(np.dot(q0, q1))
    a = abs(d)
    if a >= 1.0 - np.finfo(float).eps:
        w0, w1 = 1.0 - s, s
    else:
        th = np.arccos(a)
        w0, w1 = np.sin((1.0 - s) * th) / np.sin(th), np.sin(s * th) / np.sin(th)
    if d < 0:
        w1 = -w1
    return w0 * q0 + w1 * q1


class _Core:
    Orbit = Orbit
    Attitude = Attitude


#: stands in for ``import isce3`` where the docs' snippets are run (``isce3.core.Orbit`` etc.)
core = _Core()
