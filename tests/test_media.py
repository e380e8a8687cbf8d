"""Claims about the scooping media and scene: the stated sizes, rice's mass, the effects a scoop needs."""

import numpy as np
import pytest

from xsim.scoop.media import MEDIA, SCOOP_EFFECTS, media_spec, scoop_scene
from xsim.scene import EFFECTS, SceneError

TRAJ = {"waypoints": [(0.0, 0.05, 0.05), (0.0, -0.05, 0.05)], "pitch_rad": [0.0, 0.0], "speed": 0.1}


def test_balls_are_15_mm_and_1_8_g():
    for name, count in (("10-balls", 10), ("20-balls", 20)):
        b = media_spec(name)
        assert (b.count, b.diameter, b.mass) == (count, 0.015, 1.8e-3)


@pytest.mark.parametrize("name, count", [("rice", 300), ("rice-150", 150), ("rice-600", 600)])
def test_rice_is_50_g_of_grains_with_rice_density(name, count):
    b = media_spec(name)
    assert b.count == count and b.count * b.mass == pytest.approx(0.050)
    grain_density = b.mass / (np.pi / 6 * b.diameter**3)
    assert 1400 <= grain_density <= 1500  # kg/m^3, rice kernels


def test_unknown_media_is_named():
    with pytest.raises(SceneError, match="unknown media 'sand'; allowed: 10-balls, 20-balls, rice"):
        media_spec("sand")


def test_scoop_scene_turns_on_every_scooping_effect_and_the_grip():
    scene = scoop_scene("bowl-medium", "10-balls", TRAJ, seed=3, roll_deg=60)
    assert set(scene.effects.enabled()) == set(SCOOP_EFFECTS)
    # rolling resistance only where the medium's grains resist rolling (rice-rolling-*)
    assert set(EFFECTS) - set(SCOOP_EFFECTS) == {"sheet_self_collision", "rolling_resistance"}
    assert scene.hand.grip and scene.balls.seed == 3 and scene.container == "bowl-medium"
    assert scene.settings["mujoco"]["dt"] == 0.001
    # the hand rolls clear of the container: apex well above the rim, opening up
    assert scene.hand.position[2] > scene.container_model().height + 0.05
    assert scene.hand.axis == (0.0, 0.0, 1.0)


def test_scoop_scene_rejects_unknown_container():
    with pytest.raises(SceneError, match="unknown container 'vase'"):
        scoop_scene("vase", "10-balls", TRAJ)


def test_every_medium_fits_every_container():
    from xsim.placement import container_starts
    from xsim.containers import CONTAINERS

    for c in CONTAINERS:
        for m in MEDIA:
            x = container_starts(scoop_scene(c, m, TRAJ))
            assert len(x) == media_spec(m).count
