"""Deterministic, atomic HDF5 writing.

Products must be byte-identical for identical inputs (ICD section 5) and never visible
half-written: every file is written to a temporary name in the same directory and renamed
into place with ``os.replace`` once complete. Object modification times are not stored
(``track_times=False``), attributes are written in sorted order and datasets in the order
given, so the bytes depend on the content only.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import h5py
import numpy as np


def _attrs(obj, attrs: dict) -> None:
    for k in sorted(attrs):
        v = attrs[k]
        obj.attrs[k] = v


def write_h5(path, datasets: dict, root_attrs: dict | None = None, dims: dict | None = None) -> None:
    """Write ``{"/group/name": (array, attrs)}`` atomically to ``path``.

    Parameters
    ----------
    datasets : ordered mapping of absolute dataset path -> (array, attribute dict)
    root_attrs : attributes of the root group
    dims : optional ``{"/group/name": ["dimname", ...]}``; the named dimension-scale datasets
        (which must be among `datasets`) are attached to each axis, so that netCDF readers
        (h5netcdf, xarray) see named dimensions.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with h5py.File(tmp, "w", libver=("earliest", "v110"), track_order=False) as f:
            _attrs(f, root_attrs or {})
            for name, (arr, attrs) in datasets.items():
                arr = np.asarray(arr)
                d = f.create_dataset(name, data=arr, track_times=False)
                _attrs(d, attrs)
            for name, dimnames in (dims or {}).items():
                for axis, dn in enumerate(dimnames):
                    if dn is None:
                        continue
                    scale = f[dn]
                    if not scale.is_scale:
                        scale.make_scale(Path(dn).name)
                    if name != dn:
                        f[name].dims[axis].attach_scale(scale)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; products are ordinary files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_h5(path) -> dict:
    """All datasets of a file as ``{"/group/name": array}`` (for intermediates and tests)."""
    out = {}
    with h5py.File(path, "r") as f:
        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out["/" + name] = obj[()]
        f.visititems(visit)
    return out
