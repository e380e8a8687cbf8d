"""What every backend's rigid-spoon simulation shares (``hand.model = "spoon"``).

A spoon simulation is a ``Simulation`` whose hand is the rigid spoon of
``xsim.hand_models.spoon`` carried by the hand frame: the engine moves it as one kinematic body
(the mount) and reports the body's measured pose (``_spoon_pose``). On top of that pose this
mix-in gives the protocol's hand readings, so the scoop's metrics run unchanged:

* ``sheet_vertices``: the spoon's mid-surface vertices (``Spoon.vertices``) at the measured
  pose, world frame (the hand's surface, what the sheet's vertices are for the soft hand);
* ``mount_points``: the whole spoon (every part of it is rigid), so ``collision`` is any part of
  the spoon within the collision distance of container or table;
* ``apex_position``: the measured origin of the hand frame (the bowl's lowest point);
* no roll: ``set_roll_stage`` refuses stages (the scene has no roll links), there are no links
  to gap and no elastic energy (``Diagnostics.reference_energy`` is 0).

``sim.hand`` stays the scene's sheet model (``Scene.hand_model``): its ideal cone at the roll is
what the spoon's size is taken from, and its roll schedule sets how long the particles settle.
"""

from __future__ import annotations

import numpy as np

from .base import Diagnostics

__all__ = ["RigidSpoonMixin"]


class RigidSpoonMixin:
    """Put before the engine's ``Simulation`` class in the bases; the engine supplies
    ``_spoon_pose() -> (R, p)``, the measured hand-frame pose of the spoon body (world)."""

    def _init_spoon(self) -> None:
        self.spoon = self.scene.spoon_model()
        self._start = self.hand_to_world(self.spoon.vertices)

    def _spoon_pose(self) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def sheet_vertices(self) -> np.ndarray:
        R, p = self._spoon_pose()
        return self.spoon.vertices @ np.asarray(R).T + np.asarray(p)

    def mount_points(self) -> np.ndarray:
        return self.sheet_vertices()

    def apex_position(self) -> np.ndarray:
        return np.array(self._spoon_pose()[1], float)

    def link_gaps(self) -> np.ndarray:
        return np.zeros(0)

    def _activate_links(self, stage: int) -> None:
        if stage:
            raise ValueError("the rigid spoon has no roll links")

    def diagnostics(self) -> Diagnostics:
        x = self.sheet_vertices()
        finite = bool(np.isfinite(x).all() and np.isfinite(self.particles()).all())
        return Diagnostics(
            non_finite=not finite, max_link_gap=0.0, max_penetration=float(self._max_penetration()),
            max_displacement=float(np.linalg.norm(x - self._start, axis=1).max()) if finite else float("inf"),
            reference_energy=0.0, warnings=self._engine_warnings(),
        )
