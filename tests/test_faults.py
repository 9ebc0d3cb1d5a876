"""The fault table of issue 5 (docs/faults.md): each fault made in a copy of the small flight,
run through the Snakemake DAG, and the outcome checked.

* Error: non-zero exit, a message naming the file, the field or topic and the value, and
  neither ``baseline.h5`` nor ``trajectories.h5`` left behind; config and calibration errors
  (and bag-metadata errors) before any job starts (no log written).
* Flagged: the products are written; the affected rows are invalid (NaN) with the flag bit of
  the reason; every other row equals the fault-free product (``small_flight``): the flags
  exactly, the values to 1e-8 (m, rad) away from the fault (the cubic splines of a segment
  change by rounding only there) and within the reported sigmas next to it.
* Handled: the product equals the fault-free one exactly, and the log counts the fault.

Inputs are mutated copies of the small flight's raw files (``tests/mutate.py``); only the
flagged faults need a full run, several faults share one run where they lie apart in time.
"""

from __future__ import annotations

import os
import re
import signal
import struct
import subprocess
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from conftest import REPO
from mutate import Flight, copy_records, load_records, read_sbet_records, write_records, write_sbet_records
from pipeline.cli import snakemake_cmd
from pipeline.flags import Flag
from pipeline.io.h5 import read_h5
from pipeline.io.pulses import write_pulses

PRODUCTS = ("baseline.h5", "trajectories.h5")
FLOATS = [
    k
    for k in (
        "/antenna1/position_ecef",
        "/antenna2/position_ecef",
        "/antenna1/position_body",
        "/antenna2/position_body",
        "/antenna1/attitude_body",
        "/antenna2/attitude_body",
        "/antenna1/attitude_ned",
        "/antenna2/attitude_ned",
        "/baseline/vector_body",
        "/baseline/vector_ned",
        "/baseline/length",
        "/baseline/roll_angle",
        "/baseline/length_sigma",
        "/baseline/roll_angle_sigma",
        "/baseline/height_error",
    )
]


# ----------------------------------------------------------------------------- helpers


