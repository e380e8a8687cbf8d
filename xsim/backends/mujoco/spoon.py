"""MuJoCo's rigid spoon (``hand.model = "spoon"``): the spoon's convex pieces on the mocap hand.

The mapping (the rest is the sheet's, ``xsim.backends.mujoco.sheet``, and the same numerical settings apply):

* The hand frame is the mocap body ``hand``, as for the sheet; the spoon is one mesh geom per
  convex piece (``Spoon.convex_pieces``: MuJoCo mesh geoms collide as their convex hull, so the
  concave bowl is built from convex cells, as the containers are) fixed on that body. No flex,
  no vertex bodies, no equalities: the spoon is kinematic, it goes where the trajectory puts it.
* Contacts only for the scene's effects, with the sheet backend's bits (2 balls, 4 table, 8
  container) and 32 for the spoon: the spoon's pieces collide with the balls only with
  ``particle_sheet_contact`` (the particles against the hand), else they are built without
  collision (contype 0: seen in an exported model, touching nothing); balls, table and
  container as for the sheet. MuJoCo makes no contact between the mocap spoon and the static
  table or container (neither can move): a spoon driven into the wall passes through it, which
  the scoop counts as a ``collision`` (the whole spoon is the hand's rigid part).
* The sheet's finer step for balls touching the sheet (``dt_particle_sheet``) is not taken: it
  was measured for balls on the 0.2 mm flex; the spoon runs at ``dt`` (the scoop's 1 ms).
"""

from __future__ import annotations

import numpy as np

from ...scene import Scene, SceneError
from ..spoon import RigidSpoonMixin
from .mjcf import mjcf, mujoco_module, vec
from .sheet import MujocoSimulation

__all__ = ["MujocoSpoonSimulation", "SPOON_BIT"]

SPOON_BIT = 32


class MujocoSpoonSimulation(RigidSpoonMixin, MujocoSimulation):
    backend = "mujoco"

    def __init__(self, scene: Scene, settings: dict):
        if settings["solver"] not in ("CG", "Newton", "PGS"):
            raise SceneError(f"mujoco setting solver={settings['solver']!r}: allowed CG, Newton, PGS")
        super().__init__(scene, settings)
        # No equality constraint exists in the spoon's model: its time constant is not a deviation.
        self.deviations = [d for d in self.deviations if d.what != "eq_solref time constant"]

    def _make_spec(self):
        import trimesh

        mj = mujoco_module()
        self._init_spoon()
        s, e = self.settings, self.scene.effects
        condim = 3 if e.friction else 1
        friction = self._friction()
        spec = mj.MjSpec.from_string(mjcf(f"xsim-{self.scene.name}-spoon", s, vec(self.scene.gravity())))
        hand_body = spec.body("hand")
        spoon_type = SPOON_BIT if e.particle_sheet_contact else 0
        for k, points in enumerate(self.spoon.convex_pieces()):
            hull = trimesh.convex.convex_hull(points)
            spec.add_mesh(name=f"spoon{k}", uservert=np.asarray(hull.vertices, float).ravel().tolist(),
                          userface=np.asarray(hull.faces).ravel().tolist())
            hand_body.add_geom(name=f"spoon{k}", type=mj.mjtGeom.mjGEOM_MESH, meshname=f"spoon{k}",
                               contype=spoon_type, conaffinity=0, condim=condim, friction=friction,
                               solref=list(s["contact_solref"]), solimp=list(s["contact_solimp"]))
        self._add_world(spec, static_affinity=2 if e.particles else 0, hand_bit=SPOON_BIT)
        return spec

    def _index_equalities(self) -> None:
        mj, m = mujoco_module(), self.model
        self._stage_eq, self._grip_site, self._vert_body, self._damped_dofs = [], np.zeros(0, int), None, None
        self._hand_body = mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, "hand")
        n_balls = self.scene.balls.count if self.scene.balls else 0
        self._ball_body = np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_BODY, f"ball{n}") for n in range(n_balls)], int)
        self._ball_geom = np.array([mj.mj_name2id(m, mj.mjtObj.mjOBJ_GEOM, f"ball{n}") for n in range(n_balls)], int)

    def _spoon_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        return np.array(d.xmat[self._hand_body]).reshape(3, 3), np.array(d.xpos[self._hand_body])

    def contact_objects(self) -> dict[str, int]:
        mj, m = mujoco_module(), self.model
        names = [mj.mj_id2name(m, mj.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        colliding = [n for g, n in enumerate(names) if m.geom_contype[g] or m.geom_conaffinity[g]]
        return {"balls": sum(n.startswith("ball") for n in colliding), "table": int("table" in colliding),
                "container": sum(n.startswith("container") for n in colliding), "self_collision": 0,
                "spoon": sum(n.startswith("spoon") for n in colliding)}
