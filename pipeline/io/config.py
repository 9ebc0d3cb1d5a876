"""Flight config and calibration YAML files (ICD section 4).

Both files are validated against the JSON schemas in ``pipeline/schemas/``
(``additionalProperties: false`` everywhere), then checked semantically (paths exist,
finite numbers, unit quaternions and vectors, non-collinear LEDs). All problems of a
file are collected: `check_flight` / `check_calibration` return them as strings, and
`load_flight` / `load_calibration` raise one `InputError` (the problem itself when there
is one, otherwise ``field="multiple"``, ``value=<count>`` and the newline-joined list).

Key paths are written dotted, list items with brackets: ``topics.ant1.image``,
``bags[0]``, ``ant2.target.leds[1]``.

YAML is read with PyYAML's safe loader, extended to read YAML 1.2 floats without a dot
(``1e-4``; plain PyYAML would give a string) and to report duplicate keys.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from jsonschema import Draft202012Validator, ValidationError, validators
from scipy.spatial.transform import Rotation

from pipeline.calibration import Camera, Laser, Reflector, SideCalibration
from pipeline.errors import InputError
from pipeline.timebase import gps_week_start_iso, leap_seconds_for

__all__ = [
    "FlightConfig",
    "SideTopics",
    "RadarConfig",
    "ProcessingConfig",
    "load_flight",
    "check_flight",
    "flight_from_dict",
    "config_dir",
    "read_yaml",
    "check_flight_id",
    "flight_key_problems",
    "load_calibration",
    "check_calibration",
    "calibration_from_dict",
    "dump_calibration",
    "SCHEMA_DIR",
    "UNIT_TOL",
]

SCHEMA_DIR = Path(__file__).resolve().parent.parent / "schemas"
#: Tolerance on the norm of quaternions, beam directions and plate normals.
UNIT_TOL = 1e-6
#: LEDs count as collinear when twice the triangle area / (longest side)^2 is below this.
COLLINEAR_TOL = 1e-3

#: Largest integer magnitude in a config: exactly representable as a float64 (2**53).
MAX_INT = 2**53

Problem = tuple[str, Any, str]  # (key path, value, message)


# --------------------------------------------------------------------------- YAML


class _Loader(yaml.SafeLoader):
    """Safe loader with YAML 1.2 floats and duplicate-key detection."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                  |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                  |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                  |[-+]?\.(?:inf|Inf|INF)
                  |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def _construct_mapping(loader, node, deep=False):
    loader.flatten_mapping(node)
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=True)
        if key in seen:
            loader.duplicates.append((key, key_node.start_mark.line + 1))
        seen[key] = True
    return yaml.SafeLoader.construct_mapping(loader, node, deep=deep)


_Loader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


#: Largest number of YAML nodes a config may expand to, aliases counted at every use. A flight
#: config has about 50, a calibration about 150; an "alias bomb" (anchors of anchors) of 1 kB
#: expands to billions, which every walk of the tree (schema, checks, Snakemake) would visit.
MAX_YAML_NODES = 10_000


def _check_expanded_size(path: Path, root) -> None:
    """Refuse a YAML graph that expands to more than MAX_YAML_NODES nodes, or is recursive.

    Counted on the composed node graph (each node once, memoised), before anything is built.
    """
    size: dict[int, int] = {}
    active: set[int] = set()

    def count(node) -> int:
        k = id(node)
        if k in size:
            return size[k]
        if k in active:
            m = node.start_mark
            raise InputError(
                path,
                f"line {m.line + 1} column {m.column + 1}",
                None,
                "recursive YAML alias (a node that contains itself)",
            )
        active.add(k)
        n = 1
        if isinstance(node, yaml.SequenceNode):
            n += sum(count(c) for c in node.value)
        elif isinstance(node, yaml.MappingNode):
            n += sum(count(a) + count(b) for a, b in node.value)
        active.discard(k)
        size[k] = n
        if n > MAX_YAML_NODES:
            m = node.start_mark
            raise InputError(
                path,
                f"line {m.line + 1} column {m.column + 1}",
                f"{n} nodes",
                f"the YAML expands to more than {MAX_YAML_NODES} nodes through aliases (an alias bomb?)",
                "write the values out, without nested aliases",
            )
        return n

    count(root)


