"""PyBullet backend: the sheet as a mass-spring soft body in PyBullet's deformable world.

Mapping of the abstract sheet (``xsim.hand_models``) onto PyBullet 3.2.x (what each choice was
measured against is in docs/backends/pybullet.md):

* World: ``resetSimulation(RESET_USE_DEFORMABLE_WORLD)``; only that world uses the mass-spring
  parameters. Sleeping is disabled on the sheet.
* Sheet: the shared mesh, written flat (its rest shape) as OBJ and loaded with
  ``useMassSpring=1``. The apex is split into one copy per fan triangle (72 copies): one shared
  centre vertex would get bending springs to every vertex of ring 1 and make ring 1 rigid. Copy 0
  keeps the apex's index, copies 1.. are appended after the mesh's vertices, so node ``i`` is mesh
  vertex ``i`` for every ``i`` of the shared mesh; all copies are anchored to the hand body.
  The sheet is stepped once flat (PyBullet resets every spring's rest length to the current
  positions on the first step after loading), then moved to the shared pre-cone start.
* Stretch: PyBullet has one elastic stiffness ``k`` (N/m) for every spring, not scaled by length.
  Asked for: the median of the shared per-edge k_s. Bending: PyBullet's bending springs are
  distance springs between second neighbours (graph distance 2), not dihedral hinges; they
  resist the bending of a flat sheet only at second order (the distance changes as theta^2).
  Asked for: the single spring stiffness ``k_b`` whose spring energy on the ideal cone of the
  scene's roll equals the shared hinge energy there, sum 1/2 k_b,e theta_e^2 (matched at that one
  shape only; at other shapes the two energies scale differently).
* Masses: PyBullet splits the mass equally over the nodes (the shared masses are area-lumped).
  Each node gets (sheet mass - apex mass) / (mesh vertices - 1), so the free sheet weighs what the
  shared sheet weighs; the anchored apex copies carry the rest.
* Stability: springs are integrated explicitly (only damping is implicit), stable only for about
  (k + k_b) h^2 / m_node < 0.13-0.25 with h = dt / substeps. Both stiffnesses are capped at
  ``stability_ratio`` * m_node / h^2, split ``1 - bending_share`` : ``bending_share``; real
  polypropylene asks for ~1e5 N/m, four orders of magnitude more. Every cap is a ``Deviation``.
* Damping: Rayleigh damping (``damping_s`` times k_s) would make the capped springs a viscous
  paste. PyBullet damps each spring's relative velocity in all directions with
  ``damping_gain * damping_s`` (N s/m), floored at ``damping_min``.
* Gravity: with the capped springs and second-neighbour bending the sheet cannot carry its own
  weight: held by the apex alone a cone collapses, held by the mount it sags. A gravity scene
  carries a ``Deviation`` naming this; the result's ``settled`` and drift say it.
* Roll links: "pull then merge". Entering stage n, each node of the stage's pairs is anchored to
  its own static body (no collision shape), the bodies move to their pair's midpoint over
  ``pull_s``; then both nodes of a pair are anchored to one small dynamic body (no collision
  shape) at that point, so the gap is 0 and the seam may move. The previous stage's links are
  released when the next stage's pull starts.
* Mount: a static body without collision shape carries the hand frame (moved kinematically by
  ``set_hand_pose``); the apex copies are anchored to it. With ``hand.grip`` each ring-1 vertex is
  anchored to its own static body that follows the protocol's grip targets (hand frame) over
  ``pull_s`` per stage and moves with the hand; ring-1 link pairs are then left to the grip.
* Collision objects only for the scene's effects: rigid spheres only with ``particles`` (held at
  ``ball_start_positions`` until ``release_particles``), a plane only with ``table``, the
  container only with ``container_contact``: by default one static body per piece of the
  shared convex decomposition (``container_model().convex_pieces()``, as MuJoCo's; setting
  ``container_shape = "convex_pieces"``), or the shared closed mesh as one static concave
  triangle mesh (``"concave"``, ``GEOM_FORCE_CONCAVE_TRIMESH``); the roll scene builds no
  collision shape at all. Ball-sheet and sheet-container contact are PyBullet's
  rigid-vs-deformable contact with ``collision_margin``.
* Friction: Bullet multiplies the coefficients of the two bodies in contact (read: rigid pairs in
  ``btManifoldResult::calculateCombinedFriction``, soft-rigid pairs as the soft body's kDF times
  the rigid friction), so every body, sheet included, gets sqrt(mu) and every pair mu.
* State: ``get_state``/``set_state`` raise ``NotImplementedError`` (``STATE_UNSUPPORTED`` says
  why); ``xsim.scoop.rollout`` then rolls afresh for every rollout instead of caching.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import numpy as np

from ..hand_models import dihedral_angles
from ..io import atomic_write_text
from ..scene import EFFECTS, Scene, SceneError
from .base import MESH_LEVELS, Backend, Deviation, Simulation

__all__ = ["PybulletBackend", "PybulletSimulation", "split_apex_mesh", "bending_pairs"]

_pybullet = None

# Measured with pybullet 3.2.7: saveState/restoreState put the balls back but leave the sheet's
# nodes where they are; getMeshData reads node positions only, and resetMeshData sets positions
# while keeping the nodes' current velocities (a step after resetting to the same positions moved
# them like an unreset step, to 7e-8 m).
STATE_UNSUPPORTED = (
    "pybullet cannot snapshot its state exactly: soft-body node velocities can be neither read nor set "
    "(getMeshData gives positions, resetMeshData keeps the current velocities) and restoreState skips "
    "deformable nodes; every rollout builds and rolls afresh")

STRAIN_INSTABILITY = 1.0  # an edge stretched by 100 % or more: the explicit springs blew up


def _pb():
    global _pybullet
    if _pybullet is None:
        from .native_output import captured

        with captured("pybullet", drop=[r"^pybullet build time:"]):  # its C-level banner on stdout
            import pybullet

        _pybullet = pybullet
    return _pybullet


_pb()  # loaded with this module: its banner is captured before any progress display draws


def split_apex_mesh(vertices: np.ndarray, faces: np.ndarray, apex: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh with the apex split into one copy per fan triangle.

    Returns (vertices, faces, copies): copy 0 keeps index ``apex``, the others are appended, so
    the first ``len(vertices)`` nodes are the original vertices in their original order.
    """
    faces = np.array(faces, dtype=np.int64)
    fan = np.flatnonzero((faces == apex).any(axis=1))
    n = len(vertices)
    copies = [apex] + list(range(n, n + len(fan) - 1))
    for copy, f in zip(copies, fan):
        faces[f][faces[f] == apex] = copy
    extra = np.repeat(np.asarray(vertices)[[apex]], len(fan) - 1, axis=0)
    return np.vstack([vertices, extra]), faces, np.asarray(copies, dtype=np.int64)


