"""Deterministic, atomic HDF5 writing.

Products must be byte-identical for identical inputs (ICD section 5) and never visible
half-written: every file is written to a temporary name in the same directory and renamed
into place with ``os.replace`` once complete; on any error (disk full included) the temporary
is removed, and temporaries left by a killed writer are removed by the next write of the file.
Object modification times are not stored (``track_times=False``), attributes are written in sorted order and datasets in the order
given, so the bytes depend on the content only.
"""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np


def _attrs(obj, attrs: dict) -> None:
    for k in sorted(attrs):
        v = attrs[k]
        obj.attrs[k] = v


#: netCDF-4's marker of a dimension that is not also a variable (read by h5netcdf and xarray).
_PURE_DIM = "This is a netCDF dimension but not a netCDF variable."


def write_h5(path, datasets: dict, root_attrs: dict | None = None, dims: dict | None = None) -> None:
    """Write ``{"/group/name": (array, attrs)}`` atomically to ``path``.

    Parameters
    ----------
    datasets : ordered mapping of absolute dataset path -> (array, attribute dict)
    root_attrs : attributes of the root group
    dims : optional ``{"/group/name": (dim, ...)}``, one entry per axis, so that netCDF readers
        (h5netcdf, xarray) see named dimensions. A ``dim`` starting with ``/`` is a dataset of
        `datasets` used as the coordinate of that axis (it becomes a dimension scale named after
        itself); any other name is a dimension without coordinate, created once at the root
        (visible from every group) with the axis length.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # temporaries of this file left by a killed writer (kill -9, power loss): only one job
    # writes a given output at a time (Snakemake), so they are nobody's
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        stale.unlink(missing_ok=True)
    # HDF5 cannot always fail cleanly when the disk fills up while it writes (errors in its
    # close path end the process without Python's cleanup), so the space is checked first
    need = sum(np.asarray(a).nbytes for a, _ in datasets.values()) + 8192 * (len(datasets) + 1) + (1 << 16)
    free = shutil.disk_usage(path.parent).free
    if free < need:
        raise OSError(errno.ENOSPC, f"cannot write {path}: No space left on device "
                      f"({free} bytes free, about {need} needed)")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w", libver=("earliest", "v110"), track_order=False) as f:
            _attrs(f, root_attrs or {})
            for name, (arr, attrs) in datasets.items():
                d = f.create_dataset(name, data=np.asarray(arr), track_times=False)
                _attrs(d, attrs)
            for name, dimnames in (dims or {}).items():
                d = f[name]
                for axis, dn in enumerate(dimnames):
                    if dn.startswith("/"):
                        scale = f[dn]
                        if not scale.is_scale:
                            scale.make_scale(Path(dn).name)
                        if dn == name:
                            continue
                    else:
                        if dn not in f:
                            n = d.shape[axis]
                            scale = f.create_dataset(dn, data=np.zeros(n, np.float32), track_times=False)
                            scale.make_scale(f"{_PURE_DIM}{n:10d}")
                        scale = f[dn]
                        if scale.shape[0] != d.shape[axis]:
                            raise ValueError(f"{name}: axis {axis} has length {d.shape[axis]}, "
                                             f"dimension {dn!r} has {scale.shape[0]}")
                    d.dims[axis].attach_scale(scale)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; products are ordinary files
        os.replace(tmp, path)
    except OSError as err:  # disk full, quota, read-only: say which file, leave nothing behind
        Path(tmp).unlink(missing_ok=True)
        raise OSError(err.errno, f"cannot write {path}: {err}") from err
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_h5(path) -> dict:
    """All datasets of a file as ``{"/group/name": array}`` (for intermediates and tests)."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and not str(obj.attrs.get("NAME", b"")).startswith(
                    ("b'" + _PURE_DIM, _PURE_DIM)):
                out["/" + name] = obj[()]
        f.visititems(visit)
    return out