def run(flight_yaml, out, *, check=False, timeout=600, cores=2):
    """Snakemake on the two products (not the QC report); the CompletedProcess."""
    targets = [str(Path(out) / p) for p in PRODUCTS]
    proc = subprocess.run(
        snakemake_cmd(flight_yaml, cores, [*targets]), cwd=REPO, capture_output=True, text=True, timeout=timeout
    )
    if check and proc.returncode:
        raise AssertionError(f"snakemake failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return proc


def assert_error(proc, out, *words, before_jobs=False):
    """Non-zero exit, every word in the output, no product (and no job if before_jobs)."""
    text = proc.stdout + proc.stderr
    assert proc.returncode != 0, text[-3000:]
    for w in words:
        assert str(w) in text, f"{w!r} not in the message:\n{text[-6000:]}"
    for p in PRODUCTS:
        assert not (Path(out) / p).exists(), p
    assert not list(Path(out).glob(".*.tmp")) if Path(out).exists() else True
    if before_jobs:
        assert not (Path(out) / "logs").exists(), "a job ran before the error"
    return text


#: The fault runs that check what a fault does to the rows around it, and that every other row is
#: unchanged, use the per-frame estimator: it is local (a row depends on the frames around it
#: only). The smoother fits one motion model to the whole flight, so a fault anywhere moves every
#: row by a fraction of its sigma; its gap handling (bridged, the sigma policy) is tested in
#: tests/test_smoother.py. The measurement-side checks (LEDs, ranges, consistency) are the same.
PER_FRAME = {"estimator": "per_frame"}


def per_frame_reference(out, dst) -> dict:
    """The fault-free product with ``processing.estimator: per_frame``, from the base run's own
    frames: the write_products step alone (its frames and hashes are the same)."""
    import copy
    import dataclasses
    from types import SimpleNamespace

    from pipeline.workflow import context
    from pipeline.workflow.steps import write_products

    ctx = context.load(context.run_json_path(out))
    raw = copy.deepcopy(ctx.flight_raw)
    raw["processing"]["estimator"] = "per_frame"
    ctx = dataclasses.replace(ctx, flight_raw=raw)
    w = Path(out) / "work"
    inputs = SimpleNamespace(
        hashes=sorted(str(p) for p in (w / "hashes").glob("*.json")),
        ant1=w / "ant1" / "frames.h5",
        ant2=w / "ant2" / "frames.h5",
        motion=[],
    )
    dst = Path(dst)
    outputs = SimpleNamespace(
        baseline=dst / "baseline.h5", trajectories=dst / "trajectories.h5", done=dst / "products.json"
    )
    write_products.run(ctx, inputs, outputs, {})
    return read_h5(outputs.baseline)


@pytest.fixture(scope="module")
def base(small_flight, tmp_path_factory):
    """The small flight, its records, its fault-free product (``ref``) and the same with the
    per-frame estimator (``ref_pf``)."""
    sim, out = small_flight
    fl = Flight(sim)
    fl.out = out
    fl.records = load_records([sim / b for b in fl.config["bags"]])
    fl.ref = read_h5(out / "baseline.h5")
    fl.ref_pf = per_frame_reference(out, tmp_path_factory.mktemp("ref_per_frame"))
    fl.truth = read_h5(sim / "truth.h5")
    with h5py.File(sim / "truth.h5", "r") as f:
        fl.t0 = float(f.attrs["t0_gps_s"])
    return fl


@pytest.fixture(scope="module")
def short_bag(base, tmp_path_factory):
    """The first 0.3 s of the recording (for faults that stop the run early)."""
    t_end = min(r.stamp_ns for r in base.records) + 300_000_000
    recs = [r for r in base.records if r.stamp_ns < t_end]
    return write_records(recs, tmp_path_factory.mktemp("short") / "bag")


def images(records, topic):
    """The image records of a topic in stamp order (= the truth's frame order)."""
    return sorted((r for r in records if r.topic == topic), key=lambda r: r.stamp_ns)


def compare_rows(prod, ref, rows, atol=1e-8):
    """Flags, validity and values of ``rows`` equal the fault-free product."""
    np.testing.assert_array_equal(prod["/quality/flags"][rows], ref["/quality/flags"][rows])
    for k in FLOATS:
        np.testing.assert_allclose(prod[k][rows], ref[k][rows], rtol=0, atol=atol, err_msg=k)


def near(t, windows, margin):
    """Pulses within ``margin`` of any window (t0, t1)."""
    m = np.zeros(t.shape, bool)
    for a, b in windows:
        m |= (t >= a - margin) & (t <= b + margin)
    return m


def flags_of(prod, bit):
    return (prod["/quality/flags"] & np.uint32(bit)) != 0


# ----------------------------------------------------------------------------- bag: truncated, corrupt


def test_bag_truncated_is_error_before_any_job(base, tmp_path):
    bag = write_records(base.records, tmp_path / "bag")[0]
    db = next(bag.glob("*.db3"))
    data = db.read_bytes()
    db.write_bytes(data[: len(data) // 2])  # mid-way through a page of image messages
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=[bag]), out)
    assert_error(proc, out, str(bag), "bags", "cannot open the recording", "malformed", "reindex", before_jobs=True)


@pytest.mark.parametrize("kind", ["ros1", "ros2-mcap"])
def test_bag_truncated_other_formats(base, tmp_path, kind):
    from pipeline.errors import InputError
    from pipeline.io.bags import bag_span_ns

    recs = [r for r in base.records if r.stamp_ns < base.records[0].stamp_ns + 200_000_000]
    bag = write_records(recs, tmp_path / ("f.bag" if kind == "ros1" else "f"), kind)[0]
    f = bag if bag.is_file() else next(bag.glob("*.mcap"))
    f.write_bytes(f.read_bytes()[: f.stat().st_size * 2 // 3])
    with pytest.raises(InputError, match="cannot open the recording") as ei:
        bag_span_ns([bag])
    assert str(bag) in str(ei.value)


def _mcap_chunks(data: bytes) -> list[int]:
    """Offsets of the Chunk records (opcode 0x06) of an MCAP file."""
    i, out = 8, []
    while i < len(data) - 9:
        op, n = data[i], struct.unpack_from("<Q", data, i + 1)[0]
        if op == 0x06:
            out.append(i)
        if op == 0x0F:  # footer
            break
        i += 9 + n
    return out


def test_bag_corrupt_chunk_is_error(base, tmp_path):
    bag = write_records(base.records, tmp_path / "bag", "ros2-mcap")[0]
    f = next(bag.glob("*.mcap"))
    data = bytearray(f.read_bytes())
    c = _mcap_chunks(bytes(data))
    k = c[len(c) // 2]
    data[k + 39 : k + 69] = b"\xaa" * 30  # the chunk's message records, not its index
    f.write_bytes(bytes(data))
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=[bag]), out)
    assert_error(proc, out, str(bag), "cannot read the recording", "message after stamp", "reindex")


def test_bag_damaged_pixels_fail_the_chunk_checksum(base, tmp_path):
    """A flipped bit in image data: the zero-copy reader would not notice (it reads only the
    LED windows), the chunk CRC check of hash_inputs does, and no product is written."""
    import zlib

    bag = write_records(base.records, tmp_path / "bag", "ros2-mcap")[0]
    f = next(bag.glob("*.mcap"))
    data = bytearray(f.read_bytes())
    chunks = _mcap_chunks(bytes(data))
    for k in chunks:  # CRCs as ros2 bag record writes them (rosbags' writer leaves 0)
        n = struct.unpack_from("<Q", data, k + 9 + 16)[0]
        data[k + 33 : k + 37] = zlib.crc32(data[k + 49 : k + 49 + n]).to_bytes(4, "little")
    k = chunks[len(chunks) // 2]
    data[k + 49 + struct.unpack_from("<Q", data, k + 9 + 16)[0] - 500] ^= 0x10
    f.write_bytes(bytes(data))
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=[bag]), out)
    assert_error(proc, out, str(f), f"MCAP chunk at byte {k}", "checksum mismatch", "copy it again")


# ----------------------------------------------------------------------------- topics, types, encodings


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("range", "/lrf9/range", ["topic not in the recording", "/lrf1/range"]),
        ("range", "/cam1/image_raw", ["wrong message type sensor_msgs/msg/Image", "sensor_msgs/msg/Range"]),
        ("image", "/empty/image", ["topic has no messages"]),
    ],
)
def test_topic_missing_empty_or_wrong_type_is_error_before_any_job(base, tmp_path, key, value, words):
    from pipeline.io.messages import IMAGE_TYPE
    from pipeline.sim.bagwriter import BagWriter

    bags = None
    if value == "/empty/image":  # a connection without messages
        recs = [r for r in base.records if r.stamp_ns < base.records[0].stamp_ns + 200_000_000]
        with BagWriter(tmp_path / "bag", "ros2-sqlite3") as w:
            w._writer.add_connection(value, IMAGE_TYPE, typestore=w._ts)
            for r in recs:
                if r.kind == "range":
                    w.add_range(r.topic, r.stamp_ns, r.data, r.min_range, r.max_range, receive_ns=r.receive_ns)
                else:
                    w.add_image(r.topic, r.stamp_ns, r.data, receive_ns=r.receive_ns)
        bags = w.paths
    out = tmp_path / "out"

    def edit(d):
        d["topics"]["ant1"][key] = value

    proc = run(base.variant(tmp_path, out, bags=bags, config=edit), out)
    assert_error(proc, out, "flight.yaml", f"topics.ant1.{key}", value, *words, before_jobs=True)


