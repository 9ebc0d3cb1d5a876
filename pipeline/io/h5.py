"""Deterministic, atomic HDF5 writing.

Products must be byte-identical for identical inputs (ICD section 5) and never visible
half-written: every file is written to a temporary name in the same directory and renamed
into place with ``os.replace`` once complete; on any error (disk full included) the temporary
is removed, and temporaries left by a killed writer are removed by the next write of the file.
Object modification times are not stored (``track_times=False``), attributes are written in
sorted order and datasets in the order given, so the bytes depend on the content only.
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


class H5Writer:
    """An HDF5 file written atomically, its datasets created up front and filled in row blocks.

    ::

        with H5Writer(path, root_attrs, need_bytes=...) as w:
            w.create("/a", (n, 3), np.float64, {"units": "m"})
            for start, block in blocks:
                w.write("/a", start, block)
            w.set_dims({"/a": ("rows", "xyz")})

    The file appears at ``path`` (``os.replace``) only when the ``with`` block ends without an
    error; otherwise the temporary is removed. Datasets are contiguous and written in the same
    order for the same content, so the bytes depend on the content only.
    """

    def __init__(self, path, root_attrs: dict | None = None, need_bytes: int = 0):
        self.path = Path(path)
        self.root_attrs = root_attrs or {}
        self.need_bytes = int(need_bytes)
        self.dims: dict = {}
        self.links: dict = {}
        self._ds: dict = {}
        self._tmp = None
        self._f = None

    def __enter__(self) -> "H5Writer":
        path = self.path
        path.parent.mkdir(parents=True, exist_ok=True)
        # temporaries of this file left by a killed writer (kill -9, power loss): only one job
        # writes a given output at a time (Snakemake), so they are nobody's
        for stale in path.parent.glob(f".{path.name}.*.tmp"):
            stale.unlink(missing_ok=True)
        # HDF5 cannot always fail cleanly when the disk fills up while it writes (errors in its
        # close path end the process without Python's cleanup), so the space is checked first
        need = self.need_bytes + (1 << 16)
        free = shutil.disk_usage(path.parent).free
        if free < need:
            raise OSError(
                errno.ENOSPC, f"cannot write {path}: No space left on device ({free} bytes free, about {need} needed)"
            )
        fd, self._tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            self._f = h5py.File(self._tmp, "w", libver=("earliest", "v110"), track_order=False)
            _attrs(self._f, self.root_attrs)
        except BaseException:
            Path(self._tmp).unlink(missing_ok=True)
            raise
        return self

    def create(self, name: str, shape, dtype, attrs: dict | None = None, data=None):
        """A dataset of ``shape`` and ``dtype`` (or holding ``data``) with its attributes."""
        if data is not None:
            d = self._f.create_dataset(name, data=np.asarray(data), track_times=False)
        else:
            d = self._f.create_dataset(name, shape=tuple(shape), dtype=dtype, track_times=False)
        _attrs(d, attrs or {})
        self._ds[name] = d
        return d

    def write(self, name: str, start: int, block) -> None:
        """Rows ``start .. start + len(block)`` of dataset ``name`` (created by :meth:`create`)."""
        d = self._ds[name]  # h5py's path lookup costs more than writing a block of 8192 rows
        block = np.ascontiguousarray(block, dtype=d.dtype)
        if len(block):
            d.write_direct(block, dest_sel=np.s_[start : start + len(block)])

    def set_dims(self, dims: dict) -> None:
        """Named dimensions for netCDF readers, attached at the end (see :func:`write_h5`)."""
        self.dims.update(dims)

    def set_links(self, links: dict) -> None:
        """``{"/new/name": "/existing/dataset"}``: HDF5 hard links (the same dataset under a second
        name, no copy), made at the end, after the dimensions."""
        self.links.update(links)

    def _attach_dims(self) -> None:
        f = self._f
        for name, dimnames in self.dims.items():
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
                        raise ValueError(
                            f"{name}: axis {axis} has length {d.shape[axis]}, dimension {dn!r} has {scale.shape[0]}"
                        )
                d.dims[axis].attach_scale(scale)

    def __exit__(self, exc_type, exc, tb) -> None:
        tmp, path = self._tmp, self.path
        try:
            if exc_type is None:
                self._attach_dims()
                for name in sorted(self.links):
                    self._f[name] = self._f[self.links[name]]
            self._f.close()
            if exc_type is not None:
                Path(tmp).unlink(missing_ok=True)
                if isinstance(exc, OSError):  # disk full while writing: say which file
                    raise OSError(exc.errno, f"cannot write {path}: {exc}") from exc
                return
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; products are ordinary files
            os.replace(tmp, path)
        except OSError as err:  # disk full, quota, read-only: say which file, leave nothing behind
            Path(tmp).unlink(missing_ok=True)
            if str(err).startswith(f"cannot write {path}"):
                raise
            raise OSError(err.errno, f"cannot write {path}: {err}") from err
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def write_h5(
    path, datasets: dict, root_attrs: dict | None = None, dims: dict | None = None, links: dict | None = None
) -> None:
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
    links : optional ``{"/new/name": "/existing/dataset"}`` hard links (:meth:`H5Writer.set_links`)
    """
    need = sum(np.asarray(a).nbytes for a, _ in datasets.values()) + 8192 * (len(datasets) + 1)
    with H5Writer(path, root_attrs, need) as w:
        for name, (arr, attrs) in datasets.items():
            w.create(name, None, None, attrs, data=arr)
        w.set_dims(dims or {})
        w.set_links(links or {})


def read_h5(path) -> dict:
    """All datasets of a file as ``{"/group/name": array}`` (for intermediates and tests); a
    dataset with several names (hard links) is there under each."""
    out = {}
    with h5py.File(path, "r") as f:

        def visit(name, link):
            obj = f[name]
            if isinstance(obj, h5py.Dataset) and not str(obj.attrs.get("NAME", b"")).startswith(
                ("b'" + _PURE_DIM, _PURE_DIM)
            ):
                out["/" + name] = obj[()]

        f.visititems_links(visit)
    return out
