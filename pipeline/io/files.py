"""Writing files inside a run's output_dir without following symbolic links.

Every text file the pipeline writes itself (logs, the report, the hashes, the demo's accuracy)
goes through `open_write`: ``O_NOFOLLOW`` refuses a symbolic link planted at the name, so no
file outside output_dir is written through a link inside it. HDF5 files are written to a new
temporary (``mkstemp``, ``O_EXCL``) and renamed, which replaces a link rather than following
it. Links in the folders of output_dir (and at the files Snakemake writes itself, the
benchmarks) are refused before any job: `pipeline.workflow.plan.check_output_links`.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["open_write", "write_text"]


def open_write(path, mode: str = "w", encoding: str | None = "utf-8"):
    """``open(path, mode)`` for writing (``"w"``, ``"wb"``, ``"a"``), refusing a symbolic link.

    Raises
    ------
    OSError
        ``ELOOP`` (with the path named) when ``path`` is a symbolic link.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC
    flags |= os.O_APPEND if mode.startswith("a") else os.O_TRUNC
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as err:
        if Path(path).is_symlink():
            raise OSError(
                err.errno, f"refusing to write {path}: it is a symbolic link (to {os.readlink(path)})"
            ) from None
        raise
    return os.fdopen(fd, mode, encoding=None if "b" in mode else encoding)


def write_text(path, text: str) -> None:
    """`pathlib.Path.write_text` through `open_write`."""
    with open_write(path) as f:
        f.write(text)
