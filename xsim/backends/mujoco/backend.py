"""The MuJoCo backend's face to the registry: capabilities, fidelity levels, numerical settings and
their checks, and which model a scene builds (the sheet, ``sheet.py``; the rigid spoon, ``spoon.py``).
The mapping onto MuJoCo is told in ``sheet.py`` and ``spoon.py``."""

from __future__ import annotations

from typing import Any

from ...scene import EFFECTS, Scene, SceneError
from ..base import MESH_LEVELS, Backend
from .mjcf import mujoco_module
from .sheet import MujocoSimulation
from .spoon import MujocoSpoonSimulation

__all__ = ["MujocoBackend"]


class MujocoBackend(Backend):
    name = "mujoco"
    CAPABILITIES = frozenset(EFFECTS) | {"snapshot", "export", "spoon"}  # every effect a scene can name
    SLOW_CLAIMS = frozenset({"cup", "hang"})  # 6 min of CPU per cup (dt 0.125 ms where balls touch the sheet); a roll ~100 s
    # coarse sheet at twice the scoop's step (xsim.scoop.media.SCOOP_SETTINGS: dt 1 ms); the
    # faithful sheet at that step. coarse-dt2 is the pick of the 30-candidate fidelity study on
    # bowl-medium / 10 balls (Spearman rho +0.98 against faithful, 6.4x cheaper per rollout).
    FIDELITY_LEVELS = {**MESH_LEVELS, "coarse-dt2": {**MESH_LEVELS["coarse"], "settings.mujoco.dt": 0.002},
                       "dt2": {"settings.mujoco.dt": 0.002}}
    DEFAULT_CHEAP_LEVEL = "coarse-dt2"
    CHEAP_LEVEL_BY_HAND = {"spoon": (None, "on the rigid spoon coarse-dt2 ranks the losses at Spearman rho +0.40 "
                                           "and is no cheaper (0.91x CPU per rollout; xsim fidelity --hand spoon, 30 "
                                           "candidates); name a level with --cheap-level to search on it anyway, or "
                                           "use --fidelity faithful")}

    @classmethod
    def version(cls) -> str:
        return mujoco_module().__version__

    @classmethod
    def default_settings(cls) -> dict[str, Any]:
        return {
            "dt": 0.00025,  # s
            # Step used instead of dt when balls touch the sheet (and dt is not set by the scene):
            # the cup test kept 8 of 10 balls at 0.25 ms and 10 of 10 at 0.125 ms (measured).
            "dt_particle_sheet": 0.000125,
            "solver": "Newton",  # CG does not converge here (module docstring)
            "tolerance": 1e-6,
            "iterations": 100,
            "eq_solref": [0.0005, 1.0],
            "eq_solimp": [0.99, 0.999, 0.001, 0.5, 2.0],
            # 2 ms; 2 dt is stiffer at the table but spills rice from the cup (module docstring)
            "contact_solref": [0.002, 1.0],
            "contact_solimp": [0.99, 0.999, 0.001, 0.5, 2.0],  # near-hard contact (module docstring)
            "flex_radius": 0.0005,  # m, collision radius of the sheet
            "proxy_radius": 0.001,  # m, rim proxy spheres
            "elastic2d": "both",
        }

    @classmethod
    def _build(cls, scene: Scene, settings: dict) -> "MujocoSimulation":
        if scene.effects.particle_sheet_contact and "dt" not in scene.settings.get(cls.name, {}):
            settings = {**settings, "dt": settings["dt_particle_sheet"]}
        if settings["solver"] not in ("CG", "Newton", "PGS"):
            raise SceneError(f"mujoco setting solver={settings['solver']!r}: allowed CG, Newton, PGS")
        if settings["elastic2d"] not in ("both", "bend", "stretch", "none"):
            raise SceneError(f"mujoco setting elastic2d={settings['elastic2d']!r}: allowed both, bend, stretch, none")
        return MujocoSimulation(scene, settings)

    @classmethod
    def _build_spoon(cls, scene: Scene, settings: dict) -> "MujocoSimulation":
        return MujocoSpoonSimulation(scene, settings)
