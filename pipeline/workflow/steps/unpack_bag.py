"""Step ``unpack_bag``: a ROS 1 part with compressed chunks: its SHA-256, then its uncompressed
copy for every reading job (each chunk decompressed once per run; the hash read puts the file in
the page cache, so the disk reads it once). The copy is a temporary output, deleted when the
jobs that read it are done."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from pipeline.io.bags import unpack_ros1
from pipeline.workflow.hashing import hash_files

log = logging.getLogger("pipeline")


def run(ctx, inputs, outputs, wildcards) -> None:
    k = int(wildcards.part)
    src = ctx.flight.bags[k]
    hash_files(ctx, [src], outputs.hash)
    t0 = time.monotonic()
    Path(outputs.unpacked).parent.mkdir(parents=True, exist_ok=True)
    st = unpack_ros1(src, outputs.unpacked)
    log.info(
        "%s: %d chunks decompressed once into %s: %d messages, %.2f -> %.2f GB in %.1f s",
        src,
        st["chunks"],
        outputs.unpacked,
        st["messages"],
        st["bytes_in"] / 1e9,
        st["bytes_out"] / 1e9,
        time.monotonic() - t0,
    )
