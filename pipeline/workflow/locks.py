"""Snakemake's directory lock after a killed run (issue 13).

Snakemake locks the files of a run in ``<working dir>/.snakemake/locks/`` and removes the lock
when it ends; a run that is killed (kill -9, a lost node, a closed terminal) leaves it, and every
later run that touches those files stops with "Directory cannot be locked" until
``snakemake --unlock``. The lock files record no process, so a lock is known to be stale when no
Snakemake process is running in that working directory at all: then no live run holds any of
its locks. :func:`stale_locks` says so; ``insar-baseline run`` then unlocks before it starts.
"""

from __future__ import annotations

import os
from pathlib import Path


def lock_files(workdir) -> list[Path]:
    """The lock files of Snakemake in ``workdir`` (empty when there are none)."""
    d = Path(workdir) / ".snakemake" / "locks"
    return sorted(p for p in d.glob("*.lock") if p.is_file()) if d.is_dir() else []


def _snakemake_workdir(argv: list[str], cwd: str) -> str | None:
    """The working directory of a Snakemake command line, or None if it is not Snakemake."""
    if not argv:
        return None
    names = [os.path.basename(a) for a in argv[:3]]
    if not ("snakemake" in names or (len(argv) > 2 and argv[1] == "-m" and argv[2] == "snakemake")):
        return None
    d = None
    for i, a in enumerate(argv):
        if a in ("--directory", "-d") and i + 1 < len(argv):
            d = argv[i + 1]
        elif a.startswith("--directory="):
            d = a.split("=", 1)[1]
    return os.path.realpath(os.path.join(cwd, d) if d else cwd)


def live_snakemake(workdir) -> list[tuple[int, str]]:
    """Snakemake processes running in ``workdir`` on this machine: (pid, command line)."""
    want = os.path.realpath(workdir)
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit() or int(p.name) == os.getpid():
            continue
        try:
            argv = (p / "cmdline").read_bytes().split(b"\0")
            argv = [a.decode(errors="replace") for a in argv if a]
            cwd = os.readlink(p / "cwd")
        except OSError:  # gone, or not ours to read
            continue
        if _snakemake_workdir(argv, cwd) == want:
            out.append((int(p.name), " ".join(argv)))
    return out


def stale_locks(workdir) -> list[Path]:
    """Lock files in ``workdir`` that no live run can hold (none while Snakemake runs there)."""
    locks = lock_files(workdir)
    if not locks or live_snakemake(workdir):
        return []
    return locks
