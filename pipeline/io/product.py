"""Writers of the two products, exactly as ICD section 5 lays them out."""

from __future__ import annotations

import json

import numpy as np

from pipeline import __version__
from pipeline.flags import flag_attributes
from pipeline.io.h5 import H5Writer, write_h5
from pipeline.products import orbit_time_utc
from pipeline.timebase import ProductEpoch, gps_week_start_iso

PRODUCT_VERSION = "1.1"

#: groups of ``baseline.h5`` that hold a hard link ``<group>/time_utc`` to ``/pulse/time_utc``, so
#: that a CF reader opening any one group has the pulse coordinate (xarray opens one group at a time)
_PULSE_GROUPS = ("antenna1", "antenna2", "baseline", "quality")

_BASELINE_META = {
    "/antenna1/position_ecef": ("m", "antenna 1 origin in WGS84 ECEF"),
    "/antenna2/position_ecef": ("m", "antenna 2 origin in WGS84 ECEF"),
    "/antenna1/position_body": ("m", "antenna 1 origin in the POS body frame (FRD)"),
    "/antenna2/position_body": ("m", "antenna 2 origin in the POS body frame (FRD)"),
    "/antenna1/attitude_body": ("1", "quaternion [x, y, z, w] of R_body_ant1"),
    "/antenna2/attitude_body": ("1", "quaternion [x, y, z, w] of R_body_ant2"),
    "/antenna1/attitude_ned": ("1", "quaternion [x, y, z, w] of R_ned_ant1"),
    "/antenna2/attitude_ned": ("1", "quaternion [x, y, z, w] of R_ned_ant2"),
    "/antenna1/position_body_sigma": ("m", "one-sigma of position_body per axis (not in the ICD; this pipeline's)"),
    "/antenna2/position_body_sigma": ("m", "one-sigma of position_body per axis (not in the ICD; this pipeline's)"),
    "/antenna1/attitude_body_sigma": (
        "rad",
        "one-sigma per body axis of the small rotation error of R_body_ant1, applied on the left (not in the ICD; this pipeline's)",
    ),
    "/antenna2/attitude_body_sigma": (
        "rad",
        "one-sigma per body axis of the small rotation error of R_body_ant2, applied on the left (not in the ICD; this pipeline's)",
    ),
    "/baseline/vector_body": ("m", "p_body_ant2 - p_body_ant1"),
    "/baseline/vector_ned": ("m", "baseline vector in the NED frame at the body origin"),
    "/baseline/length": ("m", "norm of the baseline vector"),
    "/baseline/roll_angle": (
        "rad",
        "atan2(-B_down, B_cross), B_cross horizontal perpendicular to the true heading, positive right; positive when antenna 2 is higher",
    ),
    "/baseline/length_sigma": ("m", "one-sigma uncertainty of the baseline length"),
    "/baseline/roll_angle_sigma": ("rad", "one-sigma uncertainty of the roll angle"),
    "/baseline/height_error": (
        "m",
        "predicted height error from the baseline uncertainty, paper eqs (9), (10), root-sum-square",
    ),
}


def root_attributes(flight_id: str, gps_week: int, provenance: dict) -> dict:
    """ICD root attributes. ``provenance`` must be JSON-serialisable and deterministic."""
    return {
        "Conventions": "CF-1.8",
        "product_version": PRODUCT_VERSION,
        "software_version": __version__,
        "flight_id": flight_id,
        "gps_week": np.int64(gps_week),
        "provenance": json.dumps(provenance, sort_keys=True, separators=(",", ":")),
    }


def write_baseline(path, arrays: dict, t_gps_s, index, gps_week: int, root_attrs: dict, epoch: ProductEpoch) -> None:
    """``baseline.h5``: ``arrays`` from :func:`pipeline.products.baseline_at` (one block)."""
    t = np.asarray(t_gps_s, np.float64)
    write_baseline_blocks(path, t.size, [(0, t, index, arrays)], gps_week, root_attrs, epoch)


def _baseline_layout(n: int, gps_week: int, epoch: ProductEpoch) -> dict:
    """Name -> (dtype, shape, attrs) of every dataset of ``baseline.h5`` with n pulses."""
    cols = {
        "position_ecef": 3,
        "position_body": 3,
        "attitude_body": 4,
        "attitude_ned": 4,
        "position_body_sigma": 3,
        "attitude_body_sigma": 3,
        "vector_body": 3,
        "vector_ned": 3,
    }
    week_start = gps_week_start_iso(gps_week)
    out = {
        # not a CF "since" string on purpose: CF readers would decode it as UTC, 18 s off
        "/pulse/time": (
            np.float64,
            (n,),
            {
                "units": "s",
                "time_scale": "GPS",
                "gps_week": np.int64(gps_week),
                "reference_epoch": week_start,
                "description": f"radar pulse transmit time: GPS seconds since the start of GPS week {gps_week} "
                f"({week_start} in the GPS time scale); the same instants in UTC are time_utc",
            },
        ),
        "/pulse/time_utc": (
            np.float64,
            (n,),
            {
                "units": epoch.units,
                "calendar": "standard",
                "time_scale": "UTC",
                "description": "radar pulse transmit time in UTC, seconds since the epoch of trajectories.h5 "
                "(leap seconds applied): the coordinate of the pulse dimension",
            },
        ),
        "/pulse/index": (np.int64, (n,), {"units": "1", "description": "pulse index from the pulses file"}),
    }
    for name, (units, desc) in _BASELINE_META.items():
        c = cols.get(name.rsplit("/", 1)[1])
        out[name] = (np.float64, (n,) if c is None else (n, c), {"units": units, "description": desc})
    out["/quality/valid"] = (
        np.bool_,
        (n,),
        {
            "units": "1",
            "description": "false where any input needed for the pulse is missing or unusable; then every float in the row is NaN",
        },
    )
    out["/quality/flags"] = (
        np.uint32,
        (n,),
        {"units": "1", "description": "bit mask of reasons, see the bit_* attributes", **flag_attributes()},
    )
    return out


