"""The run context: the flight config and calibration read once, at parse time, for every job.

The Snakefile (``workflow/rules/common.smk``) builds the context with
:func:`pipeline.workflow.plan.plan_from_file` (the project's YAML loader, the same code as
``insar-baseline validate``); the run writes it to ``<output_dir>/work/run.json``
(:func:`write_run_json`, atomically, and only when its content changes) and every job reads it
back (:func:`load`): no job parses YAML, and a job that re-parses the Snakefile (on SLURM)
takes the context from ``run.json`` instead of opening the recording again.

What each rule *uses* of the context is :func:`rule_settings`: that subset, with the hash of the
code its step imports (:func:`code_hash`), is the rule's ``params``, so Snakemake reruns a job
when, and only when, something it uses changed (docs/processing.md, "What reruns").
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

#: Version of the ``run.json`` layout (a job refuses a context of another version).
CONTEXT_VERSION = 1
#: Suffixes of the files that hold a recording's messages (each hashed in a job of its own).
BAG_DATA_SUFFIXES = (".bag", ".mcap", ".db3")
PACKAGE_ROOT = Path(__file__).resolve().parent.parent
SIDES = ("ant1", "ant2")


@dataclass(frozen=True)
class RunContext:
    """Everything a job needs to know about the run, as plain data (``run.json``).

    ``flight``: the flight config as read (YAML 1.2 floats, ``processing`` defaults filled);
    ``calibration``: the calibration file as read; ``chunks``: ``((start_ns, stop_ns), ...)``
    of the camera stamps (:mod:`pipeline.workflow.plan`); ``unpack``: indices into the bags of
    ROS 1 parts with compressed chunks; ``repo_root``: where a relative ``output_dir`` is.
    """

    config_path: str
    repo_root: str
    flight_raw: dict
    calibration_raw: dict
    chunks: tuple
    unpack: tuple = ()

    # ------------------------------------------------------------------ views

    @cached_property
    def flight(self):
        """The validated :class:`pipeline.io.config.FlightConfig` (absolute paths)."""
        from pipeline.io.config import config_dir, flight_from_dict

        path = Path(self.config_path)
        return flight_from_dict(self.flight_raw, file=path, base_dir=config_dir(path), repo_root=self.repo_root)

    @cached_property
    def calibration(self) -> dict:
        """``{"ant1": SideCalibration, "ant2": ...}`` of the calibration file."""
        from pipeline.io.config import calibration_from_dict

        return calibration_from_dict(self.calibration_raw, file=self.flight.calibration)

    @property
    def output_dir(self) -> Path:
        return Path(self.flight.output_dir)

    @property
    def input_files(self) -> dict:
        """``{"bags": [every file of the bags], "sbet", "pulses", "calibration", "config"}``."""
        fl = self.flight
        return {
            "bags": bag_files(fl.bags),
            "sbet": str(fl.sbet),
            "pulses": str(fl.pulses),
            "calibration": str(fl.calibration),
            "config": str(self.config_path),
        }

    def unpacked_path(self, k: int) -> Path:
        """The uncompressed copy of bag part ``k`` (rule ``unpack_bag``, deleted after use)."""
        return self.output_dir / "work" / "unpacked" / f"part_{k}.bag"

    @property
    def read_bags(self) -> list:
        """The bag parts every reading job reads: the recording, with each compressed ROS 1
        part replaced by its uncompressed copy (decompressed once per run, docs/processing.md)."""
        return [self.unpacked_path(k) if k in self.unpack else Path(b) for k, b in enumerate(self.flight.bags)]

    @property
    def bag_data_files(self) -> list:
        """The recording's data files (.bag, .mcap, .db3) hashed by a job each (``hash_bag_file``):
        every file of the bags but the compressed ROS 1 parts, which ``unpack_bag`` hashes."""
        packed = {str(self.flight.bags[k]) for k in self.unpack}
        return [f for f in self.input_files["bags"] if Path(f).suffix in BAG_DATA_SUFFIXES and f not in packed]

    @property
    def small_input_files(self) -> list:
        """The other input files, hashed together by ``hash_inputs``: the flight config, the
        calibration, the SBET, the pulses and the bag folders' metadata."""
        f = self.input_files
        bags = [b for b in f["bags"] if Path(b).suffix not in BAG_DATA_SUFFIXES]
        return [f["config"], *bags, f["sbet"], f["pulses"], f["calibration"]]

    @property
    def all_input_files(self) -> list:
        """Every input file, each once, in provenance order: the flight config, every file of the
        bags, the SBET, the pulses, the calibration (their SHA-256 are in the products)."""
        f = self.input_files
        return [f["config"], *f["bags"], f["sbet"], f["pulses"], f["calibration"]]

    # ------------------------------------------------------------------ JSON

    def to_json(self) -> str:
        d = {
            "version": CONTEXT_VERSION,
            "config_path": self.config_path,
            "repo_root": self.repo_root,
            "flight": self.flight_raw,
            "calibration": self.calibration_raw,
            "chunks": [list(c) for c in self.chunks],
            "unpack": list(self.unpack),
        }
        return json.dumps(d, sort_keys=True, indent=1, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, text: str, source="run.json") -> "RunContext":
        d = json.loads(text)
        if d.get("version") != CONTEXT_VERSION:
            raise ValueError(
                f"{source}: run context version {d.get('version')!r}, this code reads "
                f"{CONTEXT_VERSION}: rerun the workflow (it rewrites the context)"
            )
        return cls(
            d["config_path"],
            d["repo_root"],
            d["flight"],
            d["calibration"],
            tuple(tuple(c) for c in d["chunks"]),
            tuple(d["unpack"]),
        )


