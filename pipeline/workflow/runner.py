"""The entry point of every rule's script: logging to the rule's log, the run context, the step.

``workflow/scripts/<rule>.py`` is ``main(snakemake, <step module>)``. Bad input is not a bug:
an :class:`pipeline.errors.InputError` is logged as one line naming the file, the key and the
value, without a traceback, and the job exits with status 2 (``insar-baseline run`` then exits 2
too); any other exception is logged with its traceback.
"""

from __future__ import annotations

import inspect
import logging
import sys

from pipeline.errors import InputError
from pipeline.io.files import open_write
from pipeline.workflow import context

log = logging.getLogger("pipeline")


def main(smk, step) -> None:
    handlers = [logging.StreamHandler(open_write(smk.log[0])), logging.StreamHandler(sys.stderr)]
    logging.basicConfig(
        level=logging.INFO, handlers=handlers, force=True, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    name = step.__name__.rpartition(".")[2]
    ctx = context.load(smk.params["run_json"])
    # a step that can use several cores says so with a ``threads`` argument; it gets the rule's
    # (Snakemake's ``threads``, at most the cores given to the run)
    kw = {"threads": smk.threads} if "threads" in inspect.signature(step.run).parameters else {}
    try:
        step.run(ctx, smk.input, smk.output, smk.wildcards, **kw)
    except InputError as err:
        log.error("%s", err)
        raise SystemExit(2) from None
    except Exception:
        log.exception("stage %s failed", name)
        raise
