"""Failing or misconfigured sensors and interrupted reruns (issue 13, cases 1, 2, 6 and 12;
docs/faults.md, last section): each fault made in a copy of the small flight and run through the
DAG or the command line.

* sides swapped or duplicated (case 1): the four topics must be distinct (before any job); an
  antenna measured on the other wing (swapped calibration blocks) stops ``estimate_nominal``; a
  side whose laser disagrees with its images over the whole flight (image or range topics swapped
  between the sides) stops ``chain_frames``; ``insar-baseline run`` exits 2 for all of them;
* a frozen camera (case 2): the repeated pictures lose their pose and their pulses are flagged
  ``ANTk_REPEATED_FRAMES`` (invalid across gaps); a laser that disagrees with the images over a
  stretch of the flight makes those pulses invalid, ``ANTk_RANGE_INCONSISTENT``;
* an interrupted or failed rerun keeps the last good products, and the next ``run`` needs no
  ``snakemake --unlock`` (case 6);
* every range of one side invalid (case 12): that side is solved from the images alone.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import REPO
from mutate import copy_records, write_records
from pipeline.cli import EXIT_INPUT, EXIT_OK, main, snakemake_cmd, snakemake_dir
from pipeline.consistency import (
    MAX_RANGE_DISAGREEMENT_SCALE,
    MAX_WINDOW_MEAN_Z2,
    RANGE_INCONSISTENT,
    REPEATED_FRAME,
    WINDOW_S,
)
from pipeline.flags import INVALIDATING, Flag
from pipeline.io.h5 import read_h5
from pipeline.validate import errors_in, validate
from pipeline.workflow.locks import stale_locks
from test_faults import FLOATS, PER_FRAME, PRODUCTS, assert_error, base, flags_of, near, run  # noqa: F401 (base: fixture)

CAM = {"ant1": "/cam1/image_raw", "ant2": "/cam2/image_raw"}
LRF = {"ant1": "/lrf1/range", "ant2": "/lrf2/range"}


@pytest.fixture(scope="module")
def sbase(base):
    """The small flight, its records, its fault-free product and its truth (test_faults.base)."""
    return base


def _sorted(records, topic):
    return sorted((r for r in records if r.topic == topic), key=lambda r: r.stamp_ns)


def _err_over_sigma(fl, prod, rows, key="length"):
    err = prod[f"/baseline/{key}"][rows] - fl.truth[f"/baseline/{key}"][rows]
    return np.abs(err) / prod[f"/baseline/{key}_sigma"][rows]


def _logs(out, pattern="*.log"):
    return "".join(p.read_text() for p in sorted((Path(out) / "logs").glob(pattern)))


# ----------------------------------------------------------------------------- good flight


def test_good_flight_passes_the_sensor_checks_with_margin(sbase):
    """No false alarm on the fault-free flight: no new flag, every row invalid for a reason of
    its own (the flight's ends: 792 of 800 rows valid, 793 before product 1.1's
    ANTk_NO_TRAJECTORY), and the statistics of the checks well inside their limits (the margins
    in docs/faults.md)."""
    ref = sbase.ref
    assert int(ref["/quality/valid"].sum()) >= 790
    for bit in (
        Flag.ANT1_REPEATED_FRAMES,
        Flag.ANT2_REPEATED_FRAMES,
        Flag.ANT1_RANGE_INCONSISTENT,
        Flag.ANT2_RANGE_INCONSISTENT,
    ):
        assert not flags_of(ref, bit).any(), bit.name
    text = _logs(sbase.out, "chain_frames_*.log")
    stats = re.findall(
        r"(ant\d) consistency: (\d+) repeated pictures; .* robust RMS ([\d.]+) sigma .* "
        r"windows ([\d.]+) \(limit",
        text,
    )
    assert len(stats) == 2
    for side, n_rep, scale, worst in stats:
        assert int(n_rep) == 0
        assert float(scale) < MAX_RANGE_DISAGREEMENT_SCALE / 1.5, (side, scale)  # measured 1.00, 0.81
        assert float(worst) < MAX_WINDOW_MEAN_Z2 / 2.5, (side, worst)  # measured 1.16, 1.01
    for side in ("ant1", "ant2"):
        fr = read_h5(sbase.out / "work" / side / "frames.h5")
        assert not np.any(fr["/status"] & (REPEATED_FRAME | RANGE_INCONSISTENT))
        # consecutive good frames differ by >= 1.1 x centroid_sigma (the repeat limit: 0.25 x)
        d = np.abs(np.diff(fr["/uv_px"], axis=0)).reshape(-1, 6).max(axis=1)
        assert d.min() > 1.0 * 0.03
    nom = _logs(sbase.out, "estimate_nominal_*.log")
    y = {s: float(v) for s, v in re.findall(r"(ant\d) nominal antenna position in body: \[\s*\S+\s+(\S+)", nom)}
    assert y["ant1"] < -8 and y["ant2"] > 8


# ----------------------------------------------------------------------------- case 1: sides


@pytest.mark.parametrize(
    "edit, keys, value",
    [
        (lambda t: t.__setitem__("ant2", dict(t["ant1"])), "topics.ant1.image, topics.ant2.image", "/cam1/image_raw"),
        (
            lambda t: t["ant2"].__setitem__("image", "/cam1/image_raw"),
            "topics.ant1.image, topics.ant2.image",
            "/cam1/image_raw",
        ),
        (
            lambda t: t["ant1"].__setitem__("range", "/lrf2/range"),
            "topics.ant1.range, topics.ant2.range",
            "/lrf2/range",
        ),
    ],
    ids=["ant2_copied_from_ant1", "one_image_twice", "one_range_twice"],
)
def test_topics_not_distinct_is_error_before_any_job(sbase, tmp_path, edit, keys, value, capsys):
    out = tmp_path / "out"
    flight = sbase.variant(tmp_path, out, config=lambda d: edit(d["topics"]))
    proc = run(flight, out)
    assert_error(proc, out, "flight.yaml", keys, repr(value), "the same topic for 2 sensors", before_jobs=True)
    assert "Traceback" not in proc.stdout + proc.stderr
    # the command line: exit 2 before Snakemake starts; validate lists it
    assert main(["run", str(flight)]) == EXIT_INPUT
    err = capsys.readouterr().err
    assert keys in err and repr(value) in err
    assert any(keys in m and "the same topic" in m for m in errors_in(validate(flight)))


def test_calibration_blocks_swapped_is_error_naming_the_wing(sbase, tmp_path, capfd):
    """Before: roll off by pi, ECEF off by 16.9 m, exit 0, rows valid. Now: estimate_nominal
    finds antenna 1 on the right wing (body y = +8.45 m) and stops."""
    cal = sbase.calibration()
    cal["ant1"], cal["ant2"] = cal["ant2"], cal["ant1"]
    out = tmp_path / "out"
    flight = sbase.variant(tmp_path, out, calibration=cal)
    assert main(["run", str(flight), "--cores", "2"]) == EXIT_INPUT
    text = capfd.readouterr()
    text = text.out + text.err
    # both sides fail the check; the two estimate_nominal jobs run at once and the run reports
    # the one that ends first
    words = {
        1: (
            "ant1.camera.T_body_cam",
            "antenna 1 measured on the right wing",
            "body y = +8.4",
            "ICD puts antenna 1 on the left wing",
            "topics.ant1.image",
        ),
        2: (
            "ant2.camera.T_body_cam",
            "antenna 2 measured on the left wing",
            "body y = -8.4",
            "ICD puts antenna 2 on the right wing",
            "topics.ant2.image",
        ),
    }
    for w in (str(tmp_path / "calibration.yaml"), "blocks of the calibration are not swapped"):
        assert w in text, w
    assert any(all(w in text for w in words[k]) for k in (1, 2)), text[-3000:]
    for p in PRODUCTS:
        assert not (out / p).exists()
    assert "Traceback" not in text


@pytest.mark.parametrize("kind", ["image", "range"])
def test_topics_swapped_between_sides_is_error(sbase, tmp_path, kind):
    """Before: exit 0, roll 97 sigma (image topics swapped) / length 6 sigma (ranges swapped),
    rows valid. Now: chain_frames finds the laser against the images at 2.5 sigma RMS over the
    whole flight (limit 1.8; the fault-free flight 1.00 and 0.81) and stops."""

    def swap(d):
        t = d["topics"]
        t["ant1"][kind], t["ant2"][kind] = t["ant2"][kind], t["ant1"][kind]

    out = tmp_path / "out"
    proc = run(sbase.variant(tmp_path, out, config=swap), out)
    text = assert_error(
        proc,
        out,
        "flight.yaml",
        "disagrees with the range its images predict over the whole flight",
        "not of the same antenna",
    )
    # both sides fail the check; the two chain_frames jobs run at once and Snakemake reports
    # the one that ends first
    assert any(f"topics.ant{k}.image, topics.ant{k}.range, ant{k}.lrf" in text for k in (1, 2)), text[-3000:]
    assert "Traceback" not in text
    scale = float(re.search(r"ant\d disagrees .*? robust RMS ([\d.]+) sigma", text).group(1))
    assert scale > MAX_RANGE_DISAGREEMENT_SCALE * 1.3  # measured 2.53 - 2.58


# ----------------------------------------------------------------------------- case 2: frozen camera

#: Camera 1 freezes: frames 31..70 are frame 30 again with fresh stamps (its laser stays live).
FROZEN = (30, 70)
#: Laser 2 off by +6 mm on readings 100..139 (2.7 sigma of the image-predicted range: below the
#: solver's 4-sigma gate per frame), e.g. a plate or a beam that shifted: laser and images disagree.
BIASED = (100, 140, 6e-3)


@pytest.fixture(scope="module")
def sensor_run(sbase, tmp_path_factory):
    root = tmp_path_factory.mktemp("sensors")
    recs = copy_records(sbase.records)
    ims = _sorted(recs, CAM["ant1"])
    for r in ims[FROZEN[0] + 1 : FROZEN[1] + 1]:
        r.data = ims[FROZEN[0]].data
    for r in _sorted(recs, LRF["ant2"])[BIASED[0] : BIASED[1]]:
        r.data += BIASED[2]
    bag = write_records(recs, root / "bag")
    out = root / "out"
    # the per-frame estimator: these tests check that the rows far from the faults are unchanged
    # (test_faults.PER_FRAME); the smoother's bridging of a gap: tests/test_smoother.py
    run(sbase.variant(root, out, bags=bag, processing=PER_FRAME), out, check=True)
    return out, read_h5(out / "baseline.h5")


def _frame_t(fl, side, i):
    return fl.truth[f"/frames/{side}/t_gps_s"][i]


def test_frozen_camera_frames_flagged_and_invalid(sbase, sensor_run):
    """Before: 793 of 800 rows valid, flags as in a good run, the 205 rows of the freeze roll
    125 sigma off (RMS 81), antenna 1 31 mm. Now: the 40
    repeated pictures have no pose, their pulses are invalid (gap > max_gap_s) with
    ANT1_NO_MEASUREMENT and ANT1_REPEATED_FRAMES, and every valid row is within 5 sigma."""
    out, prod = sensor_run
    fr = read_h5(out / "work" / "ant1" / "frames.h5")
    a, b = FROZEN
    rep = (fr["/status"] & REPEATED_FRAME) != 0
    assert list(np.flatnonzero(rep)) == list(range(a + 1, b + 1))
    assert not fr["/ok"][rep].any() and np.isnan(fr["/p_body_ant"][rep]).all()
    t = prod["/pulse/time"]
    rows = (t > _frame_t(sbase, "ant1", a)) & (t < _frame_t(sbase, "ant1", b + 1))
    assert rows.sum() > 150
    assert np.all(flags_of(prod, Flag.ANT1_REPEATED_FRAMES)[rows])
    assert np.all(flags_of(prod, Flag.ANT1_NO_MEASUREMENT)[rows]) and not prod["/quality/valid"][rows].any()
    for k in FLOATS:
        assert np.isnan(prod[k][rows]).all(), k
    assert not flags_of(prod, Flag.ANT1_REPEATED_FRAMES)[~rows].any()
    v = prod["/quality/valid"]
    assert np.all(_err_over_sigma(sbase, prod, v) < 5) and np.all(_err_over_sigma(sbase, prod, v, "roll_angle") < 5)
    assert "40 frames are the previous picture again" in _logs(out, "chain_frames_ant1.log")


def test_laser_disagreeing_with_images_flagged_invalid(sbase, sensor_run):
    """Before: the 195 rows there stayed valid, flags as in a good run, length 22 sigma off (RMS
    17), antenna 2 8.5 mm. Now: the 0.25 s windows there fail (mean z^2 ~ 8, limit 4), their
    frames lose their pose and those rows are invalid with ANT2_RANGE_INCONSISTENT; a failed
    window takes at most its own length of good frames with it."""
    out, prod = sensor_run
    rg = read_h5(out / "work" / "ant2" / "ranges.h5")
    a, b = rg["/t_gps_s"][BIASED[0]], rg["/t_gps_s"][BIASED[1] - 1]
    fr = read_h5(out / "work" / "ant2" / "frames.h5")
    inc = (fr["/status"] & RANGE_INCONSISTENT) != 0
    inside = (fr["/t_gps_s"] > a + 0.02) & (fr["/t_gps_s"] < b - 0.02)
    assert inc[inside].all() and not fr["/ok"][inc].any()
    assert not inc[(fr["/t_gps_s"] < a - WINDOW_S) | (fr["/t_gps_s"] > b + WINDOW_S)].any()
    t = prod["/pulse/time"]
    rows = (t > a + 0.02) & (t < b - 0.02)
    assert np.all(flags_of(prod, Flag.ANT2_RANGE_INCONSISTENT)[rows]) and not prod["/quality/valid"][rows].any()
    assert Flag.ANT2_RANGE_INCONSISTENT & INVALIDATING
    with h5py.File(out / "baseline.h5", "r") as f:
        assert "bit_07_ANT2_RANGE_INCONSISTENT" in f["/quality/flags"].attrs
        assert "bit_17_ANT2_REPEATED_FRAMES" in f["/quality/flags"].attrs
    assert "where the laser range disagrees with the images" in _logs(out, "chain_frames_ant2.log")


#: The flag bits of each side.
SIDE_BITS = {k: sum(int(f) for f in Flag if f.name.startswith(f"ANT{k}_")) for k in (1, 2)}


def test_sensor_faults_leave_other_rows_unchanged(sbase, sensor_run):
    """Each side's datasets and flag bits equal the fault-free product away from its fault (the
    spline margin 0.15 s, and for the window test its length); the flight is too short to have
    rows far from both faults."""
    out, prod = sensor_run
    t = prod["/pulse/time"]
    rg = read_h5(out / "work" / "ant2" / "ranges.h5")["/t_gps_s"]
    for k, win, margin in (
        (1, (_frame_t(sbase, "ant1", FROZEN[0]), _frame_t(sbase, "ant1", FROZEN[1] + 1)), 0.15),
        (2, (rg[BIASED[0]], rg[BIASED[1] - 1]), 0.15 + WINDOW_S),
    ):
        far = ~near(t, [win], margin) & sbase.ref_pf["/quality/valid"]
        assert far.sum() > 200
        np.testing.assert_array_equal(
            prod["/quality/flags"][far] & SIDE_BITS[k], sbase.ref_pf["/quality/flags"][far] & SIDE_BITS[k]
        )
        for name in ("position_body", "attitude_body", "position_body_sigma", "attitude_body_sigma"):
            key = f"/antenna{k}/{name}"
            rows = far & prod["/quality/valid"]
            np.testing.assert_allclose(prod[key][rows], sbase.ref_pf[key][rows], rtol=0, atol=1e-8, err_msg=key)
    v = prod["/quality/valid"]
    assert np.all(_err_over_sigma(sbase, prod, v) < 5)


# ----------------------------------------------------------------------------- case 12: a dead laser


@pytest.fixture(scope="module")
def dead_laser_run(sbase, tmp_path_factory):
    root = tmp_path_factory.mktemp("deadlaser")
    recs = copy_records(sbase.records)
    for r in recs:
        if r.topic == LRF["ant1"]:
            r.data = float("nan")
    bag = write_records(recs, root / "bag")
    out = root / "out"
    run(sbase.variant(root, out, bags=bag), out, check=True)
    return out, read_h5(out / "baseline.h5")


def test_every_range_of_one_side_nan_solved_from_images(sbase, dead_laser_run):
    """Before: estimate_nominal crashed (interp.py, reshape of an empty array). Now: the LEDs
    are identified from the images (the plate facing the beam), every antenna-1 frame is solved
    image-only, the rows are valid with ANT1_RANGE_NOT_USED, within their (larger) sigmas."""
    out, prod = dead_laser_run
    fr = read_h5(out / "work" / "ant1" / "frames.h5")
    assert fr["/ok"].sum() == fr["/ok"].size
    assert np.all(fr["/status"] & 2) and np.isnan(fr["/range_m"]).all()  # RANGE_MISSING
    v = prod["/quality/valid"]
    assert v.sum() == sbase.ref["/quality/valid"].sum()
    assert np.all(flags_of(prod, Flag.ANT1_RANGE_NOT_USED)[v])
    for key in ("length", "roll_angle"):
        e = _err_over_sigma(sbase, prod, v, key)
        assert e.max() < 5 and np.sqrt(np.mean(e**2)) < 1.5, key
    # the image-only poses are weaker along the line of sight: larger sigmas, not smaller
    assert np.median(prod["/baseline/length_sigma"][v]) > np.median(sbase.ref["/baseline/length_sigma"][v])
    # antenna 2 is untouched
    np.testing.assert_allclose(
        prod["/antenna2/position_body"][v], sbase.ref["/antenna2/position_body"][v], rtol=0, atol=1e-8
    )
    text = _logs(out, "estimate_nominal_ant1.log")
    assert "solved from the images alone" in text and '"image_only": true' in text
    assert "Traceback" not in _logs(out)


# ----------------------------------------------------------------------------- case 6: reruns


def _sha(p):
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def test_interrupted_or_failed_rerun_keeps_the_last_good_products(sbase, tmp_path):
    """A good run; then a rerun failing inside write_products (an intermediate it reads is
    damaged), and a rerun with a changed setting killed while the new products are written: after each,
    both earlier products are there, byte for byte. The next ``insar-baseline run`` removes the
    killed run's stale lock by itself and publishes the new products."""
    out = tmp_path / "out"
    good = sbase.variant(tmp_path / "a", out)
    run(good, out, check=True)
    before = {p: _sha(out / p) for p in PRODUCTS}
    staging = out / "work" / "publish"  # where write_products writes them
    assert sorted(p.name for p in staging.iterdir()) == sorted([*PRODUCTS, "products.json"])
    for p in PRODUCTS:  # published as hard links: the same bytes
        assert (staging / p).stat().st_ino == (out / p).stat().st_ino
    # 1. an error inside the job that writes the products: a damaged intermediate it reads
    #    (motion.h5, which only write_products reads; frames.h5 is read by the report too)
    damaged = out / "work" / "ant1" / "motion.h5"
    keep = damaged.read_bytes()
    damaged.write_bytes(keep[:2000])
    proc = run(good, out)
    text = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "Error in rule write_products" in text, text[-3000:]
    assert {p: _sha(out / p) for p in PRODUCTS} == before
    damaged.write_bytes(keep)  # repaired: nothing rebuilds an intermediate newer than its inputs
    # 2. a changed setting, the rerun killed while the new products are written
    changed = sbase.variant(tmp_path / "b", out, processing={"max_gap_s": 0.06})
    cmd = snakemake_cmd(changed, 2, [str(out / p) for p in PRODUCTS])
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None and not list(staging.glob(".baseline.h5.*.tmp")):
        time.sleep(0.001)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert list(staging.glob(".baseline.h5.*.tmp")), "not killed while writing the products"
    assert {p: _sha(out / p) for p in PRODUCTS} == before
    assert stale_locks(snakemake_dir(), out), "the killed run left no lock"
    # 3. the next run: no manual --unlock
    assert main(["run", str(changed), "--cores", "2"]) == EXIT_OK
    assert not stale_locks(snakemake_dir(), out)
    for p in PRODUCTS:
        assert _sha(out / p) != before[p]
        with h5py.File(out / p, "r") as f:
            assert json.loads(f.attrs["provenance"])["flight_config"]["processing"]["max_gap_s"] == 0.06
    assert not list(staging.glob(".*.tmp")) and not list(out.glob(".*.tmp"))
