"""Claims about the virtual depth camera and the ring-compass skeleton."""

import numpy as np
import pytest

from xsim.containers import CONTAINERS, COMPASS_DIRECTIONS, get_container
from xsim.scoop.perception import (
    DEFAULT_LEVEL_FRACS,
    camera_over,
    container_mask,
    load_depth,
    perceive,
    perceive_container,
    perceive_files,
    render_depth,
    save_depth,
    save_intrinsics,
    table_mesh,
)

NAMES = list(CONTAINERS)


def _compass_error(container, skeleton):
    """Worst 3-D distance (m) of the perceived compass points from the analytic ones."""
    worst = 0.0
    for ring, z in zip(skeleton.points, skeleton.level_heights):
        truth = container.inner_compass_points(float(container.level_frac(z)))
        worst = max(worst, float(np.linalg.norm(ring - truth, axis=1).max()))
    return worst


@pytest.mark.parametrize("name", NAMES)
def test_perception_recovers_every_compass_point_within_2_mm(name):
    c = CONTAINERS[name]
    sk = perceive_container(c, pixel_size_m=0.5e-3)
    assert sk.points.shape == (len(DEFAULT_LEVEL_FRACS), 8, 3)
    assert sk.directions == COMPASS_DIRECTIONS
    assert sk.level_names == ("bottom", "mid1", "mid2", "top")
    assert _compass_error(c, sk) < 2e-3


@pytest.mark.parametrize("name", NAMES)
def test_observed_floor_and_rim_heights_match_the_container(name):
    c = CONTAINERS[name]
    sk = perceive_container(c, pixel_size_m=1e-3)
    assert sk.floor_height == pytest.approx(c.base_thickness, abs=0.5e-3)
    assert sk.rim_height == pytest.approx(c.height, abs=0.5e-3)
    assert np.allclose(sk.centre[:2], c.ring_centroid(DEFAULT_LEVEL_FRACS[0])[:2], atol=1e-3)


def test_north_is_plus_y_and_east_is_plus_x():
    sk = perceive_container(get_container("square-medium"), pixel_size_m=1e-3)
    top = sk.points[-1]
    n, e, s, w = (top[sk.direction_index(d)] for d in "NESW")
    assert n[1] > 0.04 and s[1] < -0.04 and abs(n[0]) < 1e-3
    assert e[0] > 0.04 and w[0] < -0.04 and abs(e[1]) < 1e-3


def test_profiles_climb_from_base_to_rim():
    sk = perceive_container(get_container("bowl-medium"), pixel_size_m=1e-3)
    for profile in sk.profiles().values():
        assert np.all(np.diff(profile[:, 2]) > 0)
        r = np.hypot(*(profile[:, :2] - sk.centre[:2]).T)
        assert np.all(np.diff(r) > 0)  # the bowl flares out


def test_table_frame_without_pose_gives_the_same_skeleton():
    c = get_container("irregular-medium")
    cam = camera_over(c, pixel_size_m=1e-3)
    depth = render_depth([c.mesh(), table_mesh()], cam)
    posed = perceive(depth, cam)
    bare = perceive(depth, cam.intrinsics)  # world = table frame, camera above its origin
    assert np.allclose(posed.points, bare.points, atol=1e-6)


def test_a_mask_from_a_file_replaces_the_depth_segmentation(tmp_path):
    c = get_container("plate-small")
    cam = camera_over(c, pixel_size_m=1e-3)
    depth = render_depth([c.mesh(), table_mesh()], cam)
    mask = container_mask(depth, cam.intrinsics)
    np.save(tmp_path / "mask.npy", mask)
    save_depth(tmp_path / "depth.npy", depth)
    save_intrinsics(tmp_path / "camera.json", cam)
    from_files = perceive_files(tmp_path / "depth.npy", tmp_path / "camera.json", tmp_path / "mask.npy")
    assert np.allclose(from_files.points, perceive(depth, cam).points, atol=1e-9)
    assert _compass_error(c, from_files) < 2e-3


def test_png_depth_round_trips_in_millimetres(tmp_path):
    c = get_container("bowl-small")
    cam = camera_over(c, pixel_size_m=1e-3)
    depth = render_depth([c.mesh(), table_mesh()], cam)
    save_depth(tmp_path / "depth.png", depth)
    back = load_depth(tmp_path / "depth.png")
    assert back.shape == depth.shape
    assert np.nanmax(np.abs(back - depth)) <= 0.5e-3 + 1e-12


def test_empty_scene_is_rejected_with_one_clear_line():
    cam = camera_over(get_container("bowl-small"), pixel_size_m=2e-3)
    depth = render_depth([], cam)
    with pytest.raises(ValueError, match="empty scene") as err:
        perceive(depth, cam)
    assert "\n" not in str(err.value)


def test_table_without_container_is_rejected_with_one_clear_line():
    cam = camera_over(get_container("bowl-small"), pixel_size_m=2e-3)
    depth = render_depth([table_mesh()], cam)
    with pytest.raises(ValueError, match="no container") as err:
        perceive(depth, cam)
    assert "\n" not in str(err.value)


def test_depth_image_of_wrong_size_is_rejected():
    cam = camera_over(get_container("bowl-small"), pixel_size_m=2e-3)
    with pytest.raises(ValueError, match="does not match"):
        perceive(np.ones((3, 4)), cam)


@pytest.mark.parametrize("reading", ["table", "none"])
def test_pixels_dropped_along_a_ring_are_filled_and_the_skeleton_stays_within_2_mm(reading):
    """A depth image whose container diagonal reads the table (a ray slipping through a mesh edge)
    or nothing (a camera's dropout), one pixel in every three: every ring still closes, and the
    compass points stay within 2 mm; a gap larger than the fill limit stays a gap."""
    from xsim.scoop.perception import HOLE_MAX_PX, height_field, table_plane

    c = get_container("square-medium")
    cam = camera_over(c, pixel_size_m=0.5e-3)
    depth = render_depth([c.mesh(), table_mesh()], cam)
    mask = container_mask(depth, cam.intrinsics)
    table = float(np.nanmax(depth))
    holed = depth.copy()
    ys, xs = np.nonzero(mask)
    diagonal = [(y, y) for y in range(ys.min() + 10, ys.max() - 10, 3) if mask[y, y]]
    for y, x in diagonal:
        holed[y, x] = table if reading == "table" else np.nan
    sk = perceive(holed, cam, mask=mask)
    assert _compass_error(c, sk) < 2e-3
    plane = table_plane(depth, cam.intrinsics, exclude=mask)
    hf = height_field(holed, cam, mask, plane)
    assert all(hf.valid[y, x] for y, x in diagonal)
    big = depth.copy()
    cy, cx = int(np.median(ys)), int(np.median(xs))
    big[cy - 3:cy + 3, cx - 3:cx + 3] = table  # 36 pixels > HOLE_MAX_PX
    assert 36 > HOLE_MAX_PX and not height_field(big, cam, mask, plane).valid[cy, cx]
