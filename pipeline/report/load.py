"""The report's inputs, read once: the product's metadata and calibration, then one pass per table.

The inputs are named by the caller (the rule ``write_report``, or `flight_inputs` for the
command line): nothing here looks for a file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from pipeline.report.accuracy import TruthMismatch
from pipeline.report.frames import SIDES, scan_frames
from pipeline.report.pulses import product_meta, scan_pulses


def flight_inputs(output_dir) -> dict:
    """The report's inputs in a processed flight's ``output_dir`` (the DAG's layout), as the
    keyword arguments of `pipeline.report.write_report` and `summary`: ``baseline``
    (``baseline.h5``, whether or not it exists) and ``frames`` (the sides whose
    ``work/<side>/frames.h5`` exists). The calibration is then the product's provenance."""
    out = Path(output_dir)
    frames = {s: out / "work" / s / "frames.h5" for s in SIDES}
    return {"baseline": out / "baseline.h5", "frames": {s: p for s, p in frames.items() if p.exists()}}


def calibration_of(prov: dict):
    """The calibration stored in the product's provenance (else the file its flight config
    names, if absolute): (Calibration or None, why not)."""
    from pipeline.io.config import calibration_from_dict, load_calibration

    try:
        return calibration_from_dict(prov["calibration"], file="<provenance calibration>"), None
    except Exception as err:  # noqa: BLE001 - fall back to the file, report why
        first = f"{type(err).__name__}: {err}"
    try:
        p = Path(prov["flight_config"]["calibration"])
        if p.is_absolute():
            return load_calibration(p), None
    except Exception as err:  # noqa: BLE001
        first += f"; {type(err).__name__}: {err}"
    return None, first


def load(baseline, frames=None, calibration=None, truth=None, plots=True) -> dict:
    """Everything the summary and the figures need, reduced block by block (bounded memory).

    baseline : path of ``baseline.h5``
    frames : {side: path of its ``frames.h5``}; a side not in it (or None) has no per-frame data
    calibration : path of the calibration file, or the calibration read ({side: SideCalibration},
        as `pipeline.io.config.load_calibration` returns it), or None: the product's provenance
    truth : path of the simulator's ``truth.h5``, or None
    """
    import h5py

    from pipeline.errors import InputError

    path = Path(baseline)
    if not path.exists():
        raise InputError(
            path,
            "baseline.h5",
            str(path),
            "product not found",
            fix="run the pipeline first, or give the flight's output_dir",
        )
    truth_path = None if truth is None else Path(truth)
    if truth_path is not None and not truth_path.exists():
        raise InputError(truth_path, "truth", str(truth_path), "truth file not found")
    frames = {s: Path(p) for s, p in (frames or {}).items() if p is not None}
    for s, p in frames.items():
        if s not in SIDES:
            raise ValueError(f"frames: unknown side {s!r} (expected {SIDES})")
        if not p.exists():
            raise InputError(p, "frames.h5", str(p), "per-frame table not found")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise InputError(path, "baseline.h5", str(path), f"cannot read HDF5: {err}") from None
    with f:
        attrs, bits = product_meta(f)
        for k in ("/pulse/time", "/quality/valid", "/quality/flags"):
            if k[1:] not in f:
                raise InputError(path, k, None, "dataset missing (ICD section 5)")
        try:
            prov = json.loads(attrs.get("provenance", "{}"))
        except json.JSONDecodeError:
            prov = {}
        if isinstance(calibration, (str, os.PathLike)):
            from pipeline.io.config import load_calibration

            calib, calib_err = load_calibration(Path(calibration)), None
        elif calibration is not None:  # already read (the run context's)
            calib, calib_err = calibration, None
        else:
            calib, calib_err = calibration_of(prov) if prov else (None, "no provenance attribute")
        g = None
        if truth_path is not None:
            try:
                g = h5py.File(truth_path, "r")
            except OSError as err:
                raise InputError(truth_path, "truth", str(truth_path), f"cannot read HDF5: {err}") from None
        try:
            P = scan_pulses(f, bits, g, plots)
        except TruthMismatch as err:
            raise InputError(truth_path, "truth", str(truth_path), f"cannot compare with the product: {err}") from None
        except OSError as err:
            raise InputError(path, "baseline.h5", str(path), f"cannot read HDF5: {err}") from None
        finally:
            if g is not None:
                g.close()
    scans = {s: scan_frames(frames[s], calib[s] if calib else None, P, plots) if s in frames else None for s in SIDES}
    fc = prov.get("flight_config", {}) if isinstance(prov, dict) else {}
    return {
        "P": P,
        "attrs": attrs,
        "bits": bits,
        "prov": prov,
        "calib": calib,
        "calib_err": calib_err,
        "frames": scans,
        "flight_config": fc,
    }
