"""The processing plan of one flight (its run context, :mod:`pipeline.workflow.context`):
validated config and calibration, time chunks, input files, and the checks made before any job.

Chunks partition the camera stamps into half-open windows ``[start_ns, stop_ns)`` on a grid of
``processing.chunk_seconds`` anchored at the Unix epoch, so the same frame always falls in the
same chunk whatever the flight. Within a chunk the tracker restarts at every multiple of
``processing.track_reset_s`` (chunk_seconds must be a multiple of it), so a frame's result does
not depend on where the chunks begin: a chunked run equals the unchunked run bit for bit.
"""

from __future__ import annotations

import os
from pathlib import Path

from pipeline.errors import InputError
from pipeline.io.checks import TOPIC_TYPES, check_topics, recording_error, topic_problems  # noqa: F401 (plan.*)
from pipeline.io.config import OUTPUT_NAMES, config_dir, flight_from_dict, read_calibration, read_yaml
from pipeline.workflow.context import BAG_DATA_SUFFIXES, RunContext, bag_files  # noqa: F401 (re-exported)

NS = 1_000_000_000
#: Margin around the bags' receive-time span when planning chunks (receive time lags stamps).
SPAN_MARGIN_NS = 2 * NS
#: Most time chunks of one side (one measure_frames job each): far more jobs than any flight
#: needs (a 4 h flight in 60 s chunks has 240); beyond it Snakemake's DAG alone takes minutes.
MAX_CHUNKS = 10_000
#: The lock file of a run in its output_dir (see `lock_output_dir`).
LOCK_NAME = ".insar-baseline.lock"


def frame_span_ns(flight, receive_span_ns) -> tuple[int, int]:
    """Span of header stamps the chunks must cover: the image stamps' own span where it can
    be read cheaply (indexed MCAP: the first and last seconds' stamps), otherwise the receive
    span widened by SPAN_MARGIN_NS on both sides (then chunks at the ends may hold no frame)."""
    from pipeline.io.bags import image_stamp_span_ns

    topics = [flight.topics[s].image for s in sorted(flight.topics)]
    try:
        span = image_stamp_span_ns(flight.bags, topics, receive_span_ns)
    except Exception:  # a damaged recording: the job that reads it reports where, with the stamp
        span = None
    if span is None:
        return receive_span_ns[0] - SPAN_MARGIN_NS, receive_span_ns[1] + SPAN_MARGIN_NS
    return span


def check_output_dir(flight, config_path) -> None:
    """``output_dir`` must be (or be creatable as) a writable directory, checked before any job.

    Checks the nearest existing ancestor with ``os.access`` (no side effect: nothing is
    created at parse time). Root passes permission bits but not a read-only file system.
    A full disk is only found when a job writes; see docs/faults.md.
    """
    out = Path(flight.output_dir)
    value = flight.raw.get("output_dir", str(out))
    p = out
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise InputError(
            config_path, "output_dir", value, f"{p} exists and is not a directory", "choose another output_dir"
        )
    if not os.access(p, os.W_OK | os.X_OK):
        what = "is not writable" if p == out else f"cannot be created: {p} is not writable"
        raise InputError(
            config_path,
            "output_dir",
            value,
            f"{out} {what}",
            "choose a writable output_dir or fix its permissions / mount",
        )


def check_output_links(flight, config_path) -> None:
    """No symbolic link where the run writes inside ``output_dir``: a link planted at
    ``benchmarks/<rule>.tsv`` (written by Snakemake itself), ``logs/``, ``work/``, ``report/``,
    a product or the lock file would make the run write its target, outside output_dir.
    ``output_dir`` itself may be a link (the run then writes inside its target)."""
    out = Path(flight.output_dir)
    value = flight.raw.get("output_dir", str(out))
    found = []
    for name in (*OUTPUT_NAMES, LOCK_NAME):
        p = out / name
        if p.is_symlink():
            found.append(p)
        elif p.is_dir():
            for root, dirs, files in os.walk(p):
                found += [Path(root) / n for n in dirs + files if (Path(root) / n).is_symlink()]
    if found:
        more = f" and {len(found) - 1} more" if len(found) > 1 else ""
        raise InputError(
            config_path,
            "output_dir",
            value,
            f"{found[0]} is a symbolic link (to {os.readlink(found[0])}){more}: the run "
            "would write through it, outside output_dir",
            "remove the links, or choose another output_dir",
        )


def output_dir_busy(output_dir) -> str | None:
    """Who holds the run lock of ``output_dir`` (a description), or None when it is free."""
    path = Path(output_dir) / LOCK_NAME
    if not path.is_file() or path.is_symlink():
        return None
    import fcntl

    try:
        f = open(path, encoding="utf-8")  # flock needs no write access
    except OSError:
        return None  # unreadable: the run itself will tell
    with f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return f.read().strip() or "another process"
        fcntl.flock(f, fcntl.LOCK_UN)
    return None


_HELD = []  # lock files held by this process, open until it exits