def _read_yaml(path: Path, what: str) -> tuple[Any, list[Problem]]:
    if not path.is_file():
        raise InputError(path, "file", str(path), f"{what} file does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise InputError(path, "file", err.object[err.start : err.end], "not valid UTF-8") from None
    loader = _Loader(text)
    loader.duplicates = []
    try:
        node = loader.get_single_node()
        if node is not None:
            _check_expanded_size(path, node)
        data = loader.construct_document(node) if node is not None else None
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"line {mark.line + 1} column {mark.column + 1}" if mark else "file"
        raise InputError(path, where, None, f"YAML syntax error: {err}") from None
    except RecursionError:
        raise InputError(path, "file", None, "YAML nested too deeply") from None
    finally:
        loader.dispose()
    problems = [(str(k), k, f"duplicate key (line {line})") for k, line in loader.duplicates]
    return data, problems


def read_yaml(path, what: str = "YAML") -> Any:
    """A YAML file read with the project's loader (YAML 1.2 floats, duplicate keys and
    alias bombs refused); raises `InputError`."""
    d, probs = _read_yaml(Path(path), what)
    if probs:
        _raise(path, probs)
    return d


def read_yaml_lenient(path, what: str = "YAML") -> Any:
    """:func:`read_yaml` letting duplicate keys through (last wins), for `validate` to mine a
    config that fails its checks for the input paths it gives (the duplicates are reported)."""
    return _read_yaml(Path(path), what)[0]


# --------------------------------------------------------------------------- schema


def _load_schema(name: str) -> dict:
    with open(SCHEMA_DIR / name, encoding="utf-8") as f:
        return json.load(f)


_SCHEMAS: dict[str, dict] = {}


def _schema(name: str) -> dict:
    if name not in _SCHEMAS:
        _SCHEMAS[name] = _load_schema(name)
    return _SCHEMAS[name]


def _fmt_path(parts) -> str:
    out = ""
    for p in parts:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out or "<root>"


def _full_pattern(validator, pattern, instance, schema):
    """``pattern`` matching the whole string: JSON Schema's ``^...$`` under Python's `re`
    lets ``$`` match before a trailing newline (``"short\\n"``)."""
    if isinstance(instance, str) and not re.fullmatch(pattern, instance):
        yield ValidationError(f"{instance!r} does not match {pattern!r}")


#: Draft 2020-12 with whole-string patterns (every ``pattern`` of both schemas).
_Validator = validators.extend(Draft202012Validator, {"pattern": _full_pattern})


#: Keys of earlier versions that did nothing and were removed: why, and what to do.
REMOVED_KEYS = {
    "processing.centroid_window_px": "removed key: it never set anything (each LED's centring window "
    "adapts to its spot, docs/leds.md); delete it from the flight config",
}


def _schema_problems(data: Any, schema: dict) -> list[Problem]:
    probs: list[Problem] = []
    for err in _Validator(schema).iter_errors(data):
        parts = list(err.absolute_path)
        if err.validator == "required" and isinstance(err.instance, dict):
            for key in err.validator_value:
                if key not in err.instance:
                    probs.append((_fmt_path(parts + [key]), None, "required key is missing"))
        elif err.validator == "additionalProperties" and isinstance(err.instance, dict):
            allowed = sorted(err.schema.get("properties", {}))
            for key in err.instance:
                if key not in allowed:
                    why = REMOVED_KEYS.get(_fmt_path(parts + [key]))
                    probs.append(
                        (
                            _fmt_path(parts + [key]),
                            err.instance[key],
                            why if why else f"unknown key (allowed: {', '.join(allowed)})",
                        )
                    )
        elif err.validator == "not":
            probs.append((_fmt_path(parts), err.instance, f"{err.instance!r} is not allowed"))
        else:
            probs.append((_fmt_path(parts), err.instance, err.message))
    return probs


def _finite_problems(data: Any, parts=()) -> list[Problem]:
    probs: list[Problem] = []
    if isinstance(data, dict):
        for k, v in data.items():
            probs += _finite_problems(v, parts + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            probs += _finite_problems(v, parts + (i,))
    elif isinstance(data, float) and not math.isfinite(data):
        probs.append((_fmt_path(parts), data, "number is not finite"))
    elif isinstance(data, int) and not isinstance(data, bool) and abs(data) > MAX_INT:
        probs.append((_fmt_path(parts), data, f"integer larger than {MAX_INT} in magnitude"))
    return probs


def _sort_unique(probs: list[Problem]) -> list[Problem]:
    seen, out = set(), []
    for p in probs:
        key = (p[0], p[2])
        if key not in seen:
            seen.add(key)
            out.append(p)
    return out


def _format(file, probs: list[Problem]) -> list[str]:
    return [str(InputError(file, f, v, m)) for f, v, m in probs]


def _raise(file, probs: list[Problem]):
    if len(probs) == 1:
        f, v, m = probs[0]
        raise InputError(file, f, v, m)
    raise InputError(file, "multiple", len(probs), f"{len(probs)} problems:\n" + "\n".join(_format(file, probs)))


def _get(d: Any, *keys):
    for k in keys:
        if isinstance(k, int):
            if not isinstance(d, list) or k >= len(d):
                return None
        elif not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _num_array(v, shape) -> np.ndarray | None:
    """`v` as a float array of `shape` if it is a nested list of real numbers of that shape."""
    try:
        a = np.array(v, dtype=object)
    except (ValueError, TypeError):
        return None
    if a.shape != shape:
        return None
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in a.flat):
        return None
    return a.astype(np.float64)


# --------------------------------------------------------------------------- flight


@dataclass(frozen=True)
class SideTopics:
    """Bag topics of one side: ``image`` (Image/CompressedImage) and ``range`` (Range)."""

    image: str
    range: str


@dataclass(frozen=True)
class RadarConfig:
    """Radar geometry for the predicted height error (paper eqs 9, 10)."""

    wavelength_m: float
    look_angle_rad: float
    slant_range_m: float


@dataclass(frozen=True)
class ProcessingConfig:
    """Pipeline knobs; defaults are the ``default`` values in flight.schema.json."""

    chunk_seconds: float
    max_gap_s: float
    track_reset_s: float
    pos_max_gap_s: float
    range_max_gap_s: float
    leap_seconds_override: bool = False
    # (no defaults here: they are the schema's, filled by flight_from_dict)
    estimator: str = None
    max_length_sigma_m: float = None
    max_roll_sigma_rad: float = None


@dataclass(frozen=True)
class FlightConfig:
    """A validated flight config (ICD section 4) with absolute paths.

    Attributes
    ----------
    config_path : Path
        The flight config file.
    flight_id : str
    gps_week : int
        GPS week of the SBET and pulse times.
    leap_seconds : int
        GPS-UTC, s: from the config, or from `pipeline.timebase`'s table for the start
        of `gps_week` when the config has none (`leap_seconds_from_table` is then True).
    leap_seconds_from_table : bool
    bags : tuple of Path
        Bag files / ROS 2 bag folders, resolved relative to the config's directory.
    sbet, pulses, calibration : Path
        Resolved input files.
    topics : dict
        ``{"ant1": SideTopics, "ant2": SideTopics}``.
    radar : RadarConfig
    output_dir : Path
        Absolute; a relative value is taken relative to the repository root.
    processing : ProcessingConfig
        With defaults filled.
    raw : dict
        The config as read, with the ``processing`` defaults filled (for provenance).
    """

    config_path: Path
    flight_id: str
    gps_week: int
    leap_seconds: int
    leap_seconds_from_table: bool
    bags: tuple[Path, ...]
    sbet: Path
    pulses: Path
    calibration: Path
    topics: dict[str, SideTopics]
    radar: RadarConfig
    output_dir: Path
    processing: ProcessingConfig
    raw: dict = field(repr=False, compare=False)


def _abs(base: Path, p: str) -> Path:
    return Path(os.path.abspath(base / p))


def _leap_problems(d: dict) -> list[Problem]:
    """``leap_seconds`` against the table for the GPS week (issue 13: one off is a silent
    error of a whole second between the cameras and the POS).

    Accepted: a value the table gives somewhere in the week or the day before or after it
    (GPS and UTC days differ by the leap seconds; flights may cross the week's end; the
    recording's start is checked exactly by `pipeline.workflow.plan.check_leap_at`); any value
    when the week reaches past `pipeline.timebase.LEAP_SECONDS_KNOWN_UNTIL` (the table may not know a newer leap
    second yet); any value with ``processing.leap_seconds_override: true``.
    """
    import datetime as dt

    from pipeline.timebase import LEAP_SECONDS_KNOWN_UNTIL, gps_week_dates, leap_seconds_for

    leap, week = d.get("leap_seconds"), d.get("gps_week")
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in (leap, week)):
        return []
    if not 0 <= week <= 9999 or _get(d, "processing", "leap_seconds_override") is True:
        return []
    first, last = gps_week_dates(week)
    first, last = first - dt.timedelta(days=1), last + dt.timedelta(days=1)
    if last >= LEAP_SECONDS_KNOWN_UNTIL:
        return []
    table = sorted({leap_seconds_for(first), leap_seconds_for(last)})
    if leap in table:
        return []
    return [
        (
            "leap_seconds",
            leap,
            f"GPS-UTC in GPS week {week} ({first} to {last}) is "
            f"{' or '.join(map(str, table))} s by the table in pipeline/timebase.py "
            "(fix: remove leap_seconds to use the table, or, if the table is wrong, set "
            "processing.leap_seconds_override: true)",
        )
    ]