def bending_pairs(faces: np.ndarray, n_nodes: int) -> np.ndarray:
    """(B, 2) node pairs at graph distance exactly 2: where PyBullet puts its bending springs."""
    import scipy.sparse as sp

    e = np.sort(np.vstack([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    e = np.unique(e, axis=0)
    adj = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_nodes, n_nodes))
    adj = ((adj + adj.T) > 0).astype(np.int64).tocsr()
    two = (adj @ adj).tolil()
    two.setdiag(0)
    two = two.tocsr() > 0
    i, j = sp.triu(two.astype(np.int8) - adj.astype(np.int8) > 0, k=1).nonzero()
    return np.stack([i, j], axis=1)


def _quat(R: np.ndarray) -> list[float]:
    """xyzw quaternion of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, float)).as_quat().tolist()


def _point_triangle_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Distance from each point p (P, 3) to each triangle (T, 3) -> (P, T), by sampling-free projection."""
    P = p[:, None, :]
    ab, ac = (b - a)[None], (c - a)[None]
    n = np.cross(ab, ac)
    nn = np.einsum("ijk,ijk->ij", n, n)
    ap = P - a[None]
    # Barycentric coordinates of the projection onto the triangle's plane.
    d1 = np.einsum("ijk,ijk->ij", np.cross(ap, ac), n) / nn
    d2 = np.einsum("ijk,ijk->ij", np.cross(ab, ap), n) / nn
    inside = (d1 >= 0) & (d2 >= 0) & (d1 + d2 <= 1)
    plane = np.abs(np.einsum("ijk,ijk->ij", ap, n)) / np.sqrt(nn)

    def seg(u, v):
        uv = (v - u)[None]
        t = np.clip(np.einsum("ijk,ijk->ij", P - u[None], uv) / np.einsum("ijk,ijk->ij", uv, uv), 0, 1)
        return np.linalg.norm(P - (u[None] + t[..., None] * uv), axis=-1)

    edge = np.minimum(np.minimum(seg(a, b), seg(b, c)), seg(c, a))
    return np.where(inside, plane, edge)


class PybulletBackend(Backend):
    name = "pybullet"
    # every effect a scene can name but the balls' rolling resistance (Bullet has rollingFriction;
    # it is not mapped, so such a scene is refused rather than run without it)
    CAPABILITIES = frozenset(EFFECTS) - {"rolling_resistance"}
    KNOWN_LIMITS = {
        "roll_bucket": "under gravity the capped sheet sags between the held seam and the rim (roll 60, held by "
                       "the mount: 49.2 deg against 56.4, rim 77.8 mm against 83.3, measured); without gravity "
                       "it reaches the cone",
        "settled": "under gravity the capped sheet is still sagging at the end of the settle (roll 60, held by "
                   "the mount: half-angle drifting -0.54 deg/s, 49.2 deg against the model's 56.5, measured)",
        "cup": "kept 7 of 10 at roll 60 (3 spilled over the rim, measured): the soft sheet sags",
        "model_gap": "under gravity the capped sheet sags (roll 60, held by the mount: -7.2 deg, -5.6 mm, "
                     "+7.0 mm out of round from the model, measured)",
        "hang": "held by the apex alone the capped sheet collapses under gravity (roll 60: 18.3 deg against the "
                "model's 56.2, measured)",
    }
    SLOW_CLAIMS = frozenset({"roll_bucket", "model_gap", "hang", "cup"})  # 14 s per roll, minutes per cup on 2 cores
    # substeps 4: h = 0.25 ms instead of 0.125 ms
    FIDELITY_LEVELS = {**MESH_LEVELS, "coarse-substeps4": {**MESH_LEVELS["coarse"], "settings.pybullet.substeps": 4},
                       "substeps4": {"settings.pybullet.substeps": 4}}
    DEFAULT_CHEAP_LEVEL = "coarse"

    @classmethod
    def version(cls) -> str:
        import importlib.metadata

        try:
            return importlib.metadata.version("pybullet")
        except importlib.metadata.PackageNotFoundError:
            return f"api {_pb().getAPIVersion()}"

    @classmethod
    def default_settings(cls) -> dict[str, Any]:
        return {
            "dt": 0.001,  # s, one protocol step
            "substeps": 8,  # PyBullet substeps per step: h = dt / substeps
            "stability_ratio": 0.16,  # cap on (k + k_b) h^2 / m_node
            "bending_share": 0.3,  # fraction of the cap given to the bending springs
            "damping_gain": 0.075,  # N/m: spring damping (N s/m) per second of the shared damping_s
            "damping_min": 1e-4,  # N s/m, floor of the spring damping (none gave chaos or NaN)
            "damping_all_directions": True,  # damp the springs' full relative velocity, not only along them
            "pull_s": 0.03,  # s, time to pull a stage's link pairs together
            "link_mass": 1e-6,  # kg, the body that merges a linked pair
            "collision_margin": 0.001,  # m, soft-body contact margin
            # "convex_pieces": the shared convex decomposition as one compound (as MuJoCo's);
            # "concave": the shared closed mesh as one static concave triangle mesh
            "container_shape": "convex_pieces",
        }

    @classmethod
    def _build(cls, scene: Scene, settings: dict) -> "PybulletSimulation":
        if not settings["substeps"] >= 1:
            raise SceneError(f"pybullet setting substeps={settings['substeps']}: must be >= 1")
        if not 0 <= settings["bending_share"] < 1:
            raise SceneError(f"pybullet setting bending_share={settings['bending_share']}: allowed 0 <= x < 1")
        if not settings["stability_ratio"] > 0 or not settings["dt"] > 0:
            raise SceneError("pybullet settings dt and stability_ratio must be > 0")
        if settings["container_shape"] not in ("convex_pieces", "concave"):
            raise SceneError(f"pybullet setting container_shape={settings['container_shape']!r}: "
                             "allowed convex_pieces, concave")
        return PybulletSimulation(scene, settings)


class PybulletSimulation(Simulation):
    backend = "pybullet"

    def __init__(self, scene: Scene, settings: dict):
        super().__init__(scene, settings)
        pb = _pb()
        self._client = pb.connect(pb.DIRECT)
        self._kw = {"physicsClientId": self._client}
        self._released = False
        self._clock = 0  # steps taken, kept here so that a pull can time itself within step(n)
        self._pull: dict | None = None
        self._links: list[tuple[int, tuple[int, int]]] = []  # (body, node pair) per merged link
        self._anchors: dict[int, dict[int, int]] = {}  # node -> {body: anchor id}
        self._grip: dict | None = None
        self._balls: list[int] = []
        self.table: int | None = None
        self.container: list[int] = []
        try:
            self._build_world()
        except BaseException:
            self.close()
            raise

    # ---- construction ------------------------------------------------------------------------
    def _stiffness(self) -> dict:
        """Asked-for and used spring constants; appends a Deviation for every cap."""
        s, e, hand = self.settings, self.scene.effects, self.hand
        params, mesh = hand.params, hand.mesh
        h = s["dt"] / s["substeps"]
        n = mesh.n_vertices
        m_node = (params.total_mass - params.mass[mesh.apex]) / (n - 1)
        cap = s["stability_ratio"] * m_node / h**2

        k_asked = float(np.median(params.k_stretch)) if e.sheet_stretch else 0.0
        # Bending: one spring constant whose energy on the ideal cone equals the hinge energy.
        kb_asked = 0.0
        if e.sheet_bending:
            target = hand.cone.positions(mesh)
            theta = dihedral_angles(target, params.hinges) - params.rest_angle
            hinge_energy = 0.5 * np.sum(params.k_bend * theta**2)
            pairs = self._bend_pairs
            flat_x, cone_x = self._nodes_flat, np.vstack([target, np.repeat(target[[mesh.apex]], self._n_nodes - n, 0)])
            dd = np.linalg.norm(cone_x[pairs[:, 0]] - cone_x[pairs[:, 1]], axis=1) - \
                np.linalg.norm(flat_x[pairs[:, 0]] - flat_x[pairs[:, 1]], axis=1)
            kb_asked = float(2 * hinge_energy / max(np.sum(dd**2), 1e-300))
        k = min(k_asked, (1 - s["bending_share"]) * cap)
        kb = min(kb_asked, s["bending_share"] * cap)
        why = (f"PyBullet integrates springs explicitly: stable for (k + k_b) h^2 / m_node below ~0.13-0.25; "
               f"capped at {s['stability_ratio']} with h = {h:.3g} s, m_node = {m_node:.3g} kg")
        if k < k_asked:
            self.deviations.append(Deviation(
                "spring stiffness (N/m)", k_asked, k,
                why + f"; shared k_s ranges {params.k_stretch.min():.3g}-{params.k_stretch.max():.3g} N/m, "
                "PyBullet has one value for every spring"))
        if k < k_asked and kb < kb_asked:
            mat = hand.material
            self.deviations.append(Deviation(
                "youngs_modulus, poisson", f"E {mat.youngs_modulus:.4g} Pa, nu {mat.poisson:g}",
                "not used: both spring stiffnesses are at their stability cap",
                "with both caps active the sheet's stiffness follows the time step and node mass, not "
                "the material: changing E or nu changes nothing in this run"))
        if kb < kb_asked:
            self.deviations.append(Deviation(
                "bending-spring stiffness (N/m)", kb_asked, kb,
                why + "; asked for: energy-matched to the shared hinge energy on the ideal cone "
                "(PyBullet's bending springs join second neighbours, they are not dihedral)"))
        damping_s = params.damping_s if e.sheet_damping else 0.0
        damping_asked = damping_s * float(np.median(params.k_stretch))  # Rayleigh, per spring
        kd = max(s["damping_gain"] * damping_s, s["damping_min"])
        self.deviations.append(Deviation(
            "spring damping (N s/m)", damping_asked, kd,
            "Rayleigh damping_s k_s is four orders too viscous for the capped springs; PyBullet damps "
            "the springs' relative velocity (all directions): damping_gain * damping_s, floored at "
            "damping_min (without damping the sheet crumpled)"))
        if e.gravity:
            self.deviations.append(Deviation(
                "bending stiffness under gravity", f"plate rigidity D = {hand.material.bending_rigidity(mesh.thickness):.3g} N m",
                f"second-neighbour springs of {kb:.3g} N/m",
                "PyBullet's only bending term is distance springs between second neighbours, which resist "
                "bending of a curved sheet only at second order, and they are capped for stability: the "
                "sheet sags and collapses under its own weight (see settled and half_angle_drift_deg_per_s)"))
        if e.sheet_damping and params.mass_damping_per_s > 0:
            self.deviations.append(Deviation(
                "mass_damping_per_s (1/s)", params.mass_damping_per_s, 0.0,
                "PyBullet's soft bodies take no per-node mass damping from Python (loadSoftBody has "
                "spring damping only); the paper's -c x_dot is left out"))
        self.deviations.append(Deviation(
            "node masses (kg)", f"area-lumped {params.mass.min():.3g}-{params.mass.max():.3g}",
            f"equal {m_node:.3g} per node",
            "PyBullet splits a soft body's mass equally over its nodes"))
        return {"k": k, "kb": kb, "kd": kd, "m_node": m_node, "h": h, "cap": cap,
                "k_asked": k_asked, "kb_asked": kb_asked}

    def _build_world(self) -> None:
        pb, kw, s, e = _pb(), self._kw, self.settings, self.scene.effects
        mesh = self.hand.mesh
        nodes, faces, copies = split_apex_mesh(mesh.vertices, mesh.faces, mesh.apex)
        self._nodes_flat, self._apex_copies, self._n_nodes = nodes, copies, len(nodes)
        self._bend_pairs = bending_pairs(faces, len(nodes))
        self.constants = self._stiffness()
        c = self.constants

        pb.resetSimulation(pb.RESET_USE_DEFORMABLE_WORLD, **kw)
        pb.setPhysicsEngineParameter(numSubSteps=int(s["substeps"]), **kw)
        pb.setTimeStep(s["dt"], **kw)
        pb.setGravity(0, 0, 0, **kw)

        fd, path = tempfile.mkstemp(suffix=".obj", prefix="xsim-sheet-")
        os.close(fd)
        try:
            lines = [f"# xsim SCU-Hand sheet, apex split into {len(copies)} copies, flat rest shape, metres"]
            lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in nodes]
            lines += [f"f {a + 1} {b + 1} {d + 1}" for a, b, d in faces]
            atomic_write_text(path, "\n".join(lines) + "\n")
            self.sheet = pb.loadSoftBody(
                path, mass=c["m_node"] * len(nodes), useMassSpring=1,
                springElasticStiffness=c["k"], springDampingStiffness=c["kd"],
                springBendingStiffness=c["kb"], springDampingAllDirections=int(s["damping_all_directions"]),
                useSelfCollision=int(e.sheet_self_collision),
                frictionCoeff=self._friction_root(),
                collisionMargin=s["collision_margin"], useFaceContact=1, **kw)
        finally:
            os.unlink(path)
        n_loaded = pb.getMeshData(self.sheet, flags=pb.MESH_DATA_SIMULATION_MESH, **kw)[0]
        if n_loaded != len(nodes):
            raise RuntimeError(f"PyBullet loaded {n_loaded} nodes from an OBJ of {len(nodes)}")
        pb.changeDynamics(self.sheet, -1, activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, **kw)
        # One step while flat: the rest lengths become the flat sheet's.
        pb.stepSimulation(**kw)
        start = np.vstack([self._start, np.repeat(self._start[[mesh.apex]], len(nodes) - mesh.n_vertices, 0)])
        pb.resetMeshData(self.sheet, start.tolist(), **kw)

        self.hand_body = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1,
                                            basePosition=self._hand_p.tolist(),
                                            baseOrientation=_quat(self._hand_R), **kw)
        for node in copies:
            self._attach(node, self.hand_body)

        mu_root = self._friction_root()
        if e.table:
            plane = pb.createCollisionShape(pb.GEOM_PLANE, **kw)
            self.table = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=plane, **kw)
            pb.changeDynamics(self.table, -1, lateralFriction=mu_root, **kw)
        if e.container_contact:
            self.container = self._build_container()
            for body in self.container:
                pb.changeDynamics(body, -1, lateralFriction=mu_root, **kw)
        if e.particles:
            b = self.scene.balls
            shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=b.diameter / 2, **kw)
            self._ball_start = self.ball_start_positions()
            for pos in self._ball_start:
                ball = pb.createMultiBody(baseMass=b.mass, baseCollisionShapeIndex=shape,
                                          basePosition=pos.tolist(), **kw)
                pb.changeDynamics(ball, -1, lateralFriction=mu_root,
                                  activationState=pb.ACTIVATION_STATE_DISABLE_SLEEPING, **kw)
                self._balls.append(ball)
            for i, a in enumerate(self._balls):
                if not e.particle_contact:
                    for other in self._balls[i + 1:]:
                        pb.setCollisionFilterPair(a, other, -1, -1, 0, **kw)
                if not e.particle_sheet_contact:
                    pb.setCollisionFilterPair(a, self.sheet, -1, -1, 0, **kw)
        pb.setGravity(*self.scene.gravity(), **kw)

    def _friction_root(self) -> float:
        """sqrt(mu) for every body: Bullet multiplies the two coefficients of a contact pair
        (rigid-rigid: btManifoldResult::calculateCombinedFriction; soft-rigid: the soft body's
        kDF times the rigid body's friction), so every pair gets the scene's mu."""
        return float(np.sqrt(self.scene.friction_coefficient()))

    def _build_container(self) -> list[int]:
        """The scene's container, static, in the world frame on z = 0: one body per convex piece
        of the shared decomposition (setting ``container_shape``, default; as MuJoCo's), or one
        body with the closed mesh as a concave triangle mesh."""
        pb, kw = _pb(), self._kw
        model = self.scene.container_model()
        if self.settings["container_shape"] == "concave":
            mesh = model.mesh()
            shapes = [pb.createCollisionShape(pb.GEOM_MESH, vertices=np.asarray(mesh.vertices, float).tolist(),
                                              indices=np.asarray(mesh.faces, np.int64).ravel().tolist(),
                                              flags=pb.GEOM_FORCE_CONCAVE_TRIMESH, **kw)]
        else:  # a GEOM_MESH from vertices alone is their convex hull
            pieces = model.convex_pieces()
            shapes = [pb.createCollisionShape(pb.GEOM_MESH, vertices=np.asarray(piece.vertices, float).tolist(), **kw)
                      for piece in pieces]
            self.deviations.append(Deviation(
                "container collision shape", f"the closed {len(model.mesh().faces)}-triangle mesh, static concave",
                f"{len(pieces)} convex pieces (the shared decomposition, as MuJoCo's)",
                "against the concave mesh a scoop did not finish in 15 min (with the pieces: about 400 s); "
                "setting container_shape = 'concave' builds the mesh"))
        if min(shapes) < 0:
            raise RuntimeError(f"PyBullet refused the {self.settings['container_shape']} shape of {self.scene.container}")
        return [pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=shape, **kw) for shape in shapes]

    def close(self) -> None:
        """Disconnect from PyBullet (also done when the object is collected)."""
        if getattr(self, "_client", None) is not None:
            try:
                _pb().disconnect(self._client)
            except Exception:
                pass
            self._client = None

    def __del__(self):
        self.close()

    # ---- stepping ----------------------------------------------------------------------------
    def _nodes(self) -> np.ndarray:
        pb = _pb()
        return np.asarray(pb.getMeshData(self.sheet, flags=pb.MESH_DATA_SIMULATION_MESH, **self._kw)[1], float)

    def _step(self, n: int) -> None:
        pb, kw = _pb(), self._kw
        for _ in range(n):
            if self._pull is not None:
                self._advance_pull()
            if self._grip is not None and self._clock - self._grip["t0"] <= self._grip["steps"]:
                self._place_grip()
            pb.stepSimulation(**kw)
            self._clock += 1
            if not self._released and self._balls:
                for ball, pos in zip(self._balls, self._ball_start):
                    pb.resetBasePositionAndOrientation(ball, pos.tolist(), [0, 0, 0, 1], **kw)
                    pb.resetBaseVelocity(ball, [0, 0, 0], [0, 0, 0], **kw)

    def _attach(self, node: int, body: int) -> None:
        """Anchor ``node`` to ``body`` at their current offset."""
        uid = _pb().createSoftBodyAnchor(self.sheet, int(node), body, -1, **self._kw)
        self._anchors.setdefault(int(node), {})[body] = uid

    def _detach(self, node: int, body: int) -> None:
        """Release one anchor of ``node``.

        PyBullet's removeConstraint on a soft-body anchor removes every anchor of that node
        (btSoftBody::removeAnchor(node)); the node's other anchors are made again at once, at their
        current offsets, and the stale ids are never used again.
        """
        pb, kw = _pb(), self._kw
        held = self._anchors[int(node)]
        pb.removeConstraint(held.pop(body), **kw)
        for other in list(held):
            held[other] = pb.createSoftBodyAnchor(self.sheet, int(node), other, -1, **kw)

    def _helper_body(self, position: np.ndarray, mass: float = 0.0) -> int:
        """A point body without collision shape (static when ``mass`` is 0)."""
        return _pb().createMultiBody(baseMass=mass, baseCollisionShapeIndex=-1, basePosition=list(map(float, position)),
                                     useMaximalCoordinates=True, **self._kw)

    def _start_pull(self, nodes: np.ndarray, targets: np.ndarray, done) -> None:
        x = self._nodes()[nodes]
        bodies = []
        for node, pos in zip(nodes, x):
            body = self._helper_body(pos)
            self._attach(node, body)
            bodies.append(body)
        steps = max(1, int(round(self.settings["pull_s"] / self.dt)))
        self._pull = {"nodes": nodes, "start": x, "target": targets, "bodies": bodies,
                      "t0": self._clock, "steps": steps, "done": done}

    def _advance_pull(self) -> None:
        pb, kw, pull = _pb(), self._kw, self._pull
        k = self._clock - pull["t0"] + 1
        if k > pull["steps"]:
            self._finish_pull()
            return
        frac = k / pull["steps"]
        frac = frac * frac * (3 - 2 * frac)  # smoothstep: no velocity jump at either end
        pos = pull["start"] + frac * (pull["target"] - pull["start"])
        for body, q in zip(pull["bodies"], pos):
            pb.resetBasePositionAndOrientation(body, q.tolist(), [0, 0, 0, 1], **kw)

    def _finish_pull(self) -> None:
        pull, self._pull = self._pull, None
        for node, body in zip(pull["nodes"], pull["bodies"]):
            self._detach(node, body)
            _pb().removeBody(body, **self._kw)
        pull["done"]()

    def _clear_links(self) -> None:
        for body, pair in self._links:
            for node in pair:
                self._detach(node, body)
            _pb().removeBody(body, **self._kw)
        self._links = []

    def _activate_links(self, stage: int) -> None:
        if self._pull is not None:
            self._finish_pull()
        self._clear_links()
        if stage == 0:
            return
        pairs = self.hand.schedule.stages[stage - 1]
        if self.scene.hand.grip:
            # The grip carries ring 1 to the stage's ideal cone, where its linked pairs meet:
            # a second static anchor pulling the same node elsewhere would fight it.
            gripped = np.isin(pairs, self.hand.mount.grip).any(axis=1)
            pairs = pairs[~gripped]
        x = self._nodes()
        mid = 0.5 * (x[pairs[:, 0]] + x[pairs[:, 1]])
        self._start_pull(pairs.ravel(), np.repeat(mid, 2, axis=0), lambda: self._merge(pairs))

    def _merge(self, pairs: np.ndarray) -> None:
        x = self._nodes()
        for i, j in pairs:
            body = self._helper_body(0.5 * (x[i] + x[j]), self.settings["link_mass"])
            self._attach(i, body)
            self._attach(j, body)
            self._links.append((body, (int(i), int(j))))

    def _move_hand(self, R: np.ndarray, p: np.ndarray) -> None:
        _pb().resetBasePositionAndOrientation(self.hand_body, np.asarray(p, float).tolist(), _quat(R), **self._kw)
        if self._grip is not None:
            self._place_grip()

    def _set_grip_targets(self, targets: np.ndarray) -> None:
        """Move the grip ring to ``targets`` (hand frame) over ``pull_s``, then hold it there.

        Each grip vertex is anchored to its own static body (no collision shape), placed in the
        hand frame and carried along by ``set_hand_pose``. Jumping them (and the sheet) to new
        places at once folds the sheet: they are moved smoothly.
        """
        grip = self.hand.mount.grip
        if self._grip is None:
            x = self._nodes()[grip]
            bodies = [self._helper_body(q) for q in x]
            for node, body in zip(grip, bodies):
                self._attach(node, body)
            self._grip = {"bodies": bodies, "from": self.world_to_hand(x), "to": self.world_to_hand(x),
                          "t0": self._clock, "steps": 1}
        g = self._grip
        g["from"] = self._grip_now()
        g["to"] = np.asarray(targets, float)
        g["t0"] = self._clock
        g["steps"] = max(1, int(round(self.settings["pull_s"] / self.dt)))

    def _grip_now(self) -> np.ndarray:
        g = self._grip
        frac = min(1.0, (self._clock - g["t0"]) / g["steps"])
        frac = frac * frac * (3 - 2 * frac)
        return g["from"] + frac * (g["to"] - g["from"])

    def _place_grip(self) -> None:
        pb, kw = _pb(), self._kw
        for body, q in zip(self._grip["bodies"], self.hand_to_world(self._grip_now())):
            pb.resetBasePositionAndOrientation(body, q.tolist(), [0, 0, 0, 1], **kw)

    def get_state(self) -> dict:
        """Not available: PyBullet cannot restore a soft body exactly (see the message)."""
        raise NotImplementedError(STATE_UNSUPPORTED)

    def set_state(self, state: dict) -> None:
        raise NotImplementedError(STATE_UNSUPPORTED)

    def release_particles(self) -> None:
        if not self._balls:
            raise NotImplementedError("pybullet scene has no particles")
        self._released = True

    # ---- read-out ----------------------------------------------------------------------------
    def sheet_vertices(self) -> np.ndarray:
        return self._nodes()[: self.hand.mesh.n_vertices]

    def particles(self) -> np.ndarray:
        pb = _pb()
        if not self._balls:
            return np.zeros((0, 3))
        return np.asarray([pb.getBasePositionAndOrientation(b, **self._kw)[0] for b in self._balls], float)

    def _max_penetration(self) -> float:
        """Deepest ball overlap (m) with the sheet's triangles and the table."""
        balls = self.particles()
        if not len(balls):
            return 0.0
        r = self.scene.balls.diameter / 2
        pen = 0.0
        if self.scene.effects.particle_sheet_contact:
            x, f = self.sheet_vertices(), self.hand.mesh.faces
            d = _point_triangle_distance(balls, x[f[:, 0]], x[f[:, 1]], x[f[:, 2]]).min(axis=1)
            pen = max(pen, float(np.max(r - d)))
        if self.scene.effects.table:
            pen = max(pen, float(np.max(r - balls[:, 2])))
        if self.scene.effects.container_contact:
            d, _ = self._container_points().query(balls)
            pen = max(pen, float(np.max(r - d)))
        return max(pen, 0.0)

    def _container_points(self):
        """KD-tree over the container surface, sampled about 0.85 mm apart (seeded)."""
        if getattr(self, "_container_tree", None) is None:
            import trimesh
            from scipy.spatial import cKDTree

            mesh = self.scene.container_model().mesh()
            points, _ = trimesh.sample.sample_surface_even(mesh, int(mesh.area / 0.7e-6), seed=0)
            self._container_tree = cKDTree(np.concatenate([points, mesh.vertices]))
        return self._container_tree

    def _engine_warnings(self) -> list[str]:
        x = self.sheet_vertices()
        if not np.isfinite(x).all():
            return ["instability: non-finite node positions"]
        p = self.hand.params
        strain = np.linalg.norm(x[p.edges[:, 1]] - x[p.edges[:, 0]], axis=1) / p.rest_length - 1
        if strain.max() > STRAIN_INSTABILITY:
            return [f"instability: an edge is stretched {100 * strain.max():.0f} %"]
        return []

    def contact_objects(self) -> dict[str, int]:
        e = self.scene.effects
        return {"balls": len(self._balls), "table": int(self.table is not None), "container": len(self.container),
                "self_collision": int(e.sheet_self_collision)}

    def collision_shape_count(self) -> int:
        """Rigid bodies with a collision shape (the sheet is not counted)."""
        pb, kw = _pb(), self._kw
        count = 0
        for k in range(pb.getNumBodies(**kw)):
            body = pb.getBodyUniqueId(k, **kw)
            if body == self.sheet:
                continue
            try:
                if pb.getCollisionShapeData(body, -1, **kw):
                    count += 1
            except pb.error:  # a body without any collision shape
                pass
        return count