@pytest.mark.parametrize("encoding", ["rgb8", "bayer_rggb8", "jpeg"])
def test_wrong_encoding_is_error(base, tmp_path, encoding):
    import cv2
    from pipeline.io.messages import COMPRESSED_IMAGE_TYPE
    from pipeline.sim.bagwriter import BagWriter

    t_end = base.records[0].stamp_ns + 300_000_000
    with BagWriter(tmp_path / "bag", "ros2-sqlite3") as w:
        for r in base.records:
            if r.stamp_ns >= t_end:
                continue
            if r.kind == "range":
                w.add_range(r.topic, r.stamp_ns, r.data, r.min_range, r.max_range, receive_ns=r.receive_ns)
            elif r.topic != "/cam1/image_raw":
                w.add_image(r.topic, r.stamp_ns, r.data, receive_ns=r.receive_ns)
            elif encoding == "jpeg":
                msg = w._ts.types[COMPRESSED_IMAGE_TYPE](
                    header=w._header(r.stamp_ns),
                    format="jpeg",
                    data=np.frombuffer(cv2.imencode(".jpg", r.data)[1].tobytes(), np.uint8),
                )
                w._write(r.topic, COMPRESSED_IMAGE_TYPE, msg, r.stamp_ns, r.receive_ns)
            else:
                w.add_image(r.topic, r.stamp_ns, r.data, encoding=encoding, receive_ns=r.receive_ns)
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=w.paths), out)
    assert_error(
        proc,
        out,
        str(w.paths[0]),
        "/cam1/image_raw",
        repr(encoding),
        "png" if encoding == "jpeg" else "mono8 or mono16",
    )


def test_image_size_differs_from_calibration_is_error(base, short_bag, tmp_path):
    cal = base.calibration()
    cal["ant2"]["camera"]["width"] = 640
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=short_bag, calibration=cal), out)
    assert_error(
        proc, out, str(short_bag[0]), "/cam2/image_raw", "image size", "(320, 240)", "640 x 240", "calibration.yaml"
    )


# ----------------------------------------------------------------------------- stamps: handled


@pytest.fixture(scope="module")
def shuffled_run(base, tmp_path_factory):
    """Stamps out of storage order, repeated, and a burst stored 0.3 s late, chunked by 1 s."""
    root = tmp_path_factory.mktemp("shuffled")
    recs = copy_records(base.records)
    rng = np.random.default_rng(3)
    n = len(recs)
    # swap neighbours in storage order (receive times stay increasing with storage position)
    order = np.arange(n)
    for i in rng.choice(np.arange(0, n - 1, 2), 40, replace=False):
        order[i], order[i + 1] = order[i + 1], order[i]
    recs = [recs[i] for i in order]
    # a burst of 30 messages stored after those 0.3 s later (a backwards jump of the stamps)
    burst = recs[200:230]
    recs = recs[:200] + recs[230:290] + burst + recs[290:]
    # 25 repeated messages (the same stamp, a copy) stored a little later
    dups = [recs[i] for i in rng.choice(n, 25, replace=False)]
    for d in dups:
        recs.insert(min(recs.index(d) + 3, len(recs)), d)
    receive = np.sort(np.array([r.receive_ns for r in base.records]))
    receive = np.concatenate([receive, receive[-1] + 1 + np.arange(len(recs) - n)])
    from dataclasses import replace

    recs = [replace(r, receive_ns=int(t)) for r, t in zip(recs, receive)]
    bag = write_records(recs, root / "bag")
    out = root / "out"
    run(base.variant(root, out, bags=bag, processing={"chunk_seconds": 1.0}), out, check=True)
    return out, len(dups)


def test_stamps_out_of_order_repeated_handled_and_counted(base, shuffled_run):
    out, n_dup = shuffled_run
    prod = read_h5(out / "baseline.h5")
    assert prod.keys() == base.ref.keys()
    for k in prod:  # sorted and de-duplicated: the same product
        np.testing.assert_array_equal(prod[k], base.ref[k], err_msg=k)
    logs = "".join(p.read_text() for p in (out / "logs").glob("*.log"))
    assert "out of stamp order (sorted)" in logs and "duplicates dropped" in logs
    # every duplicate counted once: images per chunk, ranges per side (the stats lines)
    dup = ooo = 0
    for g in ("measure_frames_*.log", "estimate_nominal_*.log"):  # the ranges: in estimate_nominal's job
        for p in (out / "logs").glob(g):
            text = p.read_text()
            dup += sum(int(m) for m in re.findall(r'"duplicates": (\d+)', text))
            ooo += sum(int(m) for m in re.findall(r'"out_of_order": (\d+)', text))
    assert dup == n_dup and ooo > 0


