"""The one source of simulated geometry (pipeline.sim.geometry): used by the simulator and the
studies as the same objects, and the LED layout without a mirror ambiguity."""

import dataclasses
import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.camera import laser_range, project_leds
from pipeline.correspond import assign_without_prior
from pipeline.resection import PoseStatus, solve_poses
from pipeline.sim import flight, geometry
from pipeline.studies import montecarlo, paper

#: isosceles (mirror-symmetric about x = 0): the Monte-Carlo layout before, and its flat version
SYMMETRIC = np.array([[-0.4, -0.2, 0.0], [0.4, -0.2, 0.0], [0.0, 0.35, -0.25]])
SYMMETRIC_FLAT = SYMMETRIC * [1.0, 1.0, 0.0]


def _same(a, b) -> bool:
    """Two sensor-model dataclasses (Camera, Reflector, Laser) with equal fields."""
    return type(a) is type(b) and all(
        np.array_equal(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(a)
    )


def test_mirror_residual_finds_symmetries():
    assert geometry.mirror_residual_m(SYMMETRIC) < 1e-12
    assert geometry.mirror_residual_m(SYMMETRIC_FLAT) < 1e-12
    s = np.sqrt(3.0) / 2
    assert geometry.mirror_residual_m([[0, 0, 0], [1, 0, 0], [0.5, s, 0.2]]) < 1e-12  # equilateral
    # a rotated and shifted copy is as symmetric (or not) as the original
    R = Rotation.from_rotvec([0.3, -1.1, 0.4])
    moved = R.apply(geometry.LEDS_TGT) + [1.0, -2.0, 3.0]
    assert geometry.mirror_residual_m(moved) == pytest.approx(geometry.mirror_residual_m(geometry.LEDS_TGT))


def test_layout_has_no_mirror_ambiguity():
    """No isometry (rotation or reflection) maps the layout onto itself with the LEDs permuted:
    the three sides differ by more than 0.1 m, the best permuting isometry misses by 77 mm."""
    for leds in (geometry.LEDS_TGT, geometry.LEDS_FLAT_TGT):
        sides = sorted(np.linalg.norm(leds[a] - leds[b]) for a, b in ((0, 1), (1, 2), (0, 2)))
        assert np.min(np.diff(sides)) > 0.1
        assert geometry.mirror_residual_m(leds) > 0.07
    # not flat: LED 2 is 0.3 m out of the plate facing the camera
    assert np.ptp(geometry.LEDS_TGT[:, 2]) == pytest.approx(0.3)


@pytest.mark.parametrize("rotvec", [(0.04, -0.06, 0.02), (0.0, 0.0, 0.0), (0.004, -0.006, 0.002)])
def test_layout_identities_found_without_prior(rotvec):
    """Exact spots, no prior: the triple search names the LEDs of the layout, unambiguously; a
    mirror-symmetric flat layout is ambiguous (the swapped identities fit the image and the range
    alike), which is what the layout avoids. (The layout's own flat version is not tested: a
    face-on triangle can have a second P3P root whose range is as close, docs/solver.md.)"""
    for leds, ok in ((geometry.LEDS_TGT, True), (SYMMETRIC_FLAT, False)):
        g = montecarlo.default_geometry(leds, rotvec=rotvec, t=(0.0, 0.0, geometry.TARGET_DISTANCE_M))
        uv = project_leds(g.camera, g.R_cam_tgt, g.t_cam_tgt[None], g.leds_tgt)[0][0]
        r = laser_range(g.laser, g.reflector, g.R_cam_tgt, g.t_cam_tgt[None])[0][0]
        spots = uv[[2, 0, 1]]
        c = assign_without_prior(
            g.camera, g.laser, g.reflector, g.leds_tgt, spots, r, sigma_px=g.sigma_px, sigma_range_m=g.sigma_range_m
        )
        if ok:
            assert not c.ambiguous and list(c.index) == [1, 2, 0]
        else:
            assert c.ambiguous


def test_simulator_and_studies_share_the_geometry():
    # the studies: the same objects
    g = montecarlo.default_geometry()
    assert g.leds_tgt is geometry.LEDS_TGT
    assert _same(g.camera, geometry.camera()) and _same(g.reflector, geometry.reflector())
    assert np.array_equal(g.laser.origin, geometry.LASER_ORIGIN_CAM)
    assert montecarlo.default_geometry(geometry.LEDS_FLAT_TGT).leds_tgt is geometry.LEDS_FLAT_TGT
    # the paper study: its named replication target from the same module, and the same camera
    pg = paper.paper_geometry()
    assert pg.leds_tgt is geometry.PAPER_LEDS_TGT and paper.PAPER_T_TGT_ANT is geometry.PAPER_T_TGT_ANT
    assert paper.LAYOUTS == {"3d": geometry.PAPER_LEDS_TGT, "flat": geometry.PAPER_LEDS_FLAT_TGT}
    assert _same(pg.camera, geometry.camera())
    # the simulator: its defaults are the module's values, and the sides it builds use them
    tgt = flight.DEFAULTS["target"]
    assert tgt["leds"] == geometry.LEDS_TGT.tolist() and tgt["t_tgt_ant"] == geometry.T_TGT_ANT.tolist()
    assert tgt["distance_m"] == geometry.TARGET_DISTANCE_M
    assert {k: flight.DEFAULTS["camera"][k] for k in geometry.CAMERA} == {
        k: (list(v) if k == "distortion" else v) for k, v in geometry.CAMERA.items()
    }
    sides = flight.build_sides(flight.DEFAULTS, np.random.default_rng(0))
    for name, s in sides.items():
        cal = s.calib
        assert _same(cal.camera, geometry.camera())
        assert np.array_equal(cal.leds_tgt, geometry.LEDS_TGT) and np.array_equal(cal.t_tgt_ant, geometry.T_TGT_ANT)
        assert np.array_equal(cal.laser.origin, geometry.LASER_ORIGIN_CAM)
        assert np.array_equal(cal.laser.direction, geometry.LASER_DIRECTION_CAM)
        R, t = geometry.camera_mount(name)
        assert np.allclose(cal.R_body_cam.as_matrix(), R.as_matrix()) and np.array_equal(cal.t_body_cam, t)


def test_paper_replication_target_is_nearly_isosceles():
    """docs/paper.md: LED 0 is 0.808 m and 0.813 m from LEDs 1 and 2, so swapping LEDs 1 and 2
    is almost an isometry (3.7 mm RMS); not exactly. At the study's pose no swapped identities
    are an ambiguity: every twin pose is far from the truth and its range is rejected."""
    r = geometry.mirror_residual_m(geometry.PAPER_LEDS_TGT)
    assert 3.5e-3 < r < 3.9e-3
    L = geometry.PAPER_LEDS_TGT
    assert np.linalg.norm(L[0] - L[1]) == pytest.approx(0.8078, abs=1e-4)
    assert np.linalg.norm(L[0] - L[2]) == pytest.approx(0.8129, abs=1e-4)
    g = paper.paper_geometry()
    uv = project_leds(g.camera, g.R_cam_tgt, g.t_cam_tgt[None], g.leds_tgt)[0][0]
    r = laser_range(g.laser, g.reflector, g.R_cam_tgt, g.t_cam_tgt[None])[0][0]
    perms = [p for p in itertools.permutations(range(3)) if p != (0, 1, 2)]
    s = solve_poses(
        g.camera,
        g.laser,
        g.reflector,
        g.leds_tgt,
        np.array([uv[list(p)] for p in perms]),
        np.full(len(perms), r),
        sigma_px=g.sigma_px,
        sigma_range_m=g.sigma_range_m,
    )
    assert np.all(s.status & PoseStatus.RANGE_OUTLIER)
    assert np.all((s.R_cam_tgt * g.R_cam_tgt.inv()).magnitude() > 1.8)