def run_json_path(output_dir) -> Path:
    return Path(output_dir) / "work" / "run.json"


def write_run_json(ctx: RunContext) -> bool:
    """Write ``<output_dir>/work/run.json`` atomically, only when its content changes (its time
    then says when the run's configuration last changed). Returns True when written."""
    path = run_json_path(ctx.output_dir)
    text = ctx.to_json()
    try:
        if path.read_text(encoding="utf-8") == text:
            return False
    except (OSError, UnicodeDecodeError):
        pass
    from pipeline.io.files import write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".run.json.{os.getpid()}.tmp")
    write_text(tmp, text)
    tmp.replace(path)
    return True


def load(path) -> RunContext:
    """The run context a job runs with (written by the run that started it)."""
    path = Path(path)
    return RunContext.from_json(path.read_text(encoding="utf-8"), source=path)


def bag_files(bags) -> list[str]:
    """Every file of the bags (a ROS 2 bag is a folder), sorted, for inputs and provenance."""
    out = []
    for b in bags:
        b = Path(b)
        if b.is_dir():
            out += sorted(str(p) for p in b.rglob("*") if p.is_file())
        else:
            out.append(str(b))
    return out


# ---------------------------------------------------------------------- what each rule uses


def _time_base(fl) -> dict:
    return {
        "gps_week": fl.gps_week,
        "leap_seconds": fl.leap_seconds,
        "leap_seconds_from_table": fl.leap_seconds_from_table,
        "leap_seconds_override": fl.processing.leap_seconds_override,
    }