def test_determinism_chunked_run_all_datasets_and_attributes(base, shuffled_run):
    """Besides the values: every attribute of every dataset and of the root, except the
    provenance (its flight config differs: output_dir, processing), equal."""
    out, _ = shuffled_run
    for name in PRODUCTS:
        with h5py.File(out / name, "r") as a, h5py.File(base.out / name, "r") as b:
            assert sorted(a.attrs) == sorted(b.attrs)
            for k in a.attrs:
                if k != "provenance":
                    assert a.attrs[k] == b.attrs[k], k
            names = []
            a.visit(names.append)
            other = []
            b.visit(other.append)
            assert names == other
            for n in names:
                if isinstance(a[n], h5py.Dataset):
                    assert a[n].dtype == b[n].dtype and a[n].shape == b[n].shape, n
                    np.testing.assert_array_equal(a[n][()], b[n][()], err_msg=n)
                assert dict(a[n].attrs).keys() == dict(b[n].attrs).keys(), n
                for k in a[n].attrs:
                    if k not in ("DIMENSION_LIST", "REFERENCE_LIST"):  # object references
                        np.testing.assert_array_equal(a[n].attrs[k], b[n].attrs[k], err_msg=f"{n} {k}")


# ----------------------------------------------------------------------------- frames: flagged


def _occlude(img, uv, r=7):
    """Paint the LEDs at uv (K, 2) with the image's background level."""
    bg = int(np.median(img))
    for u, v in np.atleast_2d(uv):
        u0, v0 = int(round(u)), int(round(v))
        img[max(v0 - r, 0) : v0 + r + 1, max(u0 - r, 0) : u0 + r + 1] = bg


def _spot(img, u, v, peak, sigma=2.0, r=8):
    vv, uu = np.mgrid[
        max(int(v) - r, 0) : min(int(v) + r + 1, img.shape[0]), max(int(u) - r, 0) : min(int(u) + r + 1, img.shape[1])
    ]
    add = peak * np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * sigma**2))
    img[vv, uu] = np.clip(img[vv, uu] + add, 0, 255).astype(img.dtype)


#: Frame index windows (100 Hz, from the flight start) of each fault in the frames run.
FRAME_FAULTS = {
    "glints": ("ant2", 0, 20),  # 5 extra spots in every frame (frame 0: a full search)
    "saturated": ("ant2", 30, 50),  # LED spots saturated
    "gap": ("ant1", 110, 120),  # 10 frames missing: 0.11 s > max_gap_s
    "occ1": ("ant1", 125, 127),  # 1 LED occluded in 2 frames
    "occ2": ("ant1", 133, 136),  # 2 LEDs in 3 frames
    "occ3": ("ant1", 143, 151),  # all 3 LEDs in 8 frames: 0.09 s > max_gap_s
}


@pytest.fixture(scope="module")
def frames_run(base, tmp_path_factory):
    root = tmp_path_factory.mktemp("frames")
    recs = copy_records(base.records)
    rng = np.random.default_rng(5)
    drop = set()
    for side, cam in (("ant1", "/cam1/image_raw"), ("ant2", "/cam2/image_raw")):
        uv = base.truth[f"/frames/{side}/uv_px"]
        for i, r in enumerate(images(recs, cam)):
            for name, (s, a, b) in FRAME_FAULTS.items():
                if s != side or not a <= i < b:
                    continue
                if name == "gap":
                    drop.add(id(r))
                elif name.startswith("occ"):
                    _occlude(r.data, uv[i][: int(name[-1])])
                elif name == "saturated":  # LED peaks ~4x above the 255 DN ceiling
                    bg = np.median(r.data)
                    r.data[...] = np.clip(bg + (r.data.astype(float) - bg) * 5.0, 0, 255).astype(np.uint8)
                elif name == "glints":  # 5 bright spots, at least 30 px from every LED
                    k = 0
                    while k < 5:
                        u, v = rng.uniform(10, 310), rng.uniform(10, 230)
                        if np.min(np.hypot(uv[i][:, 0] - u, uv[i][:, 1] - v)) > 30:
                            _spot(r.data, u, v, peak=rng.uniform(80, 200))
                            k += 1
    recs = [r for r in recs if id(r) not in drop]
    bag = write_records(recs, root / "bag")
    out = root / "out"
    run(base.variant(root, out, bags=bag, processing=PER_FRAME), out, check=True)
    return out, read_h5(out / "baseline.h5")


def _window_t(base, name):
    side, a, b = FRAME_FAULTS[name]
    t = base.truth[f"/frames/{side}/t_gps_s"]
    return t[a], t[b - 1]


def _truth_err_over_sigma(base, prod, rows):
    err = prod["/baseline/length"][rows] - base.truth["/baseline/length"][rows]
    return np.abs(err) / prod["/baseline/length_sigma"][rows]


def test_frame_gap_longer_than_limit_flagged(base, frames_run):
    out, prod = frames_run
    t = prod["/pulse/time"]
    a, b = _window_t(base, "gap")
    # frames before and after the gap: the last/first measured are max_gap_s apart or more
    inside = (t > a + 0.01) & (t < b - 0.01)
    assert inside.sum() > 30
    assert np.all(flags_of(prod, Flag.ANT1_NO_MEASUREMENT)[inside])
    assert not prod["/quality/valid"][inside].any()
    for k in FLOATS:
        assert np.all(np.isnan(prod[k][inside])), k