def write_baseline_blocks(path, n: int, blocks, gps_week: int, root_attrs: dict, epoch: ProductEpoch) -> None:
    """``baseline.h5`` with ``n`` pulses from ``blocks``: ``(start, t, index, arrays)`` with
    ``arrays`` from :func:`pipeline.products.baseline_at` for those pulses, in any order,
    together covering every row once. Memory is one block's; the file appears (atomically)
    only once every block is written, and only if all n rows were. ``epoch``: the UTC epoch
    shared with ``trajectories.h5`` (:func:`pipeline.timebase.product_epoch`)."""
    layout = _baseline_layout(n, gps_week, epoch)
    need = sum(np.dtype(dt).itemsize * int(np.prod(shape)) for dt, shape, _ in layout.values())
    with H5Writer(
        path,
        {**root_attrs, "title": "dynamic interferometric baseline per radar pulse"},
        need + 8192 * (len(layout) + 1),
    ) as w:
        for name, (dt, shape, attrs) in layout.items():
            w.create(name, shape, dt, attrs)
        done = 0
        for start, t, index, arrays in blocks:
            w.write("/pulse/time", start, np.asarray(t, np.float64))
            w.write("/pulse/time_utc", start, epoch.utc_s(t))
            w.write("/pulse/index", start, np.asarray(index, np.int64))
            for name, (dt, shape, _) in layout.items():
                if not name.startswith("/pulse/"):
                    a = np.asarray(arrays[name], dt)
                    if a.shape[1:] != shape[1:] or len(a) != len(t):
                        raise ValueError(
                            f"{name}: block at row {start} has shape {a.shape}, expected ({len(t)},) + {shape[1:]}"
                        )
                    w.write(name, start, a)
            done += len(t)
        if done != n:
            raise ValueError(f"{path}: {done} pulse rows written, expected {n}")
        # named dimensions for netCDF readers: rows are pulses, their coordinate is time_utc;
        # columns xyz or quaternion xyzw
        columns = {3: "xyz", 4: "xyzw"}
        rows = "/pulse/time_utc"
        w.set_dims(
            {name: (rows,) if len(shape) == 1 else (rows, columns[shape[1]]) for name, (_, shape, _) in layout.items()}
        )
        w.set_links({f"/{g}/time_utc": rows for g in _PULSE_GROUPS})


def write_trajectories(path, traj: dict, grid, epoch: ProductEpoch, root_attrs: dict) -> None:
    """``trajectories.h5``: ISCE3/NISAR-style orbit and attitude groups per antenna.

    ``traj`` from :func:`pipeline.products.trajectories_at` on ``grid``
    (:func:`pipeline.products.pos_grid`); times are seconds since ``epoch``.
    """
    ds = {}
    for k in (1, 2):
        tr = traj[k]
        t = orbit_time_utc(grid, tr, epoch.offset_s)
        tattrs = {
            "units": epoch.units,
            "calendar": "standard",
            "time_scale": "UTC",
            "description": f"POS epochs while antenna {k} was measured: UTC seconds since the epoch "
            f"(leap seconds applied), exactly time[0] + k * {grid.dt_s!r} s",
        }
        o, a = f"/antenna{k}/orbit", f"/antenna{k}/attitude"
        ds[f"{o}/time"] = (t, tattrs)
        ds[f"{o}/position"] = (
            tr["position"],
            {"units": "m", "description": f"antenna {k} origin in WGS84 ECEF; NaN without a valid measurement"},
        )
        ds[f"{o}/velocity"] = (
            tr["velocity"],
            {
                "units": "m/s",
                "description": f"antenna {k} origin velocity in ECEF (derivative of a cubic spline through the positions)",
            },
        )
        ds[f"{o}/orbitType"] = (np.bytes_("Custom"), {"description": "orbit product type, as NISAR products: Custom"})
        ds[f"{o}/interpMethod"] = (
            np.bytes_("Hermite"),
            {"description": "orbit interpolation method: Hermite (from position and velocity)"},
        )
        ds[f"{a}/time"] = (t, tattrs)
        q = tr["quat_xyzw"][:, [3, 0, 1, 2]]
        ds[f"{a}/quaternions"] = (
            q,
            {
                "units": "1",
                "description": (
                    f"quaternion (w, x, y, z), scalar first, of R_ecef_ant{k}: the ant{k} frame's axes are those of "
                    f"the calibration's T_tgt_ant of ant{k}, not a radar antenna frame (docs/products.md)"
                ),
            },
        )
    dims = {}
    for k in (1, 2):
        o, a = f"/antenna{k}/orbit", f"/antenna{k}/attitude"
        dims.update(
            {
                f"{o}/time": (f"{o}/time",),
                f"{o}/position": (f"{o}/time", "xyz"),
                f"{o}/velocity": (f"{o}/time", "xyz"),
                f"{a}/time": (f"{a}/time",),
                f"{a}/quaternions": (f"{a}/time", "wxyz"),
            }
        )
    write_h5(path, ds, {**root_attrs, "title": "antenna trajectories at the POS epochs"}, dims)
