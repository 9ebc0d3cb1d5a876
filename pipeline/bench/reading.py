"""Benchmark of reading the recording (issue 14), as ratios against named baselines in one run.

    python -m pipeline.bench.reading [--out outputs/bench] [--rtf-s 30] [--compressed-s 3]

Rows (each figure's baseline measured in the same run, on the same files):

* **real time**: a flight of ``--rtf-s`` seconds of two raw 100 Hz cameras (the paper's
  1600x1200 mono8), ROS 1 and MCAP, through the whole DAG on this machine's cores, in the page
  cache (the second of two runs back to back): flight seconds / wall seconds, and wall / one
  ``cat`` of the recording to /dev/null;
* **compressed**: a ``--compressed-s`` flight rewritten with bz2 and lz4 ROS 1 chunks (rosbags'
  writer, 768 KB chunks as ``rosbag record``): DAG wall / one decompressing read of every
  message with rosbags (``AnyReader.messages()``, each message touched);
* **disk**: the page cache dropped first (``echo 1 > /proc/sys/vm/drop_caches``, root), the
  bytes the DAG's processes read from storage (``getrusage(RUSAGE_CHILDREN).ru_inblock``, the
  Snakemake process and every job) / the recording's size. Skipped (reported) where the cache
  cannot be dropped.

Results go to ``<out>/reading.json`` and ``<out>/reading.md``; docs/performance.md has the
figures and the targets of issue 14.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import time
from pathlib import Path

from pipeline.bench.suite import flight, machine, run_dag

TARGETS = {"rtf": 3.0, "wall_over_cat": 4.0, "compressed_over_read": 1.5, "disk_over_size": 1.1}


def _config(cfg: Path) -> dict:
    from pipeline.io.config import read_yaml

    return read_yaml(cfg, "flight config")


def _bag_paths(cfg: Path) -> list[Path]:
    return [(cfg.parent / b).resolve() for b in _config(cfg)["bags"]]


def _files(paths) -> list[Path]:
    out = []
    for p in paths:
        out += sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    return out


def _size(paths) -> int:
    return sum(f.stat().st_size for f in _files(paths))


def compressed_variant(cfg: Path, compression: str, log=print) -> Path:
    """The flight ``cfg`` (ROS 1) with its bag rewritten with ``compression`` chunks."""
    from rosbags.rosbag1 import Reader, Writer

    (src,) = _bag_paths(cfg)
    d = cfg.parent.parent / f"{cfg.parent.name}-{compression}"
    dst = d / "raw" / "flight.bag"
    new = d / "flight.yaml"
    if not (d / "DONE").exists():
        shutil.rmtree(d, ignore_errors=True)
        dst.parent.mkdir(parents=True)
        t0 = time.perf_counter()
        with Reader(src) as rd:
            w = Writer(dst)
            w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
            w.open()
            conns = {
                c.id: w.add_connection(
                    c.topic,
                    c.msgtype,
                    msgdef=c.msgdef.data,
                    md5sum=c.digest,
                    callerid=c.ext.callerid,
                    latching=c.ext.latching,
                )
                for c in rd.connections
            }
            for c, t, raw in rd.messages():
                w.write(conns[c.id], t, raw)
            w.close()
        conf = _config(cfg)
        for key in ("sbet", "pulses", "calibration"):
            conf[key] = str((cfg.parent / conf[key]).resolve())
        conf["bags"] = [str(dst)]
        conf["output_dir"] = str(Path(conf["output_dir"]).parent / f"{Path(conf['output_dir']).name}-{compression}")
        import yaml

        new.write_text(yaml.safe_dump(conf, sort_keys=False))
        (d / "DONE").write_text("")
        log(f"  {compression}: {dst.stat().st_size / 1e9:.2f} GB in {time.perf_counter() - t0:.0f} s")
    return new


def decompressing_read_s(paths) -> float:
    """One decompressing read of every message with rosbags, each message touched."""
    from rosbags.highlevel import AnyReader

    t0 = time.perf_counter()
    n = 0
    with AnyReader(list(paths)) as r:
        for _, _, raw in r.messages():
            n += len(raw)
    return time.perf_counter() - t0


def cat_s(paths) -> float:
    t0 = time.perf_counter()
    subprocess.run(["cat", *map(str, _files(paths))], stdout=subprocess.DEVNULL, check=True)
    return time.perf_counter() - t0


def drop_caches() -> bool:
    try:
        os.sync()
        Path("/proc/sys/vm/drop_caches").write_text("1\n")
        return True
    except OSError:
        return False


def dag_disk_bytes(cfg: Path) -> float | None:
    """Bytes read from storage by a whole-DAG run with the page cache dropped first."""
    if not drop_caches():
        return None
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_inblock
    run_dag(cfg)
    return 512.0 * (resource.getrusage(resource.RUSAGE_CHILDREN).ru_inblock - before)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.reading", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="outputs/bench", type=Path)
    ap.add_argument("--rtf-s", type=float, default=30.0, help="flight length of the real-time rows")
    ap.add_argument("--compressed-s", type=float, default=3.0, help="flight length of the compressed rows")
    a = ap.parse_args(argv)
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    log = lambda s: print(s, flush=True)  # noqa: E731
    r = {"machine": machine(), "targets": TARGETS}
    for fmt in ("ros1", "ros2-mcap"):
        cfg = flight(out, a.rtf_s, 100.0, "mono8", log, fmt=fmt)
        paths = _bag_paths(cfg)
        size = _size(paths)
        runs = [run_dag(cfg) for _ in range(2)]  # the second in the page cache
        best = min(runs, key=lambda d: d["wall_s"])
        c = min(cat_s(paths) for _ in range(2))
        disk = dag_disk_bytes(cfg)
        r[f"rtf_{fmt}"] = {
            "flight_s": a.rtf_s,
            "gb": size / 1e9,
            "wall_s": best["wall_s"],
            "wall_s_all": [d["wall_s"] for d in runs],
            "cat_s": c,
            "rtf": a.rtf_s / best["wall_s"],
            "wall_over_cat": best["wall_s"] / c,
            "disk_bytes": disk,
            "disk_over_size": None if disk is None else disk / size,
            "rules": best["rules"],
        }
        log(
            f"{fmt} {a.rtf_s:g} s: wall {best['wall_s']:.1f} s ({a.rtf_s / best['wall_s']:.2f}x real time), "
            f"cat {c:.1f} s, disk {'n/a' if disk is None else f'{disk / size:.2f}'} x size"
        )
    base = flight(out, a.compressed_s, 100.0, "mono8", log, fmt="ros1")
    for comp in ("bz2", "lz4"):
        cfg = compressed_variant(base, comp, log)
        paths = _bag_paths(cfg)
        read = decompressing_read_s(paths)
        d = run_dag(cfg)
        r[f"compressed_{comp}"] = {
            "flight_s": a.compressed_s,
            "gb": _size(paths) / 1e9,
            "read_s": read,
            "wall_s": d["wall_s"],
            "ratio": d["wall_s"] / read,
            "rules": d["rules"],
        }
        log(
            f"{comp} {a.compressed_s:g} s: DAG {d['wall_s']:.1f} s, one decompressing read {read:.1f} s "
            f"-> {d['wall_s'] / read:.2f}"
        )
    (out / "reading.json").write_text(json.dumps(r, indent=1, default=float))
    (out / "reading.md").write_text(markdown(r))
    print(markdown(r))
    return 0


def markdown(r: dict) -> str:
    t = r["targets"]
    lines = ["| flight | figure | measured | target |", "|---|---|---|---|"]
    for fmt, name in (("ros1", "ROS 1"), ("ros2-mcap", "MCAP")):
        x = r[f"rtf_{fmt}"]
        lines.append(
            f"| {x['flight_s']:g} s, two raw 100 Hz cameras, {name} ({x['gb']:.1f} GB) | real-time factor | "
            f"{x['rtf']:.2f}x (wall {x['wall_s']:.1f} s) | >= {t['rtf']:g}x |"
        )
        lines.append(
            f"| same | wall / one cat | {x['wall_over_cat']:.2f} (cat {x['cat_s']:.1f} s) | <= {t['wall_over_cat']:g} |"
        )
        disk = (
            "not measured (page cache not droppable)" if x["disk_over_size"] is None else f"{x['disk_over_size']:.2f}"
        )
        lines.append(
            f"| same, page cache dropped | bytes read / recording size | {disk} | <= {t['disk_over_size']:g} |"
        )
    for comp in ("bz2", "lz4"):
        x = r[f"compressed_{comp}"]
        lines.append(
            f"| {x['flight_s']:g} s, ROS 1 {comp} ({x['gb']:.2f} GB) | wall / one decompressing read | "
            f"{x['ratio']:.2f} ({x['wall_s']:.1f} s / {x['read_s']:.1f} s) | <= {t['compressed_over_read']:g} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