def rule_settings(ctx: RunContext, rule: str, side: str | None = None, index: int | None = None) -> dict:
    """The part of the run context the step of ``rule`` uses (for one side / chunk / file):
    its Snakemake ``params``, so that a change reruns only the jobs that use it.

    The provenance in the products holds the whole flight config and calibration, so
    ``write_products`` uses all of it; the measuring rules use their side's calibration block,
    topics and the few ``processing`` keys they read.
    """
    fl = ctx.flight
    p = fl.processing
    bags = [str(b) for b in ctx.read_bags]
    if rule == "check_inputs":
        return {"sbet": str(fl.sbet), "pulses": str(fl.pulses), **_time_base(fl)}
    if rule == "unpack_bag":
        return {"bag": str(fl.bags[index]), "copy": str(ctx.unpacked_path(index))}
    if rule == "hash_inputs":
        return {"files": ctx.small_input_files}
    if rule == "hash_bag_file":
        return {"file": ctx.bag_data_files[index]}
    cal = ctx.calibration_raw.get(side) if side else None
    topics = {"image": fl.topics[side].image, "range": fl.topics[side].range} if side else None
    if rule == "estimate_nominal":  # and the ranges (step decode_ranges), which use a part of it
        return {
            "bags": bags,
            "topics": topics,
            "calibration": cal,
            **_time_base(fl),
            "range_max_gap_s": p.range_max_gap_s,
        }
    if rule == "measure_frames":
        return {
            "bags": bags,
            "image_topic": topics["image"],
            "calibration": cal,
            **_time_base(fl),
            "range_max_gap_s": p.range_max_gap_s,
            "track_reset_s": p.track_reset_s,
            "chunk": list(ctx.chunks[index]),
        }
    if rule == "chain_frames":  # and, with the smoother, the motion (which uses the calibration alone)
        return {"topics": topics, "calibration": cal}
    if rule == "write_products":
        return {"flight": ctx.flight_raw, "calibration": ctx.calibration_raw}
    if rule == "write_report":  # the calibration: the range residuals (laser, reflector)
        return {"flight_id": fl.flight_id, "calibration": ctx.calibration_raw}
    raise ValueError(f"rule_settings: unknown rule {rule!r}")


# ---------------------------------------------------------------------- code of a step


@lru_cache(maxsize=None)
def _module_file(name: str) -> Path | None:
    rel = Path(*name.split("."))
    for p in (PACKAGE_ROOT.parent / rel.with_suffix(".py"), PACKAGE_ROOT.parent / rel / "__init__.py"):
        if p.is_file():
            return p
    return None


def _top_level(tree):
    """The nodes a module runs when imported (not the bodies of its functions)."""
    todo = list(tree.body)
    while todo:
        node = todo.pop()
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            todo += list(ast.iter_child_nodes(node))


@lru_cache(maxsize=None)  # every step's closure walks the same modules: each is parsed once per process
def _imports(path: Path, name: str, nested: bool = True) -> frozenset[str]:
    """The ``pipeline`` modules a module imports, at the top or (``nested``) also inside
    functions (they may run)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree) if nested else _top_level(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "pipeline"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "pipeline":
                continue
            out.add(mod)
            for a in node.names:  # "from pipeline.io import bags" imports a module
                if _module_file(f"{mod}.{a.name}") is not None:
                    out.add(f"{mod}.{a.name}")
    # importing pipeline.a.b imports its parent packages too
    for m in list(out):
        parts = m.split(".")
        out |= {".".join(parts[:i]) for i in range(1, len(parts))}
    return frozenset(out)


def module_closure(*names: str, nested: bool = True) -> list[str]:
    """Every ``pipeline`` module that importing (and, ``nested``, running) the modules ``names``
    may import (their parent packages included), sorted."""
    todo = list(names)
    for n in names:
        parts = n.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]
    seen = set()
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        f = _module_file(m)
        if f is None:
            continue
        seen.add(m)
        todo += sorted(_imports(f, m, nested) - seen)
    return sorted(seen)


#: The module every rule's script runs its step through.
RUNNER = "pipeline.workflow.runner"


def code_hash(step: str) -> str:
    """SHA-256 of the source of every module the step ``pipeline.workflow.steps.<step>`` and the
    runner import (and of the schemas when the config loader is among them), in name order.

    Snakemake tracks a rule's script but not the modules it imports; this hash in the rule's
    params makes a change to any of them rerun the rule, and a change elsewhere not.
    """
    mods = module_closure(RUNNER, f"pipeline.workflow.steps.{step}")
    h = hashlib.sha256()
    for m in mods:
        h.update(m.encode())
        h.update(_module_file(m).read_bytes())
    if "pipeline.io.config" in mods:
        for p in sorted((PACKAGE_ROOT / "schemas").glob("*.json")):
            h.update(p.name.encode())
            h.update(p.read_bytes())
    return h.hexdigest()


_CODE_HASHES: dict = {}


def step_code_hash(step: str) -> str:
    """:func:`code_hash`, computed once per process (the Snakefile asks for it per job)."""
    if step not in _CODE_HASHES:
        _CODE_HASHES[step] = code_hash(step)
    return _CODE_HASHES[step]