def _output_problems(d: dict, base_dir: Path, repo_root: Path) -> list[Problem]:
    """``output_dir`` must not lie inside an input folder (a ROS 2 bag: its files are the
    inputs, so the run's own files would become inputs of the run), and no input may lie
    where the run writes (``work/``, ``logs/``, ``benchmarks/``, ``report/``, the products)."""
    out = d.get("output_dir")
    if not (isinstance(out, str) and out):
        return []
    out_real = Path(os.path.realpath(repo_root / out))
    inputs = (
        [("bags", b) for b in d.get("bags", []) if isinstance(b, str) and b] if isinstance(d.get("bags"), list) else []
    )
    inputs += [(k, d[k]) for k in ("sbet", "pulses", "calibration") if isinstance(d.get(k), str) and d[k]]
    written = [out_real / n for n in OUTPUT_NAMES]
    probs = []
    for key, v in inputs:
        p = Path(os.path.realpath(base_dir / v))
        if p.is_dir() and (out_real == p or p in out_real.parents):
            probs.append(
                (
                    "output_dir",
                    out,
                    f"is inside the input folder {p} ({key} = {v!r}): "
                    "the run's own files would become its inputs (fix: choose an output_dir "
                    "outside every bag folder)",
                )
            )
        for w in written:
            if p == w or w in p.parents:
                probs.append(
                    (
                        "output_dir",
                        out,
                        f"the run writes {w}, where the input {key} = {v!r} "
                        "is (fix: move the input or choose another output_dir)",
                    )
                )
    return probs


