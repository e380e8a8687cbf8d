"""The mujoco-warp backend's own claims beyond the contract: how it says it is missing, how it
refuses a bad device, and that a scene overflowing its contact allowance stops with the setting's
name (not a silent drop of contacts)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from xsim.backends.base import BackendUnavailable, get_backend
from xsim.scene import SceneError, roll_scene


def test_without_the_gpu_extra_the_backend_is_unavailable_with_its_install_hint():
    code = ("import sys; sys.modules['mujoco_warp'] = None\n"
            "from xsim.backends.base import get_backend, BackendUnavailable\n"
            "try:\n    get_backend('mujoco-warp')\nexcept BackendUnavailable as e:\n    print('UNAVAILABLE', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    line = [s for s in out.stdout.splitlines() if s.startswith("UNAVAILABLE")]
    assert line and "pip install 'xsim[gpu]'" in line[0], out.stdout


def _backend():
    try:
        return get_backend("mujoco-warp")
    except BackendUnavailable as err:
        pytest.skip(str(err))


def test_a_device_that_is_not_one_is_refused_in_one_line():
    b = _backend()
    with pytest.raises(SceneError, match="mujoco-warp setting 'device'='tpu'") as err:
        b.build(roll_scene(60), device="tpu")
    assert "\n" not in str(err.value)


@pytest.mark.slow  # MJWarp's contact kernels compile for the CPU first (minutes)
def test_more_contacts_than_nconmax_stop_with_the_settings_name_and_the_scenes_own_size_fits():
    b = _backend()
    # the apex 1 mm above the table: the pre-coned sheet's rim starts below it, in contact
    scene = roll_scene(60).with_updates(**{"effects.table": True, "hand.position": (0.0, 0.0, 0.001)})
    with pytest.raises(SceneError, match=r"nconmax=1; set settings.mujoco-warp.nconmax higher") as err:
        b.build(scene, nconmax=1)
    from xsim.backends.mujoco import MujocoBackend

    start = MujocoBackend.build(scene).data.ncon  # MuJoCo C's contacts at the start of the same model
    assert "\n" not in str(err.value) and f"starts with {start} contacts" in str(err.value)
    sim = b.build(scene)  # sized from the scene, it fits and steps
    sim.step(2)
    assert sim.diagnostics().warnings == []


@pytest.mark.slow  # a coarse roll to 120 deg on MuJoCo C (about a minute)
def test_the_self_collision_allowance_holds_what_mujoco_c_meets_on_the_same_model():
    """Sized from the scene, the contact allowance of a self-colliding sheet covers the most
    contacts MuJoCo C meets at any step of the self-collision hard case (the same model)."""
    _backend()
    from xsim.backends.mujoco import MujocoBackend
    from xsim.backends.mujoco_warp import _capacity
    from xsim.roll import roll_to_rest
    from xsim.studies.stability import CASES

    sim = MujocoBackend.build(CASES["self_collision"].build(60.0, "coarse", "mujoco"))
    nconmax = _capacity(sim, {"nconmax": 0, "njmax": 0, "njmax_nnz": 0})[0]  # at the start, as a build sizes it
    peak, step = [0], sim.step

    def counted(n: int = 1) -> None:
        for _ in range(n):
            step(1)
            peak[0] = max(peak[0], sim.data.ncon)

    sim.step = counted
    assert roll_to_rest(sim).stable
    assert 0 < peak[0] <= nconmax, (peak[0], nconmax)


@pytest.mark.slow  # two scoops on MJWarp's CPU kernels (coarse sheet) and their compile: minutes
def test_a_scoop_population_in_one_batch_counts_as_its_separate_runs():
    """``--executor batch`` on mujoco-warp: two candidates of one roll bucket as one batch (the
    rolled hand loaded into each world, the motion in lock-step) count and move as alone."""
    _backend()
    import numpy as np

    import xsim.scoop.rollout as rollout
    from xsim.optimize.evaluators import BatchEvaluator
    from xsim.optimize.objectives import ScoopObjective
    from xsim.scoop.trajectory import trajectory_of

    obj = ScoopObjective("mujoco-warp", "bowl-medium", "10-balls", n_waypoints=7, speed=0.4,
                         sheet=(("rings", 2), ("rim_steps", 24)))
    t0 = np.asarray(trajectory_of("bowl-medium", None).theta, float)
    t1 = t0.copy()
    t1[3] -= 0.004  # a deeper pass through the balls
    thetas = [t0.tolist(), t1.tolist()]
    single = rollout.run_scoop("mujoco-warp", obj.scene(thetas[1])[0], media="10-balls")
    seen, real = [], rollout.run_scoop_batch

    def spy(*args, **kw):
        seen.append(real(*args, **kw))
        return seen[-1]

    mp = pytest.MonkeyPatch()
    mp.setattr(rollout, "run_scoop_batch", spy)
    try:
        evaluations = BatchEvaluator().evaluate(obj, thetas)
    finally:
        mp.undo()
    assert len(seen) == 1, "the population did not run as one mujoco-warp batch"
    batched = seen[0][1]
    for key in ("scooped", "overflow", "remaining", "through_sheet", "collision", "unreached", "loss", "verdict",
                "stable"):
        assert getattr(batched, key) == getattr(single, key), key
    gap = np.abs(np.asarray(batched.detail["particles_world"]) - np.asarray(single.detail["particles_world"])).max()
    assert gap <= 1e-6, gap  # float32 on the device: the same kernels per world, in the same order
    a, b = (np.asarray(r.detail["particles_world"]) for r in seen[0])
    assert np.abs(a - b).max() > 1e-4, "the two worlds did not differ: the comparison means nothing"
    assert evaluations[1].loss == single.loss


@pytest.mark.slow  # MJWarp's contact kernels compile for the CPU first (minutes)
def test_a_ball_sunk_into_the_table_is_as_deep_as_on_mujoco_c():
    """The deepest ball penetration reads the same contacts on both engines: a ball 1 mm into the
    table (far from the sheet) is 1 mm deep, not 1 mm less the sheet's collision skin."""
    b = _backend()
    import numpy as np

    from xsim.backends.mujoco import MujocoBackend

    from xsim.scene import cup_scene

    scene = cup_scene().with_updates(**{"effects.table": True})
    depth = 1e-3
    deepest = {}
    for sim in (MujocoBackend.build(scene), b.build(scene)):
        m, state = sim.model, sim.get_state()
        qpos = state["arrays"]["qpos"] if "arrays" in state else state["qpos"]
        adr = m.jnt_qposadr[m.body_jntadr[sim.ball_bodies[0]]]
        qpos[adr:adr + 3] = (0.3, 0.0, scene.balls.diameter / 2 - depth)  # 0.3 m from the hand, into the table
        sim.set_state(state)
        deepest[sim.backend] = sim.diagnostics().max_penetration
    assert abs(deepest["mujoco"] - depth) < 1e-5, deepest
    assert abs(deepest["mujoco-warp"] - deepest["mujoco"]) < 1e-5, deepest