def lock_output_dir(flight, config_path, owner: str) -> None:
    """Take the run lock of ``output_dir`` for the life of this process, or raise.

    One output_dir, one run at a time, whatever the checkout: Snakemake's own lock lives in
    the working directory (``.snakemake/`` of one checkout), so a run from another checkout
    would remove this run's intermediates. The lock is an ``flock`` on
    ``<output_dir>/.insar-baseline.lock`` (released by the kernel when the process ends,
    kill -9 included); the file names its holder. Taken by the Snakemake process that runs
    the DAG (``onstart``), not by dry runs nor by the jobs.
    """
    import fcntl

    out = Path(flight.output_dir)
    value = flight.raw.get("output_dir", str(out))
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
    except OSError as err:
        raise InputError(
            config_path,
            "output_dir",
            value,
            f"cannot open the run lock {out / LOCK_NAME}: {err.strerror}",
            "fix its permissions, or choose another output_dir",
        ) from None
    f = os.fdopen(fd, "r+", encoding="utf-8")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = f.read().strip() or "another process"
        f.close()
        raise InputError(
            config_path,
            "output_dir",
            value,
            f"another run is using this output_dir ({holder})",
            "wait for it to end, or choose another output_dir",
        ) from None
    f.seek(0)
    f.truncate()
    f.write(owner + "\n")
    f.flush()
    _HELD.append(f)


def chunk_grid(start_ns: int, stop_ns: int, chunk_ns: int) -> tuple:
    """Grid-aligned chunks covering ``[start_ns, stop_ns]``."""
    k0 = start_ns // chunk_ns
    k1 = stop_ns // chunk_ns
    return tuple((k * chunk_ns, (k + 1) * chunk_ns) for k in range(k0, k1 + 1))


def check_leap_at(flight, config_path, stamp_ns: int) -> None:
    """A configured ``leap_seconds`` must be the table's at the recording's start (the config
    loader checks it against the GPS week; this is the check at the actual instant)."""
    from pipeline.timebase import LEAP_SECONDS_KNOWN_UNTIL, leap_seconds_for

    import datetime as dt

    if flight.leap_seconds_from_table or flight.processing.leap_seconds_override:
        return
    day = dt.datetime.fromtimestamp(stamp_ns // NS, dt.timezone.utc).date()
    if day < dt.date(1980, 1, 6) or day >= LEAP_SECONDS_KNOWN_UNTIL:
        return
    table = leap_seconds_for(int(stamp_ns))
    if table != flight.leap_seconds:
        raise InputError(
            config_path,
            "leap_seconds",
            flight.leap_seconds,
            f"GPS-UTC at the start of the recording ({day}) is {table} s by the table in pipeline/timebase.py",
            "remove leap_seconds to use the table, or, if the "
            "table is wrong, set processing.leap_seconds_override: true",
        )


def plan_from_file(config_path, snakemake_config: dict | None = None, repo_root=None) -> RunContext:
    """The plan of a flight config file, read with the project's loader (YAML 1.2 floats,
    duplicate keys, alias bombs: `pipeline.io.config.read_yaml`).

    ``snakemake_config`` (Snakemake's ``config``, parsed by Snakemake from the same file) must
    hold exactly what the file holds: ``--config`` overrides and further ``--configfile``s would
    otherwise be ignored silently.
    """
    config_path = Path(config_path)
    d = read_yaml(config_path, "flight config")
    if snakemake_config is not None:
        from snakemake.common.configfile import load_configfile

        own = load_configfile(str(config_path))
        extra = sorted(k for k in set(own) | set(snakemake_config) if own.get(k, ...) != snakemake_config.get(k, ...))
        if extra:
            raise InputError(
                config_path,
                "snakemake config",
                extra,
                "differs from the flight config file (--config or a second --configfile): "
                "the flight config file is the whole configuration",
                "edit the flight config file instead",
            )
    return make_plan(d, config_path, repo_root=repo_root)


def make_plan(config: dict, config_path, repo_root=None) -> RunContext:
    """Validate the flight config (and its calibration) and plan the chunks: the run context.

    ``config``: the flight config as read by :func:`pipeline.io.config.read_yaml` (use
    :func:`plan_from_file`); ``repo_root``: where a relative output_dir is (default: the current
    directory, as in the Snakemake run)."""
    config_path = Path(config_path)
    repo_root = Path.cwd() if repo_root is None else Path(repo_root)
    flight = flight_from_dict(config, file=config_path, base_dir=config_dir(config_path), repo_root=repo_root)
    calibration_raw, _ = read_calibration(flight.calibration)  # fail now, before any job starts
    check_output_dir(flight, config_path)
    check_output_links(flight, config_path)
    p = flight.processing
    chunk_ns = int(round(p.chunk_seconds * NS))
    reset_ns = int(round(p.track_reset_s * NS))
    if chunk_ns % reset_ns:
        raise InputError(
            config_path,
            "processing.chunk_seconds",
            p.chunk_seconds,
            f"must be a multiple of processing.track_reset_s = {p.track_reset_s}",
        )
    from pipeline.io.bags import bag_span_ns

    start, stop = bag_span_ns(flight.bags)
    check_leap_at(flight, config_path, start)
    check_topics(flight, config_path)
    span = frame_span_ns(flight, (start, stop))
    n_chunks = span[1] // chunk_ns - span[0] // chunk_ns + 1
    if n_chunks > MAX_CHUNKS:
        raise InputError(
            config_path,
            "processing.chunk_seconds",
            p.chunk_seconds,
            f"cuts the {(span[1] - span[0]) / NS:.0f} s recording into {n_chunks} chunks "
            f"per side, more than {MAX_CHUNKS}",
            "choose a longer chunk_seconds",
        )
    chunks = chunk_grid(*span, chunk_ns)
    from pipeline.io.bags import compressed_ros1_parts

    return RunContext(
        str(config_path), str(repo_root), flight.raw, calibration_raw, chunks, tuple(compressed_ros1_parts(flight.bags))
    )