#: What a run writes directly inside output_dir (folders and files).
OUTPUT_NAMES = ("work", "logs", "benchmarks", "report", "baseline.h5", "trajectories.h5")


def _flight_problems(d: Any, base_dir: Path, repo_root=None) -> list[Problem]:
    probs = _schema_problems(d, _schema("flight.schema.json")) + _finite_problems(d)
    if not isinstance(d, dict):
        return probs
    probs += _leap_problems(d)
    probs += _output_problems(d, base_dir, Path.cwd() if repo_root is None else Path(repo_root))
    for key, kind in (("sbet", "file"), ("pulses", "file"), ("calibration", "file")):
        v = d.get(key)
        if isinstance(v, str) and v:
            p = _abs(base_dir, v)
            if not p.exists():
                probs.append((key, v, f"{kind} does not exist: {p}"))
            elif not p.is_file():
                probs.append((key, v, f"not a file: {p}"))
    bags = d.get("bags")
    if isinstance(bags, list):
        kinds = set()
        for i, v in enumerate(bags):
            if not (isinstance(v, str) and v):
                continue
            p = _abs(base_dir, v)
            if not p.exists():
                probs.append((f"bags[{i}]", v, f"bag does not exist: {p}"))
            elif p.is_dir():
                kinds.add("ROS 2")
                if not (p / "metadata.yaml").is_file():
                    probs.append((f"bags[{i}]", v, "folder is not a ROS 2 bag (no metadata.yaml)"))
            else:
                kinds.add("ROS 1" if p.suffix == ".bag" else "?")
                if p.suffix != ".bag":
                    probs.append((f"bags[{i}]", v, "not a ROS 1 .bag file nor a ROS 2 bag folder"))
        if "ROS 1" in kinds and "ROS 2" in kinds:
            probs.append(("bags", bags, "mixes ROS 1 and ROS 2 bags"))
    return _sort_unique(probs)