@pytest.mark.parametrize("name, n_leds", [("occ1", 1), ("occ2", 2), ("occ3", 3)])
def test_led_occlusion_flagged(base, frames_run, name, n_leds):
    out, prod = frames_run
    fr = read_h5(out / "work" / "ant1" / "frames.h5")
    a, b = _window_t(base, name)
    infr = (fr["/t_gps_s"] >= a - 1e-6) & (fr["/t_gps_s"] <= b + 1e-6)
    assert infr.sum() == FRAME_FAULTS[name][2] - FRAME_FAULTS[name][1]
    assert np.all(fr["/status"][infr] & 8)  # PoseStatus.TOO_FEW_LEDS: dropped, no pose
    assert np.all(np.isnan(fr["/q_cam_tgt"][infr]))
    assert np.all(np.isnan(fr["/uv_px"][infr][:, :n_leds]).any(axis=-1))
    t = prod["/pulse/time"]
    inside = (t > a) & (t < b)
    assert np.all(flags_of(prod, Flag.ANT1_FRAMES_DROPPED)[inside])
    gap = (b - a) + 0.02  # between the frames before and after the dropped ones
    if gap > 0.05:  # processing.max_gap_s: no value across the gap
        assert not prod["/quality/valid"][inside].any()
        assert np.all(flags_of(prod, Flag.ANT1_NO_MEASUREMENT)[inside])
    else:  # interpolated across a short gap: valid, informational flag only
        assert prod["/quality/valid"][inside].all()
        assert np.all(_truth_err_over_sigma(base, prod, inside) < 5)
    log = "".join(p.read_text() for p in (out / "logs").glob("measure_frames_ant1_*.log"))
    assert "frames TOO_FEW_LEDS" in log


def test_glints_rejected_counted_and_pose_correct(base, frames_run):
    out, prod = frames_run
    fr = read_h5(out / "work" / "ant2" / "frames.h5")
    a, b = _window_t(base, "glints")
    infr = (fr["/t_gps_s"] >= a - 1e-6) & (fr["/t_gps_s"] <= b + 1e-6)
    full = infr & fr["/full_search"]
    assert full.any()
    # 5 glints (two may merge into one spot) found and rejected, the 3 LEDs assigned
    assert np.all(fr["/n_rejected"][full] >= 4) and np.all(fr["/n_spots"][full] - fr["/n_rejected"][full] == 3)
    assert np.all((fr["/status"][infr] & 8) == 0)  # every frame solved
    # the pose of every frame is the fault-free one (the glints are away from the LEDs)
    ref = read_h5(base.out / "work" / "ant2" / "frames.h5")
    np.testing.assert_allclose(fr["/t_cam_tgt"][infr], ref["/t_cam_tgt"][infr], rtol=0, atol=1e-6)
    log = "".join(p.read_text() for p in (out / "logs").glob("measure_frames_ant2_*.log"))
    assert f"{int(fr['/n_rejected'].sum())} spots rejected" in log or "spots rejected" in log
    t = prod["/pulse/time"]
    rows = (t > a) & (t < b) & prod["/quality/valid"]
    assert rows.sum() > 50
    assert np.all(_truth_err_over_sigma(base, prod, rows) < 5)


def test_saturated_spots_handled_and_counted(base, frames_run):
    out, prod = frames_run
    fr = read_h5(out / "work" / "ant2" / "frames.h5")
    a, b = _window_t(base, "saturated")
    infr = (fr["/t_gps_s"] >= a - 1e-6) & (fr["/t_gps_s"] <= b + 1e-6)
    assert fr["/saturated"][infr].all() and not fr["/saturated"][~infr].any()
    assert np.all((fr["/status"][infr] & 8) == 0)
    # the centres stay on the truth (a flat top is symmetric): within the a-priori sigma
    uv = base.truth["/frames/ant2/uv_px"][np.flatnonzero(infr)]
    assert np.sqrt(np.mean((fr["/uv_px"][infr] - uv) ** 2)) < 0.1
    t = prod["/pulse/time"]
    rows = (t > a) & (t < b)
    # valid, with an informational bit; solved with an inflated centre sigma, the range kept
    assert prod["/quality/valid"][rows].all() and np.all(flags_of(prod, Flag.ANT2_SATURATED)[rows])
    assert not flags_of(prod, Flag.ANT2_SATURATED)[~near(t, [(a, b)], 0.02)].any()
    assert not np.any(fr["/status"][infr] & 4)  # no range rejected as an outlier
    assert np.all(_truth_err_over_sigma(base, prod, rows) < 4)
    assert np.sqrt(np.mean(_truth_err_over_sigma(base, prod, rows) ** 2)) < 1.5
    log = "".join(p.read_text() for p in (out / "logs").glob("measure_frames_ant2_*.log"))
    assert f"{int(fr['/saturated'].sum())} LED spots saturated" in log


def test_frame_faults_leave_other_rows_unchanged(base, frames_run):
    out, prod = frames_run
    t = prod["/pulse/time"]
    wins = [_window_t(base, n) for n in FRAME_FAULTS]
    far = ~near(t, wins, 0.15)
    assert far.sum() > 50
    compare_rows(prod, base.ref_pf, far)
    # next to a fault (outside it and the frame intervals bordering it) the values move by
    # less than their sigma
    close = near(t, wins, 0.15) & ~near(t, wins, 0.011) & prod["/quality/valid"] & base.ref_pf["/quality/valid"]
    d = np.abs(prod["/baseline/length"][close] - base.ref_pf["/baseline/length"][close])
    assert np.all(d < 1.0 * base.ref_pf["/baseline/length_sigma"][close])


# ----------------------------------------------------------------------------- ranges: flagged

RANGE_FAULTS = {  # reading indices (100 Hz from the flight start) of one side's laser
    "ant1": {20: np.nan, 30: np.inf, 40: 0.1, 50: 50.0, **{i: np.nan for i in range(70, 78)}},
    "ant2": {40: "+5mm", 120: "-5mm", **{i: 45.0 for i in range(80, 88)}},
}


