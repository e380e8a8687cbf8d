"""MJCF helpers shared by the MuJoCo models: the lazily imported ``mujoco`` module, numbers as MJCF
text, and the skeleton of a model (options, the mocap hand body, then the model's bodies)."""

from __future__ import annotations

import numpy as np

__all__ = ["mjcf", "mujoco_module", "vec"]

_mujoco = None


def mujoco_module():
    global _mujoco
    if _mujoco is None:
        import mujoco

        _mujoco = mujoco
    return _mujoco


def vec(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def mjcf(model: str, s: dict, gravity: str, bodies: str = "") -> str:
    """A model's MJCF: the options of settings ``s``, the mocap hand body, then ``bodies``."""
    return f"""
<mujoco model="{model}">
  <option timestep="{s['dt']}" integrator="discrete" solver="{s['solver']}"
          tolerance="{s['tolerance']}" iterations="{s['iterations']}" gravity="{gravity}"/>
  <worldbody>
    <body name="hand" mocap="true"/>{bodies}
  </worldbody>
</mujoco>"""