def config_dir(path) -> Path:
    """The directory relative input paths are relative to: that of the flight config file,
    of its target when the config is reached through a symbolic link (the same folder for
    `validate`, `run` and Snakemake, which is given the resolved path)."""
    return Path(os.path.realpath(path)).parent


def flight_key_problems(key: str, value) -> list[Problem]:
    """The schema's problems with the value of one top-level key of a flight config (empty when
    it is valid): ``insar-baseline validate`` salvages such values from a config that fails."""
    return _schema_problems(value, _schema("flight.schema.json")["properties"][key])


def check_flight_id(value, file) -> None:
    """Raise `InputError` unless ``value`` is a flight_id of the schema (it names folders:
    ``outputs/<flight_id>`` of the demo and the simulator)."""
    probs = _schema_problems(value, _schema("flight.schema.json")["properties"]["flight_id"])
    if probs:
        raise InputError(
            file, "flight_id", value, probs[0][2], "use letters, digits, '.', '_' and '-' only (a single folder name)"
        )


def check_flight(path, repo_root=None) -> list[str]:
    """All problems of a flight config file, as messages; empty when it is valid.

    Parameters
    ----------
    path : str or path-like
        Flight config YAML.
    repo_root : path-like, optional
        Directory a relative ``output_dir`` is relative to; default the current directory.

    Returns
    -------
    list of str
        One ``"<file>: <key path> = <value>: <problem>"`` per problem.
    """
    path = Path(path)
    try:
        d, probs = _read_yaml(path, "flight config")
    except InputError as err:
        return [str(err)]
    return _format(path, probs + _flight_problems(d, config_dir(path), repo_root))


def flight_from_dict(d: dict, *, file="<flight config>", base_dir=".", repo_root=None) -> FlightConfig:
    """Validate a flight config mapping and build a `FlightConfig`.

    Parameters
    ----------
    d : dict
        The parsed YAML.
    file : str or path-like, optional
        Named in errors and stored as `config_path`.
    base_dir : path-like, optional
        Directory that relative input paths are relative to.
    repo_root : path-like, optional
        Directory a relative ``output_dir`` is relative to (default: the current
        directory, where the pipeline runs).

    Raises
    ------
    InputError
        Listing every problem (see module docstring).
    """
    base_dir = Path(base_dir)
    probs = _flight_problems(d, base_dir, repo_root)
    if probs:
        _raise(file, probs)
    schema = _schema("flight.schema.json")
    proc_schema = schema["properties"]["processing"]["properties"]
    proc = {k: s["default"] for k, s in proc_schema.items() if "default" in s}
    proc.update(d.get("processing", {}))
    raw = dict(d)
    raw["processing"] = proc
    if "leap_seconds" in d:
        leap, from_table = int(d["leap_seconds"]), False
    else:
        leap, from_table = leap_seconds_for(gps_week_start_iso(d["gps_week"])), True
    repo_root = Path.cwd() if repo_root is None else Path(repo_root)
    return FlightConfig(
        config_path=Path(file),
        flight_id=d["flight_id"],
        gps_week=int(d["gps_week"]),
        leap_seconds=leap,
        leap_seconds_from_table=from_table,
        bags=tuple(_abs(base_dir, b) for b in d["bags"]),
        sbet=_abs(base_dir, d["sbet"]),
        pulses=_abs(base_dir, d["pulses"]),
        calibration=_abs(base_dir, d["calibration"]),
        topics={k: SideTopics(image=v["image"], range=v["range"]) for k, v in d["topics"].items()},
        radar=RadarConfig(
            wavelength_m=float(d["radar"]["wavelength"]),
            look_angle_rad=float(d["radar"]["look_angle"]),
            slant_range_m=float(d["radar"]["slant_range"]),
        ),
        output_dir=_abs(repo_root, d["output_dir"]),
        processing=ProcessingConfig(
            chunk_seconds=float(proc["chunk_seconds"]),
            max_gap_s=float(proc["max_gap_s"]),
            track_reset_s=float(proc["track_reset_s"]),
            pos_max_gap_s=float(proc["pos_max_gap_s"]),
            range_max_gap_s=float(proc["range_max_gap_s"]),
            leap_seconds_override=proc.get("leap_seconds_override") is True,
            estimator=str(proc["estimator"]),
            max_length_sigma_m=float(proc["max_length_sigma_m"]),
            max_roll_sigma_rad=float(proc["max_roll_sigma_rad"]),
        ),
        raw=raw,
    )