@pytest.fixture(scope="module")
def ranges_run(base, tmp_path_factory):
    root = tmp_path_factory.mktemp("ranges")
    recs = copy_records(base.records)
    for side, topic in (("ant1", "/lrf1/range"), ("ant2", "/lrf2/range")):
        rr = sorted((r for r in recs if r.topic == topic), key=lambda r: r.stamp_ns)
        for i, v in RANGE_FAULTS[side].items():
            if isinstance(v, str):
                rr[i].data += float(v[:-2]) * 1e-3
            else:
                rr[i].data = float(v)
    bag = write_records(recs, root / "bag")
    out = root / "out"
    run(base.variant(root, out, bags=bag, processing=PER_FRAME), out, check=True)
    return out, read_h5(out / "baseline.h5")


def _reading_t(out, side, i):
    return read_h5(out / "work" / side / "ranges.h5")["/t_gps_s"][i]


def test_range_invalid_readings_flagged_pose_from_image(base, ranges_run):
    out, prod = ranges_run
    rg = read_h5(out / "work" / "ant1" / "ranges.h5")
    bad = [i for i in RANGE_FAULTS["ant1"]]
    assert not rg["/valid"][bad].any() and rg["/valid"].sum() == rg["/valid"].size - len(bad)
    log = (out / "logs" / "estimate_nominal_ant1.log").read_text()
    assert f"{len(bad)} range readings invalid" in log
    fr = read_h5(out / "work" / "ant1" / "frames.h5")
    a, b = rg["/t_gps_s"][69], rg["/t_gps_s"][78]  # the valid readings around the NaN run
    nor = (fr["/t_gps_s"] > a) & (fr["/t_gps_s"] < b)
    assert nor.sum() >= 7
    assert np.all(fr["/status"][nor] & 2)  # RANGE_MISSING: solved from the image alone
    assert np.all(np.isnan(fr["/range_m"][nor]))
    t = prod["/pulse/time"]
    rows = (t > a + 0.01) & (t < b - 0.01)
    assert np.all(flags_of(prod, Flag.ANT1_RANGE_NOT_USED)[rows])
    assert prod["/quality/valid"][rows].all()
    assert np.all(_truth_err_over_sigma(base, prod, rows) < 5)
    # isolated invalid readings are bridged by the interpolation (gap <= range_max_gap_s)
    for i in (20, 30, 40, 50):
        ti = rg["/t_gps_s"][i]
        k = np.argmin(np.abs(fr["/t_gps_s"] - ti))
        assert np.isfinite(fr["/range_m"][k]) and not fr["/status"][k] & 2


def test_range_spikes_rejected_before_interpolation(base, ranges_run):
    out, prod = ranges_run
    rg = read_h5(out / "work" / "ant2" / "ranges.h5")
    assert list(np.flatnonzero(rg["/outlier"])) == [40, 120]
    assert "2 range readings rejected as outliers" in (out / "logs" / "estimate_nominal_ant2.log").read_text()
    # the frames around the spikes get the range the fault-free run had, to a fraction of sigma
    fr, ref = read_h5(out / "work" / "ant2" / "frames.h5"), read_h5(base.out / "work" / "ant2" / "frames.h5")
    for i in (40, 120):
        ti = rg["/t_gps_s"][i]
        k = np.abs(fr["/t_gps_s"] - ti) < 0.03
        # without the reading the interpolated ranges differ by its noise (sigma 0.1 mm);
        # through it they would be off by ~0.6 x 5 mm
        np.testing.assert_allclose(fr["/range_m"][k], ref["/range_m"][k], rtol=0, atol=5e-4)
        assert not np.any(fr["/status"][k] & 4)
    t = prod["/pulse/time"]
    rows = near(t, [(rg["/t_gps_s"][i], rg["/t_gps_s"][i]) for i in (40, 120)], 0.05)
    d = np.abs(prod["/baseline/length"][rows] - base.ref_pf["/baseline/length"][rows])
    assert np.all(d < base.ref_pf["/baseline/length_sigma"][rows])


def test_range_out_of_range_run_flagged(base, ranges_run):
    out, prod = ranges_run
    rg = read_h5(out / "work" / "ant2" / "ranges.h5")
    a, b = rg["/t_gps_s"][79], rg["/t_gps_s"][88]
    t = prod["/pulse/time"]
    rows = (t > a + 0.01) & (t < b - 0.01)
    assert np.all(flags_of(prod, Flag.ANT2_RANGE_NOT_USED)[rows]) and prod["/quality/valid"][rows].all()
    assert np.all(_truth_err_over_sigma(base, prod, rows) < 5)


def test_range_faults_leave_other_rows_unchanged(base, ranges_run):
    out, prod = ranges_run
    t = prod["/pulse/time"]
    wins = []
    for side, faults in RANGE_FAULTS.items():
        tr = read_h5(out / "work" / side / "ranges.h5")["/t_gps_s"]
        wins += [(tr[i], tr[i]) for i in faults]
    far = ~near(t, wins, 0.15)
    assert far.sum() > 50
    compare_rows(prod, base.ref_pf, far)


# ----------------------------------------------------------------------------- SBET, pulses


