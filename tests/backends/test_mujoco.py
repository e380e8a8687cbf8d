"""Claims about the MuJoCo flex backend's internals (the shared claims, the roll's shape among
them, are the contract, tests/backends): what its model holds for each scene."""

import pytest

pytest.importorskip("mujoco")

from xsim.backends.mujoco import MujocoBackend  # noqa: E402
from xsim.scene import cup_scene, roll_scene  # noqa: E402


def test_roll_scene_builds_no_contact_geometry():
    m = MujocoBackend.build(roll_scene(60)).model
    assert m.ngeom == 0  # no proxies, no table, no balls
    assert m.flex_contype[0] == 0 and m.flex_conaffinity[0] == 0
    assert m.nbody == 1 + 1 + 293  # world, hand, one body per sheet vertex


def test_cup_scene_builds_balls_but_no_table_or_proxies():
    m = MujocoBackend.build(cup_scene()).model
    assert m.ngeom == 10
    assert m.flex_contype[0] == 1


