"""Claims about the shape metrics (they recover known shapes) and the container-distance metric."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from xsim.hand_models import BUCKETS_DEG, Hand, Material, build_sheet
from xsim.metrics import chamfer, fit_cone, fit_rim, shape_metrics


@pytest.mark.parametrize("seed", range(5))
def test_cone_fit_recovers_a_synthetic_noisy_cone_within_0_2_degree(seed):
    rng = np.random.default_rng(seed)
    half = np.deg2rad(rng.uniform(35, 75))
    s = rng.uniform(0.005, 0.05, 400)
    az = rng.uniform(0, 2 * np.pi, 400)
    local = np.stack([s * np.sin(half) * np.cos(az), s * np.sin(half) * np.sin(az), s * np.cos(half)], 1)
    R = Rotation.random(random_state=seed).as_matrix()
    apex = rng.uniform(-0.1, 0.1, 3)
    pts = local @ R.T + apex + rng.normal(scale=2e-4, size=local.shape)
    fit = fit_cone(pts)
    assert np.rad2deg(abs(fit.half_angle - half)) < 0.2
    assert np.linalg.norm(fit.apex - apex) < 1e-3
    assert abs(fit.axis @ R[:, 2]) > np.cos(np.deg2rad(0.5))


def test_rim_fit_measures_out_of_roundness_of_an_ellipse():
    t = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    pts = np.stack([0.042 * np.cos(t), 0.040 * np.sin(t), np.zeros_like(t)], 1) + [0.01, 0.02, 0.3]
    fit = fit_rim(pts)
    assert fit.out_of_round == pytest.approx(0.002, abs=1e-4)
    assert fit.radius == pytest.approx(0.041, abs=3e-4)


@pytest.mark.parametrize("roll", BUCKETS_DEG)
def test_shape_metrics_of_the_ideal_cone_are_the_developable_values(roll):
    hand = Hand(build_sheet(), Material(), np.deg2rad(roll))
    m = shape_metrics(hand, hand.cone.positions(hand.mesh))
    ideal = hand.cone.summary()
    assert m.half_angle_deg == pytest.approx(ideal["half_angle_deg"], abs=0.01)
    assert m.rim_diameter_mm == pytest.approx(ideal["rim_diameter_mm"], abs=0.01)
    assert m.depth_mm == pytest.approx(ideal["depth_mm"], abs=0.01)
    assert m.out_of_round_mm < 0.01 and m.apex_offset_mm < 0.01


def test_chamfer_is_zero_for_identical_sheets_and_the_shift_for_shifted_ones():
    pts = np.random.default_rng(0).uniform(size=(300, 3))
    assert chamfer(pts, pts) == 0.0
    # Two parallel square grids 2 mm apart: every nearest neighbour is straight across.
    g = np.stack(np.meshgrid(np.linspace(0, 0.1, 21), np.linspace(0, 0.1, 21)), -1).reshape(-1, 2)
    a = np.c_[g, np.zeros(len(g))]
    assert chamfer(a, a + [0, 0, 0.002]) == pytest.approx(0.002, rel=1e-9)


# --- the container's sampled surface: branch and bound gives what a full fine query gives ------
from hypothesis import given, settings as hyp_settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@hyp_settings(max_examples=60, deadline=None)
@given(container=st.sampled_from(["bowl-medium", "square-big", "plate-small", "irregular-medium"]),
       centre=st.tuples(st.floats(-0.09, 0.09), st.floats(-0.09, 0.09), st.floats(-0.01, 0.16)),
       spread=st.floats(0.0005, 0.03), seed=st.integers(0, 2**16),
       below=st.sampled_from([np.inf, 0.08, 0.03, 0.01, 0.003]))
def test_the_container_distance_is_the_fine_querys_exact_one_below_exact_within_and_never_under_it(
        container, centre, spread, seed, below):
    from xsim.scoop.clearance import container_surface

    surface = container_surface(container)
    x = np.asarray(centre) + np.random.default_rng(seed).normal(scale=spread, size=(76, 3))
    d, _ = surface.fine.query(x, distance_upper_bound=below)
    truth = d.min()  # inf where nothing is nearer than below
    assert surface.nearest(x, below) == truth
    near = surface.nearest(x, below, exact_within=0.02)
    if near < 0.02 or truth < 0.02:
        assert near == truth
    elif np.isfinite(near):
        assert truth <= near <= truth + surface.cover and near < below
    else:  # nothing nearer than below, or only the coarse distance beyond it says so
        assert truth == np.inf or truth + surface.cover >= below


def test_every_sample_lies_within_the_stated_cover_of_a_coarse_point_and_the_cover_is_a_few_mm():
    from xsim.scoop.clearance import container_surface

    surface = container_surface("bowl-medium")
    assert surface.coarse.query(surface.points)[0].max() <= surface.cover
    assert 0.001 < surface.cover < 0.006 and surface.coarse.n < surface.fine.n / 10
