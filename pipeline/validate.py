"""Check a flight's inputs before processing: every problem at once.

`validate` reads the flight config and every input it names and returns one message per
problem, each starting with ``"error: "`` (processing would fail or give a wrong
product) or ``"warning: "`` (processing runs but part of the product will be invalid or
the input is unusual). It never stops at the first problem: a config that fails its
schema is still mined for the input paths it gives, and each input is checked on its own.

Checks
------
- flight config: `pipeline.io.config.check_flight` (schema, paths exist, ...);
- calibration: `pipeline.io.config.check_calibration`;
- SBET: `pipeline.io.sbet.read_sbet`; pulses: `pipeline.io.pulses.read_pulses`;
- bags: readable; each configured topic present, of the ICD type and with messages
  (`pipeline.io.checks.topic_problem`, the rule of the plan and the readers; the four topics
  distinct: `pipeline.io.checks.topic_problems`); the first image of each image topic decodes
  and has the calibration's width x height (`pipeline.io.images.check_image_size`);
- run checks: output_dir writable, no symbolic link where the run writes
  (`pipeline.workflow.plan`); a configured leap_seconds that differs from the table at the
  first stamp is an error, as in the run (unless ``processing.leap_seconds_override``);
- the time base of the trajectories: the SBET on a uniform grid of a nominal interval, no leap
  second during the flight (`pipeline.products.check_time_base`);
- warnings: configured leap seconds differ from the table (overridden, or past the
  table's known range); output_dir in use by another run; range readings invalid;
  stamps more than `pipeline.io.bags.RECEIVE_MARGIN_NS` from the receive time; pulses
  outside the SBET span or in SBET gaps wider than ``processing.pos_max_gap_s``; pulses
  outside each camera's span (time offsets applied).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.errors import InputError

__all__ = ["validate", "errors_in"]


def errors_in(messages: list[str]) -> list[str]:
    """The messages of :func:`validate` that are errors."""
    return [m for m in messages if m.startswith("error: ")]


def _err(msgs, text):
    msgs.append(f"error: {text}")


def _warn(msgs, text):
    msgs.append(f"warning: {text}")


def _lenient_paths(path: Path) -> dict:
    """Input paths from a config that failed validation (whatever can be salvaged)."""
    from pipeline.io.config import read_yaml_lenient

    try:
        d = read_yaml_lenient(path, "flight config")  # the project's loader, duplicates let through
    except InputError:
        return {}
    if not isinstance(d, dict):
        return {}
    from pipeline.io.config import config_dir

    base = config_dir(path)
    out = {}
    for k in ("sbet", "pulses", "calibration"):
        if isinstance(d.get(k), str):
            out[k] = Path(os.path.abspath(base / d[k]))
    if isinstance(d.get("bags"), list) and all(isinstance(b, str) for b in d["bags"]) and d["bags"]:
        out["bags"] = [Path(os.path.abspath(base / b)) for b in d["bags"]]
    topics = d.get("topics")
    if isinstance(topics, dict):
        t = {}
        for side in ("ant1", "ant2"):
            s = topics.get(side)
            if isinstance(s, dict):
                t[side] = {k: s[k] for k in ("image", "range") if isinstance(s.get(k), str)}
        out["topics"] = t
    from pipeline.io.config import flight_key_problems

    for k in ("gps_week", "leap_seconds"):  # only values in range: they enter the time conversion
        if k in d and not flight_key_problems(k, d[k]):
            out[k] = d[k]
    return out


def _stamps_and_first(reader, conns, is2):
    """Header stamps (storage order) and receive times of some connections; the first raw."""
    from pipeline.io.bags import raw_stamp_ns, read_messages

    st, rv, first = [], [], None
    for conn, recv, raw in read_messages(reader, conns, small=True):
        if first is None:
            first = (conn, raw)
        st.append(raw_stamp_ns(raw, is2))
        rv.append(int(recv))
    return np.array(st, np.int64), np.array(rv, np.int64), first


def _check_bags(msgs, bags, topics, calib, gps_week, leap, flight=None, calib_path=None) -> dict:
    """Bag checks; returns ``{side: t_gps_s of the images}`` where they could be read."""
    from pipeline.io.bags import (
        RECEIVE_MARGIN_NS,
        check_image_size,
        decode_image,
        open_bags,
        read_ranges,
        recording_error,
        stamp_ns,
        topics_of,
    )
    from pipeline.io.checks import recording_label, topic_problem
    from pipeline.timebase import leap_seconds_for, unix_ns_to_gps_s
    from pipeline.workflow import plan

    spans = {}
    label = recording_label(bags)
    try:
        ctx = open_bags(bags)
        reader = ctx.__enter__()
    except InputError as err:
        _err(msgs, str(err))
        return spans
    try:
        avail = topics_of(reader)
        checked_leap = False
        for side in ("ant1", "ant2"):
            for kind in ("image", "range"):
                topic = topics.get(side, {}).get(kind)
                if topic is None:
                    continue
                key = f"topics.{side}.{kind}"
                problem = topic_problem(avail, topic, kind)  # the rule of the plan and the readers
                if problem is not None:
                    _err(msgs, str(InputError(label, key, topic, *problem)))
                    continue
                conns = [c for c in reader.connections if c.topic == topic]
                try:
                    st, rv, (conn, raw) = _stamps_and_first(reader, conns, reader.is2)
                except Exception as err:  # truncated or corrupt message data
                    _err(msgs, str(recording_error(bags, key, topic, err)))
                    continue
                lag = np.abs(rv - st)
                n_far = int(np.sum(lag > RECEIVE_MARGIN_NS))
                if n_far:
                    _warn(
                        msgs,
                        f"{label}: {topic}: {n_far} of {st.size} messages have a stamp more than "
                        f"{RECEIVE_MARGIN_NS / 1e9:g} s from their receive time (largest "
                        f"{lag.max() / 1e9:.3f} s): windowed reads will miss them",
                    )
                if leap is not None and not checked_leap and st.size:
                    checked_leap = True
                    try:
                        table = leap_seconds_for(int(st.min()))
                        if table != leap and flight is not None:  # the run's own check
                            plan.check_leap_at(flight, flight.config_path, int(st.min()))
                        if table != leap:
                            _warn(
                                msgs,
                                f"leap_seconds = {leap}, but GPS-UTC at the first stamp of "
                                f"{topic} is {table} s by the table",
                            )
                    except InputError as err:
                        _err(msgs, str(err))
                    except (ValueError, TypeError) as err:
                        _err(msgs, f"{label}: {topic}: first stamp {int(st.min())} ns: {err}")
                if kind == "image":
                    try:
                        msg = reader.deserialize(raw, conn.msgtype)
                        img = decode_image(msg, conn.msgtype, bag=label, topic=topic)
                        if calib is not None:
                            check_image_size(bags, topic, stamp_ns(msg), img, calib[side], calib_path)
                    except InputError as err:
                        _err(msgs, str(err))
                    except Exception as err:  # a message that does not deserialize
                        _err(msgs, str(recording_error(bags, f"topic {topic}", "first message", err)))
                    if gps_week is not None and leap is not None and st.size:
                        off = calib[side].camera_time_offset_s if calib is not None else 0.0
                        spans[side] = unix_ns_to_gps_s(st, gps_week, leap) + off
                else:
                    stats = {}
                    try:
                        rs = read_ranges(bags, topic, stats=stats)
                    except InputError as err:
                        _err(msgs, str(err))
                    else:
                        bad = int((~rs.valid).sum())
                        if bad:
                            _warn(
                                msgs,
                                f"{label}: {topic}: {bad} of {len(rs)} range readings invalid "
                                "(NaN, infinite or outside [min_range, max_range])",
                            )
    finally:
        ctx.__exit__(None, None, None)
    return spans


def _coverage(msgs, t_pulse, sbet, spans, pos_max_gap_s):
    from pipeline.products import sbet_coverage

    n = t_pulse.size
    if sbet is not None and len(sbet):
        ts = sbet.t_gps_s
        c = sbet_coverage(ts, t_pulse, pos_max_gap_s if pos_max_gap_s is not None else np.inf)
        if c["pulses_outside"]:
            _warn(
                msgs,
                f"{c['pulses_outside']} of {n} pulses outside the SBET span [{ts[0]:.6f}, {ts[-1]:.6f}] s "
                "(they will be invalid)",
            )
        if c["n_gaps"]:
            _warn(
                msgs,
                f"SBET has {c['n_gaps']} gaps wider than processing.pos_max_gap_s = "
                f"{pos_max_gap_s} s (largest {c['largest_gap_s']:.3f} s); "
                f"{c['pulses_in_gaps']} pulses fall in them",
            )
    for side, t in sorted(spans.items()):
        if t.size == 0:
            continue
        out = int(np.sum((t_pulse < t.min()) | (t_pulse > t.max())))
        if out:
            _warn(
                msgs,
                f"{out} of {n} pulses outside the {side} camera span "
                f"[{t.min():.6f}, {t.max():.6f}] s (they will be invalid)",
            )


def validate(flight_path, repo_root=None) -> list[str]:
    """All problems of a flight's inputs, errors and warnings, in one list.

    Parameters
    ----------
    flight_path : str or path-like
        Flight config YAML (ICD section 4).

    Returns
    -------
    list of str
        Messages starting with ``"error: "`` or ``"warning: "``; empty when all is well.
        Errors come first for each input, in the order config, calibration, SBET, pulses,
        bags, coverage.
    """
    from pipeline.io.config import check_calibration, check_flight, load_calibration, load_flight
    from pipeline.io.pulses import read_pulses
    from pipeline.io.sbet import read_sbet

    from pipeline.workflow.plan import check_output_dir, check_output_links, output_dir_busy

    path = Path(flight_path)
    msgs: list[str] = []
    probs = check_flight(path, repo_root=repo_root)
    for p in probs:
        _err(msgs, p)
    pos_max_gap_s = None
    fl = None
    if not probs:
        fl = load_flight(path, repo_root=repo_root)
        for check in (check_output_dir, check_output_links):
            try:
                check(fl, path)
            except InputError as err:
                _err(msgs, str(err))
        holder = output_dir_busy(fl.output_dir)
        if holder:
            _warn(
                msgs,
                f"{path}: output_dir = {fl.raw['output_dir']!r}: another run is using this output_dir now ({holder})",
            )
        inputs = {
            "sbet": fl.sbet,
            "pulses": fl.pulses,
            "calibration": fl.calibration,
            "bags": list(fl.bags),
            "topics": {s: {"image": t.image, "range": t.range} for s, t in fl.topics.items()},
            "gps_week": fl.gps_week,
            "leap_seconds": fl.leap_seconds,
        }
        pos_max_gap_s = fl.processing.pos_max_gap_s
    else:
        inputs = _lenient_paths(path)
    from pipeline.io.checks import topic_problems

    for keys, value, problem, fix in topic_problems(inputs.get("topics", {})):
        _err(msgs, str(InputError(path, keys, value, problem, fix)))
    calib = None
    if "calibration" in inputs and inputs["calibration"].exists():
        cprobs = check_calibration(inputs["calibration"])
        for p in cprobs:
            _err(msgs, p)
        if not cprobs:
            calib = load_calibration(inputs["calibration"])
    sbet = None
    if "sbet" in inputs and inputs["sbet"].exists():
        try:
            sbet = read_sbet(inputs["sbet"])
        except InputError as err:
            _err(msgs, str(err))
    t_pulse = None
    if "pulses" in inputs and inputs["pulses"].exists():
        try:
            t_pulse, _ = read_pulses(inputs["pulses"])
        except InputError as err:
            _err(msgs, str(err))
    spans = {}
    if inputs.get("bags") and all(b.exists() for b in inputs["bags"]):
        spans = _check_bags(
            msgs,
            inputs["bags"],
            inputs.get("topics", {}),
            calib,
            inputs.get("gps_week"),
            inputs.get("leap_seconds"),
            fl,
            inputs.get("calibration"),
        )
    if t_pulse is not None:
        _coverage(msgs, t_pulse, sbet, spans, pos_max_gap_s)
    if not probs and sbet is not None and t_pulse is not None:
        # the trajectories' time base (product version 1.1): nominal SBET grid, no leap second
        from pipeline.products import check_time_base

        try:
            check_time_base(fl, sbet.t_gps_s, t_pulse)
        except InputError as err:
            _err(msgs, str(err))
    return msgs
