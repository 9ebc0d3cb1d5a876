"""The measurement engine (pipeline.measure.measure_frames): its pieces, the truth, and one engine
for the DAG, the benchmarks and the paper study (identical FrameTables on the same frames)."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.io.bags import REORDER_BUFFER, iter_images
from pipeline.io.h5 import read_h5
from pipeline.measure import (
    FrameTable,
    detect_frames,
    frame_ranges,
    gps_times,
    measure_frames,
    nominal_arrays,
    nominal_from_arrays,
    range_at,
    solve_segments,
    track_segments,
)
from pipeline.timebase import unix_ns_to_gps_s
from pipeline.workflow import context


def test_gps_times_adds_the_offset():
    st = np.array([1_717_236_000_000_000_000, 1_717_236_000_010_000_000], np.int64)
    np.testing.assert_array_equal(gps_times(st, 2316, 18, 0.0012), unix_ns_to_gps_s(st, 2316, 18) + 0.0012)
    assert gps_times(st, 2316, 18, 0.0)[0] == 554418.0


def test_track_segments_group_on_the_grid_and_check_every_frame():
    seen = []
    frames = [(s, None) for s in (5, 9, 10, 19, 20, 41)]
    segs = list(track_segments(iter(frames), 10, check=lambda s, im: seen.append(s)))
    assert [[s for s, _ in g] for g in segs] == [[5, 9], [10, 19], [20], [41]]
    assert seen == [5, 9, 10, 19, 20, 41]
    assert list(track_segments(iter([]), 10)) == []


def test_range_at_reading_times_gives_the_readings():
    # the paper study reads the laser at the frame times: the engine gives back the readings
    t = 554418.0 + 0.01 * np.arange(21)
    r = 8.0 + 1e-3 * np.sin(t * 7.0)
    ranges = {"/t_gps_s": t, "/range_m": r, "/valid": np.ones(21, bool), "/outlier": np.zeros(21, bool)}
    ri, si = range_at(ranges, t, 1e-4, 0.05)
    np.testing.assert_allclose(ri, r, rtol=0, atol=1e-12)
    np.testing.assert_allclose(si, 1e-4, rtol=1e-9)


def test_nominal_arrays_round_trip():
    q, t = nominal_arrays(None)
    assert np.all(np.isnan(q)) and np.all(np.isnan(t)) and nominal_from_arrays(q, t) is None
    pose = (Rotation.from_rotvec([0.01, -0.02, 0.03]), np.array([0.1, 0.0, 8.0]))
    R, tt = nominal_from_arrays(*nominal_arrays(pose))
    assert (R * pose[0].inv()).magnitude() < 1e-15 and np.array_equal(tt, pose[1])


def _same_tables(a: FrameTable, b: FrameTable):
    for f in dataclasses.fields(FrameTable):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert x.dtype == y.dtype and x.shape == y.shape, f.name
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f.name


@pytest.fixture(scope="module")
def small(small_flight):
    sim, out = small_flight
    ctx = context.load(context.run_json_path(out))
    return sim, out, ctx


def test_dag_bench_and_study_paths_give_identical_frame_tables(small):
    """The DAG's chunk tables, the measure_frames step's function run again, the benchmark's path
    (its own decoding of the ranges, the engine's detection and solve) and the paper study's
    path (pipeline.studies.paper.measure_run) on the same frames: identical FrameTables."""
    from pipeline.bench import suite
    from pipeline.studies import paper
    from pipeline.workflow.steps.measure_frames import load_nominal, measure_chunk

    sim, out, ctx = small
    side = "ant1"
    fl, cal = ctx.flight, ctx.calibration[side]
    chunks = [read_h5(out / f"work/{side}/chunk_{i}.h5") for i in range(len(ctx.chunks))]
    dag = FrameTable.concat(FrameTable.from_dict({k[1:]: v for k, v in c.items()}) for c in chunks)
    assert len(dag) > 100
    ranges = read_h5(out / f"work/{side}/ranges.h5")
    nominal = load_nominal(out / f"work/{side}/nominal.h5")
    step = FrameTable.concat(
        measure_chunk(ctx, side, k, ranges, nominal, REORDER_BUFFER)[0] for k in range(len(ctx.chunks))
    )
    _same_tables(step, dag)
    # the benchmark: ranges decoded from the recording by the engine (as decode_ranges does)
    b_cal, b_ranges, kw = suite._engine_inputs(ctx.config_path, side, out)
    for k in ("/t_gps_s", "/range_m", "/valid", "/outlier"):
        np.testing.assert_array_equal(b_ranges[k], ranges[k])
    frames = list(iter_images(ctx.read_bags, fl.topics[side].image))
    assert suite._centres(iter(frames), len(frames), b_cal, b_ranges, kw) == (len(dag), int(dag.full_search.sum()))
    bench = FrameTable.concat(solve_segments(detect_frames(iter(frames), b_cal, b_ranges, **kw), b_cal))
    _same_tables(bench, dag)
    # the paper study's call of the engine (its time base and segment length are the flight's)
    assert (paper.GPS_WEEK, paper.LEAP_SECONDS, paper.RESET_NS, paper.RANGE_MAX_GAP_S) == (
        fl.gps_week,
        fl.leap_seconds,
        int(round(fl.processing.track_reset_s * 1e9)),
        fl.processing.range_max_gap_s,
    )
    _same_tables(paper.measure_run(iter(frames), cal, ranges, nominal), dag)


def test_engine_against_truth(small):
    """Every frame of the small flight measured from its bag: positions within their sigmas of
    the simulator's truth, one full search per 1 s track segment."""
    sim, out, ctx = small
    side = "ant1"
    fl, cal = ctx.flight, ctx.calibration[side]
    from pipeline.workflow.steps.measure_frames import load_nominal

    ranges = read_h5(out / f"work/{side}/ranges.h5")
    tab = measure_frames(
        iter_images(ctx.read_bags, fl.topics[side].image),
        cal,
        ranges,
        gps_week=fl.gps_week,
        leap_seconds=fl.leap_seconds,
        reset_ns=1_000_000_000,
        range_max_gap_s=fl.processing.range_max_gap_s,
        nominal=load_nominal(out / f"work/{side}/nominal.h5"),
    )
    truth = read_h5(sim / "truth.h5")
    tt = truth[f"/frames/{side}/t_gps_s"]
    k = np.searchsorted(tt, tab.t_gps_s)
    k = np.clip(k, 1, tt.size - 1)
    k = np.where(np.abs(tt[k - 1] - tab.t_gps_s) < np.abs(tt[k] - tab.t_gps_s), k - 1, k)
    assert np.all(np.abs(tt[k] - tab.t_gps_s) < 1e-6)  # the time offset applied: the true times
    ok = np.isfinite(tab.t_cam_tgt).all(axis=1)
    assert ok.mean() > 0.99
    e = tab.t_cam_tgt[ok] - truth[f"/frames/{side}/t_cam_tgt"][k[ok]]
    z = e / np.sqrt(np.diagonal(tab.cov_cam_tgt[ok], axis1=1, axis2=2)[:, :3])
    assert np.all((np.sqrt(np.mean(z**2, axis=0)) > 0.7) & (np.sqrt(np.mean(z**2, axis=0)) < 1.4))
    n_seg = len(np.unique(tab.stamp_ns // 1_000_000_000))
    assert int(tab.full_search.sum()) == n_seg
    # the range at each frame is the engine's interpolation of the readings at the frame times
    _, r, rs = frame_ranges(
        tab.stamp_ns,
        cal,
        ranges,
        gps_week=fl.gps_week,
        leap_seconds=fl.leap_seconds,
        max_gap_s=fl.processing.range_max_gap_s,
    )
    np.testing.assert_array_equal(r, tab.range_m)
    np.testing.assert_array_equal(rs, tab.range_sigma_m)
