"""The report's inputs, read once: the product's metadata and calibration, then one pass per table."""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.report.accuracy import TruthMismatch
from pipeline.report.frames import SIDES, scan_frames
from pipeline.report.pulses import product_meta, scan_pulses


def calibration_of(prov: dict):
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


def load(output_dir: Path, truth_path=None, plots=True) -> dict:
    """Everything the summary and the figures need, reduced block by block (bounded memory)."""
    import h5py

    from pipeline.errors import InputError

    path = output_dir / "baseline.h5"
    if not path.exists():
        raise InputError(path, "baseline.h5", str(path), "product not found",
                         fix="run the pipeline first, or give the flight's output_dir")
    if truth_path is not None:
        truth_path = Path(truth_path)
        if not truth_path.exists():
            raise InputError(truth_path, "truth", str(truth_path), "truth file not found")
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
            raise InputError(truth_path, "truth", str(truth_path),
                             f"cannot compare with the product: {err}") from None
        except OSError as err:
            raise InputError(path, "baseline.h5", str(path), f"cannot read HDF5: {err}") from None
        finally:
            if g is not None:
                g.close()
    frames = {}
    for s in SIDES:
        fp = output_dir / "work" / s / "frames.h5"
        frames[s] = scan_frames(fp, calib[s] if calib else None, P, plots) if fp.exists() else None
    fc = prov.get("flight_config", {}) if isinstance(prov, dict) else {}
    return {"P": P, "attrs": attrs, "bits": bits, "prov": prov, "calib": calib,
            "calib_err": calib_err, "frames": frames, "flight_config": fc}
