"""Step ``publish_products`` (a local rule, in the main Snakemake process): both complete products
into ``output_dir`` (docs/faults.md)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path


def run(ctx, inputs, outputs, wildcards, log=None) -> None:
    publish(inputs.done, [outputs.baseline, outputs.trajectories])
    if log:
        from pipeline.io.files import write_text

        write_text(log, "".join(f"published {p}\n" for p in (outputs.baseline, outputs.trajectories)))


def publish(done_path, targets) -> None:
    """Put complete products in place: each target (``<output_dir>/<name>``) becomes a hard link
    of ``<name>`` beside ``done_path`` (written by the step ``write_products`` once both are
    complete, in ``work/publish/``: the same file system), made under a temporary name and
    renamed over the target (``os.replace``); a copy where hard links are not possible.
    Milliseconds for any size.

    The rule's input is ``done_path`` alone, not the products beside it: Snakemake touches a
    job's outputs when it ends, and a hard-linked output shares its inode (its time) with its
    source, which would then look newer than the other output.

    Snakemake deletes a job's outputs before the job starts, so the products of the last run
    stay until this step, which runs only once both new products are complete; were it
    interrupted in its milliseconds, the complete new products are still in ``work/publish/``
    and the next run publishes them (docs/faults.md).
    """
    done_path = Path(done_path)
    sizes = json.loads(done_path.read_text())
    for dst in map(Path, targets):
        src = done_path.parent / dst.name
        if sizes.get(dst.name) != src.stat().st_size:
            raise RuntimeError(f"{src}: size {src.stat().st_size}, but {done_path} records {sizes.get(dst.name)}")
        tmp = dst.with_name(f".{dst.name}.publish.tmp")
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)
        except OSError:  # no hard links here (another file system, some network mounts)
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