def load_flight(path, *, repo_root=None) -> FlightConfig:
    """Read and validate a flight config (ICD section 4).

    Parameters
    ----------
    path : str or path-like
        Flight config YAML.
    repo_root : path-like, optional
        Directory a relative ``output_dir`` is relative to; default the current directory.

    Returns
    -------
    FlightConfig
        Input paths resolved relative to the config file's directory.

    Raises
    ------
    InputError
        One error listing every problem: schema violations (key path, value, schema
        message), unknown keys, missing input paths, non-finite numbers, duplicate keys.
    """
    path = Path(path)
    d, probs = _read_yaml(path, "flight config")
    if probs:
        _raise(path, probs + _flight_problems(d, config_dir(path), repo_root))
    return flight_from_dict(d, file=path, base_dir=config_dir(path), repo_root=repo_root)


# --------------------------------------------------------------------------- calibration


def _unit_problem(v, key, what) -> list[Problem]:
    a = np.asarray(v, float)
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > UNIT_TOL:
        return [(key, v, f"{what} has norm {n!r}, must be 1 within {UNIT_TOL}")]
    return []


def _radial_fold(k1: float, k2: float, k3: float, rho: float) -> float | None:
    """Where the radial distortion ``r (1 + k1 r^2 + k2 r^4 + k3 r^6)`` stops increasing
    before it reaches the normalised radius ``rho`` (an image corner), or None (one to one)."""
    r = np.linspace(0.0, 4.0 * rho, 4001)
    rd = r * (1 + k1 * r**2 + k2 * r**4 + k3 * r**6)
    reach = np.flatnonzero(rd >= rho)
    fold = np.flatnonzero(np.diff(rd) <= 0)
    stop = reach[0] if reach.size else r.size
    return float(r[fold[0]]) if fold.size and fold[0] < stop else (None if reach.size else float(r[-1]))


def _intrinsics_problems(cam: Any, side: str) -> list[Problem]:
    """Principal point inside the image; a distortion that maps the image one to one.

    Without these a wrong ``cx`` or ``k1`` surfaces only in a job, as frames that match no
    pose (reported against the laser beam)."""
    if not isinstance(cam, dict):
        return []
    num = {k: cam.get(k) for k in ("width", "height", "fx", "fy", "cx", "cy")}
    if (
        not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in num.values())
        or min(num["width"], num["height"], num["fx"], num["fy"]) <= 0
    ):
        return []  # the schema reports these
    probs: list[Problem] = []
    for c, size in (("cx", "width"), ("cy", "height")):
        if not -0.5 <= num[c] <= num[size] - 0.5:
            probs.append(
                (
                    f"{side}.camera.{c}",
                    num[c],
                    f"principal point outside the image [-0.5, {size} - 0.5 = {num[size] - 0.5}] px",
                )
            )
    dist = _num_array(cam.get("distortion"), (5,))
    if dist is not None and np.all(np.isfinite(dist)) and not probs:
        k1, k2, p1, p2, k3 = dist
        du = max(num["cx"] + 0.5, num["width"] - 0.5 - num["cx"]) / num["fx"]
        dv = max(num["cy"] + 0.5, num["height"] - 0.5 - num["cy"]) / num["fy"]
        rho = math.hypot(du, dv)
        r = _radial_fold(k1, k2, k3, rho)
        if r is not None:
            probs.append(
                (
                    f"{side}.camera.distortion",
                    dist.tolist(),
                    f"the radial distortion folds back at normalised radius {r:.4g}, inside "
                    f"the image (corner at {rho:.4g}): not a lens model (k1, k2, k3 wrong?)",
                )
            )
        elif 3 * max(abs(p1), abs(p2)) * rho > 0.1:  # 2 p1 x y + p2 (r^2 + 2 x^2) <= 3 p r^2
            probs.append(
                (
                    f"{side}.camera.distortion",
                    dist.tolist(),
                    "tangential distortion p1, p2 displaces the image corners by more than "
                    "10 % of their radius: not a lens model",
                )
            )
    return probs


