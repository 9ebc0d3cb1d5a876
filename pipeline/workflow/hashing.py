"""SHA-256 of the input files for the provenance of the products (ICD section 5), computed in
jobs of their own (steps ``hash_inputs``, ``hash_bag_file``, ``unpack_bag``) so that they run
while the frames are measured, not after; MCAP chunk CRCs are checked on the way."""

from __future__ import annotations

import hashlib
import json
import logging
import time
from pathlib import Path

from pipeline.io.mcap import ChunkCrcCheck  # not the bag facade: a hashing job needs no rosbags (start-up)
from pipeline.io.files import write_text

log = logging.getLogger("pipeline")


def sha256_file(path, on_block=None) -> str:
    """SHA-256 of a file, read with one 4 MB buffer; ``on_block(offset, block)`` sees every block."""
    h = hashlib.sha256()
    buf = bytearray(1 << 22)
    view, pos = memoryview(buf), 0
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):  # no copy per block
            h.update(view[:n])
            if on_block is not None:
                on_block(pos, view[:n])
            pos += n
    return h.hexdigest()


def _rel(ctx, p) -> str:
    base = Path(ctx.config_path).parent
    try:
        return str(Path(p).resolve().relative_to(base.resolve()))
    except ValueError:
        return str(p)


def hash_files(ctx, files, out_path) -> None:
    """SHA-256 of input files (ICD section 5 provenance) as JSON ``{path: hex}``, in jobs of
    their own so that they run while the frames are measured, not after; MCAP chunk CRCs are
    checked on the way. Logs its progress on long recordings."""
    total = sum(Path(p).stat().st_size for p in files)
    out, done, t0, last = {}, 0, time.monotonic(), time.monotonic()
    n_crc = 0
    for p in files:
        crc = ChunkCrcCheck(p) if Path(p).suffix == ".mcap" else None

        def on_block(pos, block, crc=crc):
            nonlocal done, last
            if crc is not None:  # the chunk checksums the zero-copy reader skips
                crc.update(pos, block)
            done += len(block)
            if time.monotonic() - last > 30.0:
                last = time.monotonic()
                log.info(
                    "hashing inputs: %.1f of %.1f GB, %.0f MB/s", done / 1e9, total / 1e9, done / 1e6 / (last - t0)
                )

        out[_rel(ctx, p)] = sha256_file(p, on_block)
        if crc is not None:
            n_crc += crc.checked
            if not crc.chunks and not crc.unchecked:
                log.warning(
                    "%s: MCAP file without chunks (noChunking, the fastwrite preset): no "
                    "checksums, damage to its pixels cannot be detected (docs/faults.md)",
                    p,
                )
            elif crc.unchecked:
                log.warning(
                    "%s: %d MCAP chunks carry no CRC (written with noChunkCRC, as the zstd_fast "
                    "and fastwrite presets do): damage to their pixels cannot be detected "
                    "(docs/faults.md)",
                    p,
                    crc.unchecked,
                )
    log.info(
        "hashed %d files, %.2f GB in %.1f s; %d MCAP chunk checksums verified",
        len(files),
        total / 1e9,
        time.monotonic() - t0,
        n_crc,
    )
    tmp = Path(out_path).with_suffix(".tmp")
    write_text(tmp, json.dumps(out, sort_keys=True, indent=1))
    tmp.replace(out_path)


def provenance(ctx, hashes: dict | None = None, estimator: dict | None = None) -> dict:
    """Flight config, calibration (both as read by the project's loader, from the run context)
    and the SHA-256 of every input file (ICD section 5); ``hashes`` from the hashing jobs
    (computed here when None). ``estimator``: the estimator asked for and the one each side
    used (``{"requested": ..., "ant1": ..., "ant2": ...}``, with the reason of a fallback to
    per-frame), under the key ``estimator``."""
    if hashes is None:
        hashes = {_rel(ctx, p): sha256_file(p) for p in ctx.all_input_files}
    missing = sorted({_rel(ctx, p) for p in ctx.all_input_files} - set(hashes))
    if missing:
        raise ValueError(f"provenance: no SHA-256 for {missing}")
    out = {"flight_config": ctx.flight.raw, "calibration": ctx.calibration_raw, "sha256": dict(sorted(hashes.items()))}
    if estimator is not None:
        out["estimator"] = estimator
    return out
