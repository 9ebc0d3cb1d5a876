"""Tests for pipeline.io.config, pipeline.calibration and the JSON schemas (ICD section 4)."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pipeline.calibration import SideCalibration, check_beam_geometry
from pipeline.errors import InputError
from pipeline.io import config as cfg


# ----------------------------------------------------------------- fixtures


def valid_side(k=1):
    q = Rotation.from_euler("xyz", [0.1 * k, -0.2, 0.3]).as_quat().tolist()
    return {
        "camera": {
            "width": 64,
            "height": 48,
            "fx": 7594.59,
            "fy": 7594.59,
            "cx": 31.5,
            "cy": 23.5,
            "distortion": [0.01, -0.002, 0.0, 0.0, 0.0],
            "centroid_sigma": 0.05,
            "time_offset": 0.001,
            "T_body_cam": {"translation": [0.1, -0.2 * k, 0.3], "quaternion": q},
        },
        "lrf": {
            "origin": [0.05, 0.0, 0.0],
            "direction": [0.0, 0.0, 1.0],
            "range_offset": 0.002,
            "sigma": 1.0e-4,
            "time_offset": -0.002,
        },
        "target": {
            "leds": [[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.15, 0.0]],
            "reflector": {"normal": [0.0, 0.0, 1.0], "offset": 0.01},
            "T_tgt_ant": {"translation": [0.0, 0.5, -0.1], "quaternion": [0.0, 0.0, 0.0, 1.0]},
        },
    }


def valid_calibration():
    return {"ant1": valid_side(1), "ant2": valid_side(2)}


@pytest.fixture
def flight_dir(tmp_path):
    raw = tmp_path / "raw"
    raw.mkdir()
    (raw / "flight.bag").write_bytes(b"")
    (raw / "sbet.out").write_bytes(b"")
    (raw / "pulses.csv").write_text("time\n1.0\n")
    (raw / "calibration.yaml").write_text(yaml.safe_dump(valid_calibration()))
    return tmp_path


def valid_flight():
    return {
        "flight_id": "demo-001",
        "gps_week": 2345,
        "leap_seconds": 18,
        "bags": ["raw/flight.bag"],
        "sbet": "raw/sbet.out",
        "pulses": "raw/pulses.csv",
        "calibration": "raw/calibration.yaml",
        "topics": {
            "ant1": {"image": "/cam1/image_raw", "range": "/lrf1/range"},
            "ant2": {"image": "/cam2/image_raw", "range": "/lrf2/range"},
        },
        "radar": {"wavelength": 0.056, "look_angle": 0.7853981634, "slant_range": 7071.0},
        "output_dir": "outputs/demo-001",
        "processing": {"chunk_seconds": 5.0},
    }


# ----------------------------------------------------------------- flight


def test_load_flight_valid(flight_dir, monkeypatch):
    p = flight_dir / "flight.yaml"
    p.write_text(yaml.safe_dump(valid_flight()))
    monkeypatch.chdir(flight_dir.parent)
    f = cfg.load_flight(p)
    assert f.flight_id == "demo-001" and f.gps_week == 2345 and f.leap_seconds == 18
    assert not f.leap_seconds_from_table
    assert f.bags == (flight_dir / "raw" / "flight.bag",)
    assert f.sbet == flight_dir / "raw" / "sbet.out"
    assert f.calibration.is_absolute()
    assert f.output_dir == flight_dir.parent / "outputs" / "demo-001"
    assert f.topics["ant1"].image == "/cam1/image_raw"
    assert f.topics["ant2"].range == "/lrf2/range"
    assert f.radar.slant_range_m == 7071.0
    assert f.processing.chunk_seconds == 5.0
    assert f.processing.max_gap_s == 0.05  # schema default
    assert f.processing.track_reset_s == 1.0  # schema default
    assert f.raw["processing"]["max_gap_s"] == 0.05
    assert cfg.check_flight(p) == []


def test_flight_defaults_and_table_leap(flight_dir):
    d = valid_flight()
    del d["leap_seconds"], d["processing"]
    d["output_dir"] = "/abs/out"
    f = cfg.flight_from_dict(d, base_dir=flight_dir, repo_root="/repo")
    assert f.leap_seconds == 18 and f.leap_seconds_from_table
    assert f.output_dir == Path("/abs/out")
    assert f.processing == cfg.ProcessingConfig(60.0, 0.05, 1.0, 0.05, 0.05, False, "smoother", 5e-4, 1e-5)


def test_flight_collects_all_problems(flight_dir):
    d = valid_flight()
    d["topics"]["ant1"]["image"] = 5
    d["flight_id"] = "bad id!"
    d["sbet"] = "raw/missing.out"
    d["extra"] = 1
    del d["radar"]["wavelength"]
    p = flight_dir / "bad.yaml"
    p.write_text(yaml.safe_dump(d))
    problems = cfg.check_flight(p)
    text = "\n".join(problems)
    for key in ("topics.ant1.image", "flight_id", "sbet", "extra", "radar.wavelength"):
        assert f": {key} = " in text, key
    assert len(problems) == 5
    with pytest.raises(InputError) as ei:
        cfg.load_flight(p)
    assert ei.value.field == "multiple" and ei.value.value == 5
    assert "does not exist" in ei.value.problem


def test_flight_single_problem_names_key(flight_dir):
    d = valid_flight()
    d["bags"] = ["raw/flight.bag", "raw/nope.bag"]
    with pytest.raises(InputError) as ei:
        cfg.flight_from_dict(d, file="f.yaml", base_dir=flight_dir)
    assert ei.value.field == "bags[1]" and ei.value.value == "raw/nope.bag"


def test_flight_empty_bags_and_yaml_errors(flight_dir):
    d = valid_flight()
    d["bags"] = []
    with pytest.raises(InputError) as ei:
        cfg.flight_from_dict(d, base_dir=flight_dir)
    assert ei.value.field == "bags"
    p = flight_dir / "syntax.yaml"
    p.write_text("flight_id: [a\n")
    with pytest.raises(InputError, match="YAML syntax"):
        cfg.load_flight(p)
    p.write_text("flight_id: a\nflight_id: b\n")
    assert any("duplicate key" in m for m in cfg.check_flight(p))
    with pytest.raises(InputError, match="does not exist"):
        cfg.load_flight(flight_dir / "none.yaml")


def test_schemas_are_strict_everywhere():
    for name in ("flight.schema.json", "calibration.schema.json"):
        schema = json.loads((cfg.SCHEMA_DIR / name).read_text())

        def walk(s):
            if isinstance(s, dict):
                if s.get("type") == "object":
                    assert s.get("additionalProperties") is False, s
                for v in s.values():
                    walk(v)
            elif isinstance(s, list):
                for v in s:
                    walk(v)

        walk(schema)


# ----------------------------------------------------------------- calibration


def test_calibration_round_trip(tmp_path):
    p = tmp_path / "cal.yaml"
    p.write_text(yaml.safe_dump(valid_calibration()))
    cal = cfg.load_calibration(p)
    s = cal["ant1"]
    assert isinstance(s, SideCalibration)
    assert s.camera.width == 64 and s.camera.fx == 7594.59
    assert s.camera.distortion.shape == (5,)
    assert s.centroid_sigma_px == 0.05 and s.camera_time_offset_s == 0.001
    assert s.laser_time_offset_s == -0.002 and s.laser.sigma == 1e-4
    assert s.leds_tgt.shape == (3, 3)
    np.testing.assert_allclose(s.R_body_cam.as_matrix(), Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix())
    p2 = tmp_path / "cal2.yaml"
    cfg.dump_calibration(cal, p2)
    cal2 = cfg.load_calibration(p2)
    for side in ("ant1", "ant2"):
        a, b = cal[side], cal2[side]
        np.testing.assert_array_equal(a.t_body_cam, b.t_body_cam)
        np.testing.assert_array_equal(a.R_body_cam.as_quat(), b.R_body_cam.as_quat())
        np.testing.assert_array_equal(a.leds_tgt, b.leds_tgt)
        np.testing.assert_array_equal(a.camera.distortion, b.camera.distortion)
        assert a.laser.sigma == b.laser.sigma and a.reflector.offset == b.reflector.offset
    assert cfg.check_calibration(p2) == []


def test_yaml12_float_without_dot(tmp_path):
    text = yaml.safe_dump(valid_calibration()).replace("sigma: 0.0001", "sigma: 1e-4")
    assert "sigma: 1e-4" in text
    p = tmp_path / "c.yaml"
    p.write_text(text)
    assert cfg.load_calibration(p)["ant1"].laser.sigma == 1e-4


@pytest.mark.parametrize(
    "mutate, key, word",
    [
        (
            lambda d: d["ant1"]["camera"]["T_body_cam"].update(quaternion=[0, 0, 0, 1.001]),
            "ant1.camera.T_body_cam.quaternion",
            "norm 1.001",
        ),
        (
            lambda d: d["ant2"]["target"]["T_tgt_ant"].update(quaternion=[0, 0, 1]),
            "ant2.target.T_tgt_ant.quaternion",
            "too short",
        ),
        (lambda d: d["ant1"]["lrf"].update(direction=[0, 0.1, 1]), "ant1.lrf.direction", "norm"),
        (lambda d: d["ant1"]["target"]["reflector"].update(normal=[0, 0, 2]), "ant1.target.reflector.normal", "norm"),
        (lambda d: d["ant1"]["camera"].update(fx=0.0), "ant1.camera.fx", "minimum"),
        (lambda d: d["ant1"]["camera"].update(fy=-1.0), "ant1.camera.fy", "minimum"),
        (lambda d: d["ant2"]["camera"].update(width=0), "ant2.camera.width", "minimum"),
        (lambda d: d["ant2"]["camera"].update(height=-5), "ant2.camera.height", "minimum"),
        (lambda d: d["ant2"]["camera"].update(width=64.5), "ant2.camera.width", "integer"),
        (lambda d: d["ant1"]["lrf"].update(sigma=0.0), "ant1.lrf.sigma", "minimum"),
        (lambda d: d["ant1"]["camera"].update(centroid_sigma=-0.1), "ant1.camera.centroid_sigma", "minimum"),
        (lambda d: d["ant1"]["camera"].update(distortion=[0, 0, 0, 0]), "ant1.camera.distortion", "too short"),
        (lambda d: d["ant1"]["target"].update(leds=[[0, 0, 0], [1, 1, 1], [2, 2, 2]]), "ant1.target.leds", "collinear"),
        (lambda d: d["ant1"]["target"].update(leds=[[0, 0, 0], [1, 1, 1]]), "ant1.target.leds", "too short"),
        (lambda d: d["ant1"]["target"].update(leds=[[0, 0, 0], [1, 1], [2, 2, 3]]), "ant1.target.leds[1]", "too short"),
        (lambda d: d["ant1"]["lrf"].update(origin=[0, float("nan"), 0]), "ant1.lrf.origin[1]", "not finite"),
        (lambda d: d["ant1"]["lrf"].pop("time_offset"), "ant1.lrf.time_offset", "missing"),
        (lambda d: d.pop("ant2"), "ant2", "missing"),
        (lambda d: d["ant1"]["camera"].update(k4=0.0), "ant1.camera.k4", "unknown key"),
    ],
)
def test_calibration_errors(mutate, key, word):
    d = valid_calibration()
    mutate(d)
    with pytest.raises(InputError) as ei:
        cfg.calibration_from_dict(d, file="cal.yaml")
    e = ei.value
    assert e.file == "cal.yaml"
    assert e.field == key, str(e)
    assert word in e.problem


def test_check_beam_geometry():
    cal = cfg.calibration_from_dict(valid_calibration())
    side = cal["ant1"]  # beam along cam z, plate normal along tgt z
    cos = check_beam_geometry(side, Rotation.identity())
    assert cos == pytest.approx(1.0)
    # Plate tilted 88 deg: |cos| = 0.035 < 0.05.
    with pytest.raises(InputError) as ei:
        check_beam_geometry(side, Rotation.from_euler("x", np.radians(88)), name="ant1")
    assert ei.value.field == "ant1.lrf.direction"
    # Several orientations: fails if any is bad.
    R = Rotation.from_euler("x", np.radians([[0], [30], [60]]))
    assert check_beam_geometry(side, R).shape == (3,)
    with pytest.raises(InputError):
        check_beam_geometry(side, Rotation.from_euler("x", np.radians([[0], [89.9]])))


# ----------------------------------------------------------------- hypothesis mutations


def key_paths(d, prefix=()):
    """All paths (tuples) to dict keys and list items of a nested mapping."""
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            out.append(prefix + (k,))
            out += key_paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.append(prefix + (i,))
            out += key_paths(v, prefix + (i,))
    return out


def dict_paths(d, prefix=()):
    out = [prefix] if isinstance(d, dict) else []
    if isinstance(d, dict):
        for k, v in d.items():
            out += dict_paths(v, prefix + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += dict_paths(v, prefix + (i,))
    return out


def fmt(path):
    return cfg._fmt_path(path)


def wrong_type(v):
    if isinstance(v, bool):
        return "yes"
    if isinstance(v, (int, float)):
        return "not-a-number"
    if isinstance(v, str):
        return 12345
    if isinstance(v, list):
        return {"a": 1}
    return [1, 2]


def node(d, path):
    for k in path:
        d = d[k]
    return d


def apply_mutation(d, kind, path):
    parent, last = node(d, path[:-1]), path[-1]
    if kind == "drop":
        del parent[last]
    elif kind == "type":
        parent[last] = wrong_type(parent[last])


OPTIONAL_FLIGHT = {"leap_seconds", "processing"}


def check_mutation(build, d0, data, optional=()):
    kind = data.draw(st.sampled_from(["drop", "type", "extra"]))
    d = copy.deepcopy(d0)
    if kind == "extra":
        where = data.draw(st.sampled_from(dict_paths(d)))
        name = data.draw(st.sampled_from(["extra", "Camera", "zz_1"]))
        node(d, where)[name] = 1
        expect = fmt(where + (name,))
    else:
        paths = key_paths(d)
        if kind == "drop":
            # Only mapping keys of required entries can be dropped (list items change shape).
            paths = [p for p in paths if isinstance(p[-1], str) and p[0] not in optional]
        path = data.draw(st.sampled_from(paths))
        apply_mutation(d, kind, path)
        expect = fmt(path)
    with pytest.raises(InputError) as ei:
        build(d)
    msg = str(ei.value)
    assert expect in msg, (kind, expect, msg)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_property_calibration_mutations(data):
    check_mutation(lambda d: cfg.calibration_from_dict(d, file="cal.yaml"), valid_calibration(), data)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_property_flight_mutations(flight_dir, data):
    check_mutation(
        lambda d: cfg.flight_from_dict(d, file="f.yaml", base_dir=flight_dir),
        valid_flight(),
        data,
        optional=OPTIONAL_FLIGHT,
    )


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_property_calibration_mutations_via_file(tmp_path, data):
    def build(d):
        p = tmp_path / "m.yaml"
        p.write_text(yaml.safe_dump(d))
        return cfg.load_calibration(p)

    check_mutation(build, valid_calibration(), data)


def test_removed_key_is_refused_with_why(flight_dir):
    # processing.centroid_window_px never set anything: refused with the reason, not ignored
    d = valid_flight()
    d["processing"]["centroid_window_px"] = 15
    with pytest.raises(InputError, match="processing.centroid_window_px.*never set anything"):
        cfg.flight_from_dict(d, base_dir=flight_dir)