@pytest.mark.parametrize(
    "fault, words",
    [
        ("size", ["file size", "not a multiple of the 136-byte SBET record"]),
        ("nan", ["record 100 latitude", "nan", "not finite"]),
        ("latitude", ["record 100 latitude", "2.0", "|latitude| > pi/2"]),
        ("roll", ["record 100 roll", "4.0", "|roll| > pi"]),
    ],
)
def test_sbet_bad_is_error_before_measuring(base, short_bag, tmp_path, fault, words):
    rec = read_sbet_records(Path(base.abs("sbet")))
    if fault == "size":
        data = rec.tobytes() + b"\0" * 17
    else:
        rec = rec.copy()
        col = {"nan": 1, "latitude": 1, "roll": 7}[fault]
        rec[100, col] = {"nan": np.nan, "latitude": 2.0, "roll": 4.0}[fault]
        data = rec.astype("<f8").tobytes()
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=short_bag, sbet=data), out)
    assert_error(proc, out, str(tmp_path / "sbet.out"), *words)
    assert not (out / "work" / "ant1" / "ranges.h5").exists()  # stopped before the frames


@pytest.mark.parametrize(
    "fault, words",
    [
        ("unsorted", ["line 12 column time", "unsorted"]),
        ("duplicated", ["line 12 column time", "duplicated time"]),
    ],
)
def test_pulses_unsorted_or_duplicated_is_error(base, short_bag, tmp_path, fault, words):
    lines = Path(base.abs("pulses")).read_text().splitlines()
    i = 11  # line 12 (line 1 is the header, "index,time")
    index = lines[i].split(",")[0]
    t_from = lines[i - 1] if fault == "duplicated" else lines[i - 2]
    lines[i] = f"{index},{t_from.split(',')[1]}"
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=short_bag, pulses=("\n".join(lines) + "\n").encode()), out)
    assert_error(proc, out, str(tmp_path / "pulses.csv"), *words)


@pytest.fixture(scope="module")
def pos_run(base, tmp_path_factory):
    """SBET with a 0.1 s gap and ending 0.2 s before the last pulse; pulses 0.1 s beyond the
    cameras' span on both ends."""
    root = tmp_path_factory.mktemp("pos")
    rec = read_sbet_records(Path(base.abs("sbet")))
    t = rec[:, 0]
    t_p = base.ref["/pulse/time"]
    gap = (t_p[0] + 0.5, t_p[0] + 0.6)
    end = t_p[-1] - 0.2
    keep = ~((t > gap[0]) & (t < gap[1])) & (t <= end)
    sbet = root / "sbet.out"
    write_sbet_records(rec[keep], sbet)
    dt = t_p[1] - t_p[0]
    extra = np.concatenate([t_p[0] - dt * np.arange(50, 0, -1), t_p, t_p[-1] + dt * np.arange(1, 51)])
    pulses = root / "pulses.csv"
    write_pulses(pulses, extra)
    out = root / "out"
    run(base.variant(root, out, sbet=sbet, pulses=pulses), out, check=True)
    return out, read_h5(out / "baseline.h5"), gap, end


def test_sbet_gap_and_not_covering_flagged(base, pos_run):
    out, prod, gap, end = pos_run
    t = prod["/pulse/time"]
    for rows in ((t > gap[0]) & (t < gap[1]), t > end):
        assert rows.sum() > 10
        assert np.all(flags_of(prod, Flag.POS_NO_DATA)[rows]) and not prod["/quality/valid"][rows].any()
        assert np.all(np.isnan(prod["/baseline/length"][rows]))
    tr = read_h5(out / "trajectories.h5")
    assert np.isnan(tr["/antenna1/orbit/position"]).any()
    log = (out / "logs" / "write_products.log").read_text()
    assert "1 gaps longer than processing.pos_max_gap_s" in log and "outside the SBET span" in log


def test_pulses_outside_measured_span_flagged(base, pos_run):
    out, prod, gap, end = pos_run
    t = prod["/pulse/time"]
    before, after = t < base.ref["/pulse/time"][0], t > base.ref["/pulse/time"][-1]
    assert before.sum() == 50 and after.sum() == 50
    for rows in (before, after):
        assert np.all(flags_of(prod, Flag.OUTSIDE_MEASURED_SPAN)[rows])
        assert not prod["/quality/valid"][rows].any()
    # the original pulses: the fault-free rows, except near the SBET gap and end
    orig = ~(before | after)
    ref_t = base.ref["/pulse/time"]
    far = ~near(ref_t, [gap, (end, ref_t[-1])], 0.15)
    sub = {k: v[orig] for k, v in prod.items()}
    compare_rows(sub, base.ref, far, atol=1e-6)  # ECEF positions: 1e-6 m of 6.4e6 m
    np.testing.assert_array_equal(prod["/pulse/index"], np.arange(t.size))


# ----------------------------------------------------------------------------- calibration, config


def _unit(v):
    v = np.asarray(v, float)
    return (v / np.linalg.norm(v)).tolist()


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda c: c["ant1"]["lrf"].pop("sigma"), ["ant1.lrf.sigma", "required key is missing"]),
        (
            lambda c: c["ant2"]["target"].__setitem__("leds", [[0, 0, 0], [1, 0, 0]]),
            ["ant2.target.leds", "[[0, 0, 0], [1, 0, 0]]"],
        ),
        (
            lambda c: c["ant1"]["camera"]["T_body_cam"].__setitem__("quaternion", [0.0, 0.0, 0.0, 2.0]),
            ["ant1.camera.T_body_cam.quaternion", "[0.0, 0.0, 0.0, 2.0]", "norm 2.0"],
        ),
        (
            lambda c: c["ant2"]["lrf"].__setitem__("direction", [0.0, 0.0, 0.5]),
            ["ant2.lrf.direction", "[0.0, 0.0, 0.5]", "norm 0.5"],
        ),
    ],
    ids=["missing_key", "wrong_shape", "quaternion_not_unit", "beam_not_unit"],
)
def test_calibration_bad_is_error_before_any_job(base, tmp_path, edit, words):
    cal = base.calibration()
    edit(cal)
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, calibration=cal), out)
    assert_error(proc, out, str(tmp_path / "calibration.yaml"), *words, before_jobs=True)


