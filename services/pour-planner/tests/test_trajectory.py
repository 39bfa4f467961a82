import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from labpour.planner.trajectory import (
    GripGeometry,
    PourProfile,
    base_path,
    exit_point_drift,
    paper_tcp_offset,
    tcp_offset,
    urscript_program,
    wrist_only_path,
)

BOTTLE = GripGeometry(0.0762, 0.551761)
FLASK = GripGeometry(0.166, 0.0)


@pytest.mark.parametrize("grip", [BOTTLE, FLASK, GripGeometry(0.1, 1.2)])
def test_both_paper_branches_equal_a_rotation_about_the_exit_point(grip):
    theta = np.linspace(0.0, math.radians(140), 801)
    paper = paper_tcp_offset(theta, grip.lever_m, grip.alpha_start_rad)
    ours = tcp_offset(theta, grip)
    np.testing.assert_allclose(ours[:, 0], -paper[:, 0], atol=1e-12)  # paper x points away from the pour
    np.testing.assert_allclose(ours[:, 1], paper[:, 1], atol=1e-12)
    # the TCP keeps its distance l from the exit point
    rel = ours - grip.cor_from_tcp
    np.testing.assert_allclose(np.linalg.norm(rel, axis=1), grip.lever_m, atol=1e-12)


def test_paper_branches_meet_at_alpha_start():
    a = BOTTLE.alpha_start_rad
    below = paper_tcp_offset(a - 1e-9, BOTTLE.lever_m, a)
    above = paper_tcp_offset(a + 1e-9, BOTTLE.lever_m, a)
    np.testing.assert_allclose(below, above, atol=1e-8)
    # at θ = α_start the TCP is level with the exit point
    assert paper_tcp_offset(a, BOTTLE.lever_m, a)[1] == pytest.approx(BOTTLE.lever_m * math.sin(a))


def test_flask_release_formula():
    # α_start = 0: the TCP moves by (l(1 - cos θ), l sin θ) towards the pour and upwards
    theta = np.radians([5.0, 20.0, 45.0])
    off = tcp_offset(theta, FLASK)
    np.testing.assert_allclose(off[:, 0], FLASK.lever_m * (1 - np.cos(theta)), atol=1e-12)
    np.testing.assert_allclose(off[:, 1], FLASK.lever_m * np.sin(theta), atol=1e-12)


def test_profile_rotates_holds_and_returns():
    p = PourProfile(math.radians(10), math.radians(40), 1.5)
    assert p.duration_s == pytest.approx(9.5)
    assert float(p.angle(2.0)) == pytest.approx(math.radians(20))
    assert float(p.angle(4.5)) == pytest.approx(math.radians(40))
    assert float(p.angle(7.5)) == pytest.approx(math.radians(20))
    assert float(p.angle(p.duration_s)) == pytest.approx(0.0, abs=1e-12)
    t = p.sample_times()
    assert t[0] == 0 and t[-1] == pytest.approx(p.duration_s)
    assert np.allclose(np.diff(t)[:-1], 1 / 500)
    with pytest.raises(ValueError):
        PourProfile(0.0, 1.0, 1.0)


@pytest.mark.parametrize("grip", [BOTTLE, FLASK])
@pytest.mark.parametrize("direction", [[1, 0, 0], [0, -1, 0], [0.6, 0.8, 0]])
def test_exit_point_stays_fixed_in_base_frame(grip, direction):
    start = np.array([0.35, -0.2, 0.3, 2.2, -2.2, 0.1])
    p = PourProfile(math.radians(15), math.radians(85), 1.0)
    path = base_path(start, grip, p, p.sample_times(), np.array(direction, float))
    drift = exit_point_drift(path, start)
    assert drift.max() < 1e-9
    # the naive wrist rotation moves the exit point by up to 2 l sin(θ/2)
    naive = wrist_only_path(start, p, p.sample_times(), np.array(direction, float))
    naive_drift = exit_point_drift(
        type(naive)(naive.t_s, naive.angle_rad, naive.tcp_poses, path.exit_point, naive.rotation_axis), start
    )
    assert naive_drift.max() == pytest.approx(2 * grip.lever_m * math.sin(p.stop_angle_rad / 2), rel=1e-6)


def test_urscript_has_timed_moves_and_the_hold():
    start = np.array([0.35, -0.2, 0.3, 0.0, 3.14, 0.0])
    p = PourProfile(math.radians(10), math.radians(30), 0.6)
    path = base_path(start, BOTTLE, p, p.waypoint_times())
    script = urscript_program(path)
    assert script.startswith("def labpour_pour():")
    assert "sleep(0.6000)" in script
    moves = [ln for ln in script.splitlines() if ln.strip().startswith("movel")]
    # one approach move plus one per segment, less the hold segment
    assert len(moves) == 1 + (len(path.t_s) - 1) - 1
    assert script.rstrip().endswith("labpour_pour()")


def test_tool_poses_are_the_start_pose_turned_as_scipy_turns_it():
    # the path's explicit formulas against scipy's Rotation: random start poses (small and large rotation vectors,
    # some near a half turn), pour directions and profiles
    rng = np.random.default_rng(4)
    for _ in range(200):
        rotvec = rng.normal(size=3)
        rotvec *= rng.choice([1e-7, 0.3, 2.0, math.pi - 1e-6]) / np.linalg.norm(rotvec)
        start = np.concatenate([rng.uniform(-0.4, 0.4, 3), rotvec])
        direction = np.array([*rng.normal(size=2), 0.0])
        p = PourProfile(math.radians(rng.uniform(5, 30)), math.radians(rng.uniform(1, 175)), rng.uniform(0, 3))
        path = base_path(start, BOTTLE, p, p.waypoint_times(), direction)
        turns = Rotation.from_rotvec(path.angle_rad[:, None] * path.rotation_axis[None, :])
        positions = path.exit_point + turns.apply(start[:3] - path.exit_point)
        orientations = turns * Rotation.from_rotvec(start[3:])
        assert np.allclose(path.tcp_poses[:, :3], positions, rtol=0, atol=1e-12)
        # the same orientation (a half turn has two rotation vectors), and as_rotvec's where it is unique
        assert np.allclose((Rotation.from_rotvec(path.tcp_poses[:, 3:]) * orientations.inv()).magnitude(), 0, atol=1e-9)
        unique = orientations.magnitude() < math.pi - 1e-6
        assert np.allclose(path.tcp_poses[unique, 3:], orientations.as_rotvec()[unique], rtol=0, atol=1e-12)