def _calibration_problems(d: Any) -> list[Problem]:
    probs = _schema_problems(d, _schema("calibration.schema.json")) + _finite_problems(d)
    if not isinstance(d, dict):
        return probs
    for side in ("ant1", "ant2"):
        for keys in (("camera", "T_body_cam", "quaternion"), ("target", "T_tgt_ant", "quaternion")):
            q = _num_array(_get(d, side, *keys), (4,))
            if q is not None and np.all(np.isfinite(q)):
                probs += _unit_problem(q.tolist(), _fmt_path((side,) + keys), "quaternion")
        for keys, what in (
            (("lrf", "direction"), "beam direction"),
            (("target", "reflector", "normal"), "reflector normal"),
        ):
            v = _num_array(_get(d, side, *keys), (3,))
            if v is not None and np.all(np.isfinite(v)):
                probs += _unit_problem(v.tolist(), _fmt_path((side,) + keys), what)
        probs += _intrinsics_problems(_get(d, side, "camera"), side)
        leds = _num_array(_get(d, side, "target", "leds"), (3, 3))
        if leds is not None and np.all(np.isfinite(leds)):
            a, b, c = leds
            longest = max(np.linalg.norm(b - a), np.linalg.norm(c - a), np.linalg.norm(c - b))
            area2 = np.linalg.norm(np.cross(b - a, c - a))
            if longest == 0 or area2 / longest**2 < COLLINEAR_TOL:
                probs.append(
                    (
                        _fmt_path((side, "target", "leds")),
                        leds.tolist(),
                        "the 3 LEDs are collinear (or coincide): the target pose is not determined",
                    )
                )
    return _sort_unique(probs)


def check_calibration(path) -> list[str]:
    """All problems of a calibration file, as messages; empty when it is valid.

    Parameters
    ----------
    path : str or path-like
        Calibration YAML.

    Returns
    -------
    list of str
    """
    path = Path(path)
    try:
        d, probs = _read_yaml(path, "calibration")
    except InputError as err:
        return [str(err)]
    return _format(path, probs + _calibration_problems(d))


def _pose(d) -> tuple[Rotation, np.ndarray]:
    return (Rotation.from_quat(np.asarray(d["quaternion"], float)), np.asarray(d["translation"], float))


def _side_from_dict(s: dict) -> SideCalibration:
    cam, lrf, tgt = s["camera"], s["lrf"], s["target"]
    R_body_cam, t_body_cam = _pose(cam["T_body_cam"])
    R_tgt_ant, t_tgt_ant = _pose(tgt["T_tgt_ant"])
    return SideCalibration(
        camera=Camera(
            width=int(cam["width"]),
            height=int(cam["height"]),
            fx=float(cam["fx"]),
            fy=float(cam["fy"]),
            cx=float(cam["cx"]),
            cy=float(cam["cy"]),
            distortion=np.asarray(cam["distortion"], float),
        ),
        centroid_sigma_px=float(cam["centroid_sigma"]),
        camera_time_offset_s=float(cam["time_offset"]),
        R_body_cam=R_body_cam,
        t_body_cam=t_body_cam,
        laser=Laser(
            origin=np.asarray(lrf["origin"], float),
            direction=np.asarray(lrf["direction"], float),
            range_offset=float(lrf["range_offset"]),
            sigma=float(lrf["sigma"]),
        ),
        laser_time_offset_s=float(lrf["time_offset"]),
        leds_tgt=np.asarray(tgt["leds"], float),
        reflector=Reflector(
            normal=np.asarray(tgt["reflector"]["normal"], float), offset=float(tgt["reflector"]["offset"])
        ),
        R_tgt_ant=R_tgt_ant,
        t_tgt_ant=t_tgt_ant,
    )


