"""Snakemake's directory lock after a killed run (issue 13).

Snakemake locks the files of a run in ``<working dir>/.snakemake/locks/`` (``N.input.lock``,
``N.output.lock``: one file name a line) and removes the lock when it ends; a run that is killed
(kill -9, a lost node, a closed terminal) leaves it, and every later run that touches those
files stops with "Directory cannot be locked" until ``snakemake --unlock``.

The lock files record no process. What tells a dead run's lock from a live one's is the run lock
of the output_dir (:func:`pipeline.workflow.plan.lock_output_dir`): every run holds an ``flock``
on ``<output_dir>/.insar-baseline.lock`` for its whole life, and the kernel releases it when the
process dies. So when that flock is free, no live run works in that output_dir, and every
Snakemake lock file naming a file inside it belongs to a run that is gone: :func:`stale_locks`
lists exactly those, and ``insar-baseline run`` removes them (and only them) before it starts.
The locks of a live run of another flight from the same checkout are left alone; ``snakemake
--unlock`` would remove every lock in the directory, theirs too.
"""

from __future__ import annotations

import os
from pathlib import Path


def lock_files(workdir) -> list[Path]:
    """The lock files of Snakemake in ``workdir`` (empty when there are none)."""
    d = Path(workdir) / ".snakemake" / "locks"
    return sorted(p for p in d.glob("*.lock") if p.is_file()) if d.is_dir() else []


def _inside(path: str, root: str) -> bool:
    return path == root or path.startswith(root + os.sep)


def stale_locks(workdir, output_dir) -> list[Path]:
    """The lock files in ``workdir`` that name a file inside ``output_dir``.

    Stale only if no live run holds the output_dir's run lock: the caller checks that first
    (:func:`pipeline.workflow.plan.output_dir_busy` is None)."""
    root = os.path.realpath(output_dir)
    out = []
    for lock in lock_files(workdir):
        try:
            names = lock.read_text(encoding="utf-8", errors="replace").splitlines()
        except OSError:  # removed meanwhile by the run that wrote it
            continue
        for name in names:
            name = name.strip()
            if name and _inside(os.path.realpath(os.path.join(workdir, name)), root):
                out.append(lock)
                break
    return out
