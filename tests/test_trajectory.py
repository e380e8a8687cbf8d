"""Claims about the paper's scoop-trajectory pipeline."""

import csv
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from xsim.containers import angle_initial_deg, get_container
from xsim.hand_models.actuation import BUCKETS_DEG
from xsim.scoop.perception import perceive_container
from xsim.scoop.trajectory import (
    DELTA_ANGLE_MAX_DEG,
    DELTA_B_M,
    MotionPlane,
    ScoopSeed,
    SeedPath,
    build_trajectory,
    equal_arc_u,
    fit_seed,
    parameter_bounds,
    piecewise_parabola,
    piecewise_parabola_slope,
    pitch_band_deg,
    pitch_offset_deg,
    standard_form,
    vertex_form,
)

finite = st.floats(-50, 50, allow_nan=False)


@pytest.fixture(scope="module")
def bowl():
    c = get_container("bowl-medium")
    return c, perceive_container(c, pixel_size_m=1e-3)


def _synthetic_seed(k: float) -> ScoopSeed:
    """A seed in a vertical x-z plane with vertex (a, b) = (0.004, -0.02) and anchors at u = +-0.05."""
    a, b = 0.004, -0.02
    u = np.array([-0.05, a, 0.05])
    uv = np.stack([u, k * (u - a) ** 2 + b], 1)
    plane = MotionPlane(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), np.array([0, -1.0, 0]))
    world = plane.to_world(uv[:, 0], uv[:, 1])
    return ScoopSeed(SeedPath("W", "E", world, world), plane, k, a, b, uv)


@given(st.floats(0.01, 100) | st.floats(-100, -0.01), finite, finite)
def test_vertex_form_round_trips(A, B, C):
    k, a, b = vertex_form(A, B, C)
    assert np.allclose(standard_form(k, a, b), (A, B, C), rtol=1e-9, atol=1e-9 * (1 + abs(B) ** 2 / abs(A)))
    u = np.linspace(-1, 1, 7)
    assert np.allclose(k * (u - a) ** 2 + b, A * u**2 + B * u + C, rtol=1e-9, atol=1e-7 * (1 + B * B / abs(A)))


@settings(max_examples=50)
@given(st.floats(1, 200), st.floats(1, 200), st.floats(-0.05, 0.05), st.floats(-0.05, 0.05))
def test_piecewise_parabola_is_c1_at_the_vertex_with_a_curvature_jump(k1, k2, a1, b1):
    eps = 1e-7
    left, right = a1 - eps, a1 + eps
    v = lambda u: piecewise_parabola(u, k1, k2, a1, b1)  # noqa: E731
    dv = lambda u: piecewise_parabola_slope(u, k1, k2, a1, b1)  # noqa: E731
    assert float(v(a1)) == pytest.approx(b1, abs=1e-15)
    assert abs(float(v(right) - v(left))) < 1e-10
    assert abs(float(dv(right) - dv(left))) < 1e-4
    h = 1e-3  # second derivative on each side: 2 k1 (exit, u > a1) and 2 k2 (entry, u < a1)
    d2_right = (v(a1 + 2 * h) - 2 * v(a1 + h) + v(a1)) / h**2
    d2_left = (v(a1 - 2 * h) - 2 * v(a1 - h) + v(a1)) / h**2
    assert float(d2_right) == pytest.approx(2 * k1, rel=1e-6)
    assert float(d2_left) == pytest.approx(2 * k2, rel=1e-6)


def test_slope_is_the_derivative_of_the_curve():
    u = np.linspace(-0.05, 0.05, 101)
    h = 1e-7
    fd = (piecewise_parabola(u + h, 30, 12, 0.003, -0.01) - piecewise_parabola(u - h, 30, 12, 0.003, -0.01)) / (2 * h)
    assert np.allclose(fd, piecewise_parabola_slope(u, 30, 12, 0.003, -0.01), atol=1e-6)