def calibration_from_dict(d: dict, *, file="<calibration>") -> dict[str, SideCalibration]:
    """Validate a calibration mapping and build ``{"ant1": SideCalibration, "ant2": ...}``.

    Raises
    ------
    InputError
        Listing every problem (see module docstring).
    """
    probs = _calibration_problems(d)
    if probs:
        _raise(file, probs)
    return {side: _side_from_dict(d[side]) for side in ("ant1", "ant2")}


def load_calibration(path) -> dict[str, SideCalibration]:
    """Read and validate a calibration file (ICD section 4).

    Parameters
    ----------
    path : str or path-like
        Calibration YAML.

    Returns
    -------
    dict
        ``{"ant1": SideCalibration, "ant2": SideCalibration}``.

    Raises
    ------
    InputError
        One error listing every problem: schema violations (missing key, wrong type or
        shape, non-positive fx/fy/width/height/sigmas), unknown keys, non-finite numbers,
        quaternion / beam direction / reflector normal not unit within 1e-6 (the norm
        is given), collinear LEDs. The beam-to-plate angle needs ``R_cam_tgt``: see
        `pipeline.calibration.check_beam_geometry`.
    """
    return read_calibration(path)[1]


def read_calibration(path) -> tuple[dict, dict[str, SideCalibration]]:
    """`load_calibration` that also returns the mapping as read (for the run context and the
    provenance: the calibration is parsed once per run, by this loader)."""
    path = Path(path)
    d, probs = _read_yaml(path, "calibration")
    if probs:
        _raise(path, probs + _calibration_problems(d))
    return d, calibration_from_dict(d, file=path)


def _pose_dict(R: Rotation, t) -> dict:
    return {"translation": [float(v) for v in np.asarray(t, float)], "quaternion": [float(v) for v in R.as_quat()]}


def calibration_to_dict(calib: dict[str, SideCalibration]) -> dict:
    """Inverse of `calibration_from_dict`: plain Python data in the ICD layout."""
    out = {}
    for side in ("ant1", "ant2"):
        s = calib[side]
        c = s.camera
        out[side] = {
            "camera": {
                "width": int(c.width),
                "height": int(c.height),
                "fx": float(c.fx),
                "fy": float(c.fy),
                "cx": float(c.cx),
                "cy": float(c.cy),
                "distortion": [float(v) for v in np.asarray(c.distortion)],
                "centroid_sigma": float(s.centroid_sigma_px),
                "time_offset": float(s.camera_time_offset_s),
                "T_body_cam": _pose_dict(s.R_body_cam, s.t_body_cam),
            },
            "lrf": {
                "origin": [float(v) for v in s.laser.origin],
                "direction": [float(v) for v in s.laser.direction],
                "range_offset": float(s.laser.range_offset),
                "sigma": float(s.laser.sigma),
                "time_offset": float(s.laser_time_offset_s),
            },
            "target": {
                "leds": [[float(v) for v in row] for row in np.asarray(s.leds_tgt)],
                "reflector": {"normal": [float(v) for v in s.reflector.normal], "offset": float(s.reflector.offset)},
                "T_tgt_ant": _pose_dict(s.R_tgt_ant, s.t_tgt_ant),
            },
        }
    return out


def dump_calibration(calib: dict[str, SideCalibration], path) -> None:
    """Write a calibration in the ICD YAML format (for the simulator).

    Parameters
    ----------
    calib : dict
        ``{"ant1": SideCalibration, "ant2": SideCalibration}``.
    path : str or path-like
        Output YAML (overwritten). Floats are written with ``repr`` precision, so
        `load_calibration` gives back identical numbers.
    """
    with open(path, "w", encoding="utf-8") as f:
        yaml.safe_dump(calibration_to_dict(calib), f, sort_keys=False, default_flow_style=None, width=120)