def test_calibration_beam_parallel_to_plate_is_error(base, short_bag, tmp_path):
    cal = base.calibration()
    cal["ant1"]["lrf"]["direction"] = [1.0, 0.0, 0.0]  # the plate faces the camera: n_cam ~ -z
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, bags=short_bag, calibration=cal), out)
    assert_error(
        proc,
        out,
        str(tmp_path / "calibration.yaml"),
        "ant1.lrf.direction",
        "[1.0, 0.0, 0.0]",
        "no sampled frame matches the calibration",
        "parallel to the plate",
    )


def test_calibration_beam_parallel_check_with_a_pose(base):
    """Where the plate's orientation is known, the angle itself is checked (pipeline.calibration)."""
    from scipy.spatial.transform import Rotation
    from pipeline.calibration import check_beam_geometry
    from pipeline.errors import InputError
    from pipeline.io.config import load_calibration
    import dataclasses

    side = load_calibration(base.abs("calibration"))["ant1"]
    bad = dataclasses.replace(side, laser=dataclasses.replace(side.laser, direction=np.array([1.0, 0.0, 0.0])))
    check_beam_geometry(side, Rotation.identity(), name="ant1")
    with pytest.raises(InputError, match="beam nearly parallel to the reflector plate"):
        check_beam_geometry(bad, Rotation.identity(), name="ant1")


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda d: d.__setitem__("colour", "red"), ["colour", "'red'", "unknown key"]),
        (lambda d: d.__setitem__("gps_week", "2316"), ["gps_week", "'2316'", "is not of type 'integer'"]),
        (lambda d: d.__setitem__("pulses", "raw/nope.csv"), ["pulses", "raw/nope.csv", "does not exist"]),
    ],
    ids=["unknown_key", "wrong_type", "missing_path"],
)
def test_flight_config_bad_is_error_before_any_job(base, tmp_path, edit, words):
    out = tmp_path / "out"
    proc = run(base.variant(tmp_path, out, config=edit), out)
    assert_error(proc, out, str(tmp_path / "flight.yaml"), *words, before_jobs=True)


# ----------------------------------------------------------------------------- output directory


@pytest.fixture
def tmpfs(tmp_path):
    """Mount a tmpfs (root only; the test is skipped elsewhere): yields a mount function."""
    mounted = []

    def mount(path, opts):
        path.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True)
        if r.returncode:
            pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
        mounted.append(path)
        return path

    yield mount
    for p in mounted:
        subprocess.run(["umount", "-l", str(p)])


def test_output_dir_not_writable_is_error_before_any_job(base, tmp_path, tmpfs):
    ro = tmpfs(tmp_path / "ro", "ro,size=1M")
    out = ro / "flight"
    proc = run(base.variant(tmp_path, out), out)
    assert_error(proc, out, "flight.yaml", "output_dir", str(out), "not writable", before_jobs=True)
    # a regular file in the way
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = run(base.variant(tmp_path, blocker / "out"), blocker / "out")
    assert_error(proc, blocker / "out", "output_dir", "is not a directory")


def test_disk_full_is_error_nothing_partial(base, short_bag, tmp_path, tmpfs):
    disk = tmpfs(tmp_path / "disk", "size=160k")
    out = disk / "flight"
    # one job at a time: two jobs writing at once can both pass write_h5's free-space check
    proc = run(base.variant(tmp_path, out, bags=short_bag), out, cores=1)
    assert_error(proc, out, "No space left on device", "cannot write", "bytes free")
    assert not list(out.rglob(".*.tmp"))  # no temporary left
    for p in out.rglob("*.h5"):  # every file that is there is complete
        with h5py.File(p, "r"):
            pass


def test_disk_full_while_writing_a_product_leaves_nothing(tmp_path, monkeypatch):
    """The same at the level of write_h5: a failure mid-file removes the temporary."""
    import pipeline.io.h5 as h5mod

    real = h5py.File

    class Failing(real):
        def create_dataset(self, name, **kw):
            if name == "/b":
                raise OSError(28, "No space left on device")
            return super().create_dataset(name, **kw)

    monkeypatch.setattr(h5mod.h5py, "File", Failing)
    with pytest.raises(OSError, match="cannot write .*baseline.h5.*No space left"):
        h5mod.write_h5(tmp_path / "baseline.h5", {"/a": (np.zeros(3), {}), "/b": (np.zeros(3), {})})
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- kill -9, rerun


def test_killed_mid_run_then_rerun_completes(base, tmp_path):
    out = tmp_path / "out"
    flight = base.variant(tmp_path, out)
    cmd = snakemake_cmd(flight, 2, [str(out / p) for p in PRODUCTS])
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and not list((out / "work").glob("ant*/chunk_*.h5")):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # snakemake and every job it started
    proc.wait()
    for p in PRODUCTS:  # never a half-written product under its final name
        if (out / p).exists():
            with h5py.File(out / p, "r"):
                pass
    # Snakemake's lock of the killed run stays: --unlock, then the same command again
    subprocess.run(snakemake_cmd(flight, 1, ["--quiet", "all", "--unlock"]), cwd=REPO, capture_output=True)
    run(flight, out, check=True)
    prod = read_h5(out / "baseline.h5")
    for k in prod:
        np.testing.assert_array_equal(prod[k], base.ref[k], err_msg=k)
    assert not list(out.rglob(".*.tmp"))
