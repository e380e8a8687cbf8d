"""The MuJoCo backend: ``backend.py`` (the registry's face: settings and which model a scene builds),
``sheet.py`` (the sheet as a flex, the mapping), ``spoon.py`` (the rigid spoon), ``mjcf.py`` (MJCF
helpers both models share)."""

from .backend import MujocoBackend
from .mjcf import mjcf, mujoco_module, vec
from .sheet import MujocoSimulation
from .spoon import SPOON_BIT, MujocoSpoonSimulation

__all__ = ["MujocoBackend", "MujocoSimulation", "MujocoSpoonSimulation", "SPOON_BIT", "mjcf", "mujoco_module", "vec"]