def test_seed_parabola_passes_through_the_three_anchors(bowl):
    _, sk = bowl
    seed = fit_seed(sk, "N")
    uv = seed.anchors_uv
    assert np.allclose(seed.k * (uv[:, 0] - seed.a) ** 2 + seed.b, uv[:, 1], atol=1e-12)
    assert seed.k > 0  # a valley: the centre lies below the two tops


def test_motion_plane_is_right_handed_and_runs_from_the_start_anchor(bowl):
    _, sk = bowl
    for d in ("N", "NE", "E", "SW"):
        seed = fit_seed(sk, d)
        p = seed.plane
        frame = np.stack([p.e1, p.e2, p.normal])
        assert np.allclose(frame @ frame.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(frame) == pytest.approx(1.0)
        assert p.e2[2] > 0.9  # the scoop plane is (nearly) vertical
        assert seed.u_start < seed.anchors_uv[1, 0] < seed.u_end


def test_seed_trajectory_ends_on_the_anchors(bowl):
    _, sk = bowl
    seed = fit_seed(sk, "N")
    tr = build_trajectory(seed, n_waypoints=25)
    assert np.allclose(tr.waypoints[0], seed.path.anchors[0], atol=1e-9)
    assert np.allclose(tr.waypoints[-1], seed.path.anchors[2], atol=1e-9)


def test_trimmed_curve_ends_at_the_anchors_u_or_their_heights(bowl):
    c, sk = bowl
    seed = fit_seed(sk, "E")
    b = parameter_bounds(seed)
    theta = 0.5 * (b.lower + b.upper)
    tr = build_trajectory(seed, theta, angle_initial_deg(c), 15, trim="u")
    uv = seed.plane.to_uv(tr.waypoints[[0, -1]])
    assert np.allclose(uv[:, 0], [seed.u_start, seed.u_end], atol=1e-12)
    tr = build_trajectory(seed, theta, angle_initial_deg(c), 15, trim="height")
    uv = seed.plane.to_uv(tr.waypoints[[0, -1]])
    assert np.allclose(uv[:, 1], [seed.v_start, seed.v_end], atol=1e-12)


@pytest.mark.parametrize("theta_pick", ["seed", "low", "mid", "high"])
def test_waypoints_are_equally_spaced_in_arc_length(bowl, theta_pick):
    _, sk = bowl
    seed = fit_seed(sk, "N")
    b = parameter_bounds(seed)
    theta = {"seed": seed.theta(), "low": b.lower + 1e-6, "mid": 0.5 * (b.lower + b.upper), "high": b.upper}[theta_pick]
    tr = build_trajectory(seed, theta, 60.0, n_waypoints=30)
    k1, k2, a1, b1, _ = theta
    u = seed.plane.to_uv(tr.waypoints)[:, 0]
    speed = lambda x: np.sqrt(1.0 + piecewise_parabola_slope(x, k1, k2, a1, b1) ** 2)  # noqa: E731
    pieces = np.array(
        [quad(speed, lo, hi, points=[a1] if lo < a1 < hi else None, epsabs=0, epsrel=1e-12)[0] for lo, hi in zip(u[:-1], u[1:])]
    )
    assert np.ptp(pieces) / pieces.mean() < 1e-6


def test_equal_arc_u_handles_a_vertex_outside_the_span():
    u = equal_arc_u(0.01, 0.05, 40.0, 10.0, 0.0, 9)
    assert u[0] == 0.01 and u[-1] == 0.05 and np.all(np.diff(u) > 0)


@pytest.mark.parametrize("k", [12.5, -12.5])
def test_bounds_are_the_papers(k):
    seed = _synthetic_seed(k)
    b = parameter_bounds(seed, n_waypoints=21)
    m, s = abs(k), np.sign(k)
    theta = lambda **kw: np.array([kw.get("k1", 5 * k), kw.get("k2", k), kw.get("a1", seed.a), kw.get("b1", seed.b + 0.005), kw.get("dangle", 0.0)])  # noqa: E501,E731
    assert b.contains(theta())
    # k1 in sign(k) (2|k|, 20|k|]
    assert not b.contains(theta(k1=s * 2 * m)) and b.contains(theta(k1=s * 2 * m * (1 + 1e-9)))
    assert b.contains(theta(k1=s * 20 * m)) and not b.contains(theta(k1=s * 20 * m * (1 + 1e-9)))
    # k2 in sign(k) (0.8|k|, 1.2|k|]
    assert not b.contains(theta(k2=s * 0.8 * m)) and b.contains(theta(k2=s * 1.2 * m))
    assert not b.contains(theta(k2=s * 1.2 * m * (1 + 1e-9)))
    # b1 in (b, b + 0.01]
    assert DELTA_B_M == 0.01
    assert not b.contains(theta(b1=seed.b)) and b.contains(theta(b1=seed.b + DELTA_B_M))
    assert not b.contains(theta(b1=seed.b + DELTA_B_M + 1e-9))
    # dangle in [-40, 40]
    assert DELTA_ANGLE_MAX_DEG == 40.0
    assert b.contains(theta(dangle=-40.0)) and b.contains(theta(dangle=40.0))
    assert not b.contains(theta(dangle=40.001))
    # a1 in [a_lo, a_hi]: the seed trajectory's waypoints either side of its centre waypoint
    if k > 0:
        u = build_trajectory(seed, n_waypoints=21).u
        centre = int(np.argmin(np.abs(u - seed.a)))
        assert (b.lower[2], b.upper[2]) == (u[centre - 1], u[centre + 1])
        assert b.contains(theta(a1=u[centre - 1])) and not b.contains(theta(a1=u[centre + 1] + 1e-9))


def test_the_seed_theta_sits_just_outside_the_open_k1_and_b1_bounds():
    seed = _synthetic_seed(12.5)
    assert not parameter_bounds(seed).contains(seed.theta())


@pytest.mark.parametrize(
    "angle_initial, dangle, bucket",
    [(100.8, 0.0, 100.0), (100.8, -40.0, 60.0), (20.0, -40.0, 20.0), (119.5, 40.0, 120.0),
     (49.0, 0.0, 40.0), (51.0, 0.0, 60.0), (0.0, 0.0, 20.0), (150.0, -10.0, 120.0)],
)
def test_roll_bucket_is_the_nearest_bucket_of_the_clamped_roll(bowl, angle_initial, dangle, bucket):
    _, sk = bowl
    seed = fit_seed(sk, "N")
    theta = seed.theta(dangle)
    tr = build_trajectory(seed, theta, angle_initial)
    assert tr.roll_bucket_deg == bucket
    clamped = min(max(angle_initial + dangle, 20.0), 120.0)
    assert bucket == min(BUCKETS_DEG, key=lambda a: abs(a - clamped))


def test_pitch_band_is_monotone_and_shifted_per_bucket():
    tilt = np.linspace(-90, 90, 181)
    for bucket in BUCKETS_DEG:
        pitch = pitch_band_deg(tilt, bucket)
        assert np.all(np.diff(pitch) >= 0)
        assert pitch_band_deg(0.0, bucket) == pytest.approx(pitch_offset_deg(bucket))
    assert pitch_offset_deg(20.0) == 0.0
    offsets = [pitch_offset_deg(b) for b in BUCKETS_DEG]
    assert np.all(np.diff(offsets) > 0)  # a smaller cone needs more pitch to keep its lip level
    with pytest.raises(ValueError, match="roll bucket"):
        pitch_band_deg(0.0, 130.0)


def test_tilt_follows_the_scoop_down_then_up(bowl):
    _, sk = bowl
    tr = build_trajectory(fit_seed(sk, "N"), n_waypoints=21)
    assert tr.tilt_deg[0] < -20 and tr.tilt_deg[-1] > 20
    assert abs(tr.tilt_deg[len(tr.tilt_deg) // 2]) < 10
    assert tr.pitch_rad.shape == (21,) and tr.waypoints.shape == (21, 3)


def test_exports_are_readable_by_a_controller(bowl, tmp_path):
    c, sk = bowl
    tr = build_trajectory(fit_seed(sk, "N"), angle_initial_deg=angle_initial_deg(c), n_waypoints=11)
    tr.to_json(tmp_path / "t.json")
    tr.to_csv(tmp_path / "t.csv")
    data = json.loads((tmp_path / "t.json").read_text())
    assert np.allclose(data["waypoints"], tr.waypoints)
    assert np.allclose(data["pitch_rad"], tr.pitch_rad)
    assert data["roll_bucket_deg"] == tr.roll_bucket_deg
    assert list(data["theta"]) == ["k1", "k2", "a1", "b1", "dangle_deg"]
    rows = list(csv.DictReader((tmp_path / "t.csv").open()))
    assert len(rows) == 11
    xyz = np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in rows])
    assert np.allclose(xyz, tr.waypoints, atol=1e-9)
    assert {float(r["roll_bucket_deg"]) for r in rows} == {tr.roll_bucket_deg}


def test_bad_theta_and_trim_are_rejected(bowl):
    _, sk = bowl
    seed = fit_seed(sk, "N")
    with pytest.raises(ValueError, match="5 values"):
        build_trajectory(seed, [1.0, 2.0])
    with pytest.raises(ValueError, match="trim"):
        build_trajectory(seed, trim="sideways")
    with pytest.raises(ValueError, match="compass direction"):
        fit_seed(sk, "UP")


def test_the_flange_carries_the_papers_band_pitch_and_the_hand_the_45_degree_mount():
    """pitch_rad is the hand's: band pitch - 45 deg; mapped to the flange it is the band pitch."""
    from xsim.scoop.pose import flange_pose, hand_rotation, heading
    from xsim.scoop.trajectory import seed_trajectory
    from xsim.scoop.trajectory import MOUNT_PITCH_DEG

    traj, _ = seed_trajectory("bowl-medium")
    band = pitch_band_deg(np.append(traj.tilt_deg, traj.tilt_deg[-1]), traj.roll_bucket_deg)
    assert MOUNT_PITCH_DEG == -45.0
    assert np.allclose(np.rad2deg(traj.pitch_rad), band - 45.0)
    f = heading(traj.waypoints)
    for p_hand, p_band in zip(traj.pitch_rad, np.deg2rad(band)):
        R_flange = flange_pose(hand_rotation(p_hand, f), np.zeros(3))[:3, :3]
        assert np.allclose(R_flange, hand_rotation(p_band, f), atol=1e-12)


def test_poses_at_is_each_segments_two_keyframe_slerp_bit_for_bit():
    """The commanded poses, evaluated for all times at once, are the slerp and the linear
    interpolation between the two keyframes around each time (the last keyframe after the end),
    to the last bit: times on a control grid, on the keyframes themselves and past the end."""
    from xsim.scoop.config import ScoopConfig
    from xsim.scoop.media import scoop_scene
    from xsim.scoop.pose import plan_motion, poses_at, slerp_many
    from xsim.scoop.trajectory import seed_trajectory

    config = ScoopConfig()
    traj, spec = seed_trajectory("bowl-medium")
    scene = scoop_scene("bowl-medium", "10-balls", spec, seed=0, roll_deg=traj.roll_bucket_deg)
    frames = plan_motion(scene, scene.hand_rotation(), np.asarray(scene.hand.position, float), config)
    times = np.array([fr.t for fr in frames])
    ts = np.concatenate([np.arange(1, 400) * 0.0037, times, [times[-1] + 0.5]])
    R, p = poses_at(frames, ts)
    for i, t in enumerate(ts):
        k = int(np.searchsorted(times, t, side="right"))
        if k == len(frames):
            want_R, want_p = frames[-1].R, frames[-1].p
        else:
            a, b = frames[k - 1], frames[k]
            s = (t - a.t) / (b.t - a.t)
            want_R, want_p = slerp_many(a.R, b.R, np.array([s]))[0], a.p + s * (b.p - a.p)
        assert np.array_equal(R[i], want_R) and np.array_equal(p[i], want_p), (i, t)
