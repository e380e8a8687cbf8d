"""Claims about the balls' rolling resistance (``BallsSpec.rolling_resistance``, the
``rolling_resistance`` effect): a ball rolling on the table slows down as the coefficient says,
within the bounds the friction cone sets; the scene asks for it explicitly; backends that do not
model it refuse it by name."""

from __future__ import annotations

import numpy as np
import pytest

from xsim.backends.base import get_backend
from xsim.scene import GRAVITY, SceneError, parse_scene
from xsim.scoop.media import MEDIA, media_spec, scoop_scene

RADIUS, FRICTION, V0 = 0.003, 0.4, 0.2
# MuJoCo's note on the hand's sheet built without bending and links (the ball never touches it)
pytestmark = pytest.mark.filterwarnings("ignore:flex 'sheet' is not rigid:UserWarning")


def _rolling_ball(mu_r: float) -> dict:
    return {"name": "rolling-ball",
            "effects": {"particles": True, "table": True, "friction": True, "rolling_resistance": mu_r > 0,
                        # the hand only hangs there: its sheet needs no bending, damping or links (cheaper)
                        "sheet_bending": False, "sheet_damping": False, "roll_links": False},
            "balls": {"count": 1, "diameter": 2 * RADIUS, "mass": 0.05 / 300, "friction": FRICTION,
                      "rolling_resistance": mu_r}}


def _roll(mu_r: float, t_max: float):
    """A ball set rolling without slipping at V0 along x on the table: its speed along x over
    time until it is below 0.5 V0 or ``t_max`` s have passed, and the build's deviations."""
    mj = pytest.importorskip("mujoco")
    sim = get_backend("mujoco").build(parse_scene(_rolling_ball(mu_r)))
    m, d = sim.model, sim.data
    joint = mj.mj_name2id(m, mj.mjtObj.mjOBJ_JOINT, "ball0")
    qa, va = m.jnt_qposadr[joint], m.jnt_dofadr[joint]
    sim.release_particles()
    d.qpos[qa:qa + 7] = [0.3, 0.0, RADIUS - 1e-5, 1.0, 0.0, 0.0, 0.0]
    d.qvel[va:va + 6] = [V0, 0.0, 0.0, 0.0, V0 / RADIUS, 0.0]
    t, v = [], []
    while d.time < t_max and d.qvel[va] > 0.5 * V0:
        mj.mj_step(m, d)
        t.append(d.time)
        v.append(d.qvel[va])
    return np.array(t), np.array(v), sim.deviations


@pytest.mark.parametrize("mu_r", [0.05, 0.2])
def test_a_rolling_ball_slows_within_the_cone_bounds_of_mu_r_g_over_1_4(mu_r):
    # uncoupled (the DEM model): torque mu_r R N alone; a solid sphere rolling without slipping
    # decelerates at mu_r g / (1 + 2/5). MuJoCo's pyramidal cone shares N with the sliding friction
    # the slowing needs (|f| = mu N / 1.4): fully shared (L1), mu = 1 / (1/mu_r + 1/(1.4 mu_s)).
    uncoupled = mu_r * GRAVITY / 1.4
    shared = GRAVITY / 1.4 / (1 / mu_r + 1 / (1.4 * FRICTION))
    t, v, deviations = _roll(mu_r, 1.0)
    slowing = v < 0.9 * V0  # past the first contact's transient
    a = -float(np.polyfit(t[slowing], v[slowing], 1)[0])
    assert shared <= a <= uncoupled, (a, shared, uncoupled)
    assert [d.what for d in deviations if d.what == "rolling resistance"]


def test_without_rolling_resistance_a_ball_rolls_on():
    t, v, deviations = _roll(0.0, 0.2)  # at mu_r 0.05 it would lose 0.07 m/s by now
    assert t[-1] >= 0.2 - 1e-9 and abs(v[-1] - V0) < 0.002 * V0
    assert not [d for d in deviations if d.what == "rolling resistance"]


def test_the_coefficient_and_the_effect_come_together():
    with pytest.raises(SceneError, match="effects.rolling_resistance needs effects.friction and "
                                         r"balls.rolling_resistance > 0 \(got 0.0\)"):
        parse_scene({**_rolling_ball(0.0), "effects": {**_rolling_ball(0.0)["effects"], "rolling_resistance": True}})
    with pytest.raises(SceneError, match="balls.rolling_resistance = 0.1 needs effects.rolling_resistance = true"):
        parse_scene({**_rolling_ball(0.1), "effects": {**_rolling_ball(0.1)["effects"], "rolling_resistance": False}})


def test_rolling_rice_is_rice_whose_grains_resist_rolling_and_its_scene_asks_for_the_effect():
    for name in ("rice-rolling-0.05", "rice-rolling-0.2"):
        b, rice = media_spec(name), media_spec("rice")
        assert b.model_copy(update={"rolling_resistance": 0.0}) == rice and b.rolling_resistance > 0
        assert scoop_scene("bowl-medium", name, None).effects.rolling_resistance
    assert not scoop_scene("bowl-medium", "rice", None).effects.rolling_resistance
    assert {n for n in MEDIA if MEDIA[n].get("rolling_resistance")} == {"rice-rolling-0.05", "rice-rolling-0.2"}


@pytest.mark.parametrize("backend", ["warp", "pybullet", "newton"])
def test_a_backend_without_rolling_resistance_refuses_it_by_name(backend):
    engine = get_backend(backend)
    assert not engine.can("rolling_resistance")
    with pytest.raises(SceneError, match=f"backend '{backend}' cannot simulate effect\\(s\\) rolling_resistance"):
        engine.build(scoop_scene("bowl-medium", "rice-rolling-0.2", None))
