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
def test_more_contacts_than_nconmax_stop_with_the_settings_name():
    b = _backend()
    # the apex 1 mm above the table: the pre-coned sheet's rim starts below it, in contact
    scene = roll_scene(60).with_updates(**{"effects.table": True, "hand.position": (0.0, 0.0, 0.001)})
    sim = b.build(scene, nconmax=1)
    with pytest.raises(RuntimeError, match=r"nconmax=1 per world; set settings.mujoco-warp.nconmax"):
        sim.step(1)
