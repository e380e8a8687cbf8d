"""Newton backend: the sheet as a Newton cloth mesh, stepped by Newton's VBD or XPBD solver.

    sim = NewtonBackend.build(roll_scene(60))                        # VBD on the CPU
    sim = NewtonBackend.build(scene, solver="xpbd", device="cuda")   # or scene.settings["newton"]

Newton (``newton`` on PyPI, on top of warp-lang) is imported only when a scene is built.

Mapping of the abstract sheet (``xsim.hand_models``) onto Newton:

* Sheet: ``ModelBuilder.add_cloth_mesh`` from the shared mesh (same vertex order), built on the
  flat disc so that every rest length, rest pose and rest angle is the flat sheet's, then the
  particles are moved to the shared pre-cone start. Masses are the shared area-lumped masses.
* Stretch (setting ``membrane``; ``auto`` picks by solver): ``"triangles"`` (VBD's default):
  Newton's own stable neo-Hookean membrane per face from the same E, nu, t (Lame parameters of
  plane stress times t: mu = E t / (2 (1 + nu)), lambda = E t nu / (1 - nu^2)); both it and the
  shared springs give E t eps^2 A / (1 - nu) under an equibiaxial stretch, not under a uniaxial
  one (the springs' own Poisson error): a stated deviation. ``"springs"`` (XPBD's, which has no
  triangle elements): one Newton spring per mesh edge with the shared k_s and rest length, the
  shared model term by term. Not with VBD: a compressed spring's Hessian k (1 - l0 / l) is
  indefinite across it and Newton does not clamp it.
* Bending: one Newton bending edge per shared hinge, rest angle 0 (the flat disc). VBD's energy
  is 1/2 ke L (theta - theta0)^2 (L the rest length of the hinge edge), XPBD's 1/2 ke (theta -
  theta0)^2, so ke = k_b / L (VBD) or k_b (XPBD): the shared hinge energy exactly
  (tests/backends/test_newton.py scores Newton's arrays with its formulas against ``reference_energy``).
* Damping: the shared stiffness-proportional Rayleigh damping on the hinges as Newton's bending
  damping (kd = damping_s ke: the Gauss-Newton part of K, as the Warp backend does). Not on the
  membrane by default (setting ``membrane_damping``): VBD treats element damping implicitly, its
  Hessian kd / h adds damping_s / h times the membrane stiffness, and the per-vertex sweeps then
  stop converging. The membrane's in-plane modes are damped by the implicit step itself. The
  paper's mass damping -c m v is an external particle force set before every substep (explicit).
* Roll links: Newton springs of rest length 0 between each linked pair, all stages prebuilt with
  stiffness 0, switched per stage by writing the spring stiffness (``link_stiffness``). A
  zero-length spring's Hessian is k I (always positive), so VBD takes it implicitly and a link
  closes within a few substeps; VBD's colouring includes the links (a linked pair never shares
  a colour).
* Mount: the apex (and the grip, ``engage_grip``) are particles of zero mass whose positions
  are written with the hand pose before every substep; the grip moves onto each stage's places
  over ``grip_ramp_s``.
* Precision: Newton is float32. Its coordinates are the world's shifted by the hand position at
  build (apex at the origin), so the sheet lies within 0.05 m of zero: ulp ~4e-9 m, 8 times
  finer than at the world's z = 0.3 m; positions are returned in float64 world coordinates.

* Balls (``particles``): Newton rigid bodies (mass and the solid sphere's inertia 2/5 m r^2),
  stepped by VBD's rigid-body half (AVBD) with the cloth. Each carries two shapes: a sphere for
  the other balls (``particle_contact``), the container and the table, and an icosphere mesh of
  80 facets (``ball_subdivisions`` 1) against the sheet (``particle_sheet_contact``), because
  Newton collides a primitive sphere with cloth *vertices* only, and a 15 mm ball sinks between
  the sheet's ~9 mm edges, where a mesh shape gets Newton's full-surface contacts (vertex-face,
  face-vertex and edge-edge against the cloth triangles). The facets lie between the
  circumscribed and the inscribed radius, +-0.26 mm about the ball's radius. Until
  ``release_particles`` a ball is written back to its start after every substep (held still,
  it still pushes the sheet away).
* Container (``container_contact``): one static triangle mesh of the shared closed container
  (concave, no convex pieces), coarser than the shared 256 x 32 (``container_azimuths`` 64,
  ``container_levels`` 12 on a bowl's wall: its chords lie within 0.1 mm of the shared
  surface): the sheet collides with its triangles (full-surface contacts), the balls' spheres
  with its mesh. Table (``table``): a ground plane at ``table_height``.
* Contact law: Newton's penalty contacts, stiffness ``contact_ke`` (1e4 N/m: a resting 1.8 g
  ball sinks 2 um on one contact), damping ``contact_kd``, Coulomb friction with the scene's
  coefficient (Newton mixes a particle's and a shape's as sqrt(mu mu) = mu; VBD regularises
  it below a slip of ``friction_epsilon``). Contacts are detected once per step (``dt``) and
  kept for its substeps, with ``contact_gap`` (1 mm) of slack: a contact closing faster than
  ~1 m/s may be found one step late.
* Hand motion (``hand_motion``): ``set_hand_pose`` moves the kinematic apex and grip particles
  from where they are to their places in the new hand frame, linearly over the next step's
  substeps; the mount has no other rigid part in this backend.
* Penetration (diagnostics): a ball's centre against the sheet's triangles (thickened by t / 2),
  the container mesh and the table; a sheet vertex against the container and the table.

Effects: gravity, stretch, bending, damping, roll links, the grip, hand motion, balls, their
contacts with each other, the sheet, the container and the table, and friction. Refused by name:
sheet self-collision (Newton's VBD can do it; not built and checked here).
"""

from __future__ import annotations

import importlib.metadata
from typing import Any

import numpy as np

from ..scene import Scene, SceneError
from .base import MESH_LEVELS, Backend, BackendUnavailable, Deviation, Simulation

__all__ = ["NewtonBackend", "NewtonSimulation"]

SOLVERS = ("vbd", "xpbd")
MEMBRANES = ("auto", "triangles", "springs")
BALL_SHEET = ("vertices", "surface")

_mods: dict[str, Any] = {}


def _newton():
    """(newton, warp, kernels), imported on first use."""
    if not _mods:
        try:
            import newton
            import warp as wp
        except ImportError as err:
            raise BackendUnavailable(
                f"backend 'newton' needs the package newton (pip install 'xsim[newton]'): {err}") from None
        from .native_output import captured

        with captured("newton"):
            wp.config.log_level = wp.LOG_WARNING
            wp.init()

        @wp.kernel
        def mass_damping(qd: wp.array(dtype=wp.vec3), mass: wp.array(dtype=float), c: float,
                         f: wp.array(dtype=wp.vec3)):
            i = wp.tid()
            f[i] = -c * mass[i] * qd[i]

        @wp.kernel
        def place(index: wp.array(dtype=int), target: wp.array(dtype=wp.vec3), q: wp.array(dtype=wp.vec3),
                  qd: wp.array(dtype=wp.vec3)):
            k = wp.tid()
            q[index[k]] = target[k]
            qd[index[k]] = wp.vec3(0.0, 0.0, 0.0)

        @wp.kernel
        def mesh_overlap(mesh: wp.uint64, x: wp.array(dtype=wp.vec3), radius: float, max_dist: float,
                         out: wp.array(dtype=float)):
            i = wp.tid()
            out[i] = 0.0
            q = wp.mesh_query_point_sign_normal(mesh, x[i], max_dist)
            if q.result:
                d = q.sign * wp.length(x[i] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
                out[i] = wp.max(radius - d, 0.0)

        _mods.update(newton=newton, wp=wp, mass_damping=mass_damping, place=place, mesh_overlap=mesh_overlap)
    return _mods


def _distance_to_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(P,) distance from each point p (P, 3) to the nearest of the triangles (a, b, c) (T, 3)."""
    p = p[:, None, :]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v, w = vb / denom, vc / denom
        q = a + ab * v[..., None] + ac * w[..., None]  # interior
        t_ab = np.clip(d1 / (d1 - d3), 0, 1)
        t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    q = np.where(on_bc[..., None], b + (c - b) * np.nan_to_num(t_bc)[..., None], q)
    q = np.where(on_ac[..., None], a + ac * np.nan_to_num(t_ac)[..., None], q)
    q = np.where(on_ab[..., None], a + ab * np.nan_to_num(t_ab)[..., None], q)
    q = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, q)
    q = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, q)
    q = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, q)
    return np.linalg.norm(p - q, axis=-1).min(axis=1)


def _vertex_colouring(n: int, pairs: np.ndarray) -> list[np.ndarray]:
    """Greedy colouring of n vertices so that no pair (row of ``pairs``) shares a colour."""
    neighbours: list[set[int]] = [set() for _ in range(n)]
    for i, j in np.asarray(pairs, int):
        if i != j:
            neighbours[i].add(j)
            neighbours[j].add(i)
    colour = np.full(n, -1)
    for v in sorted(range(n), key=lambda v: -len(neighbours[v])):
        taken = {colour[u] for u in neighbours[v]}
        c = 0
        while c in taken:
            c += 1
        colour[v] = c
    return [np.flatnonzero(colour == c) for c in range(colour.max() + 1)]


class NewtonBackend(Backend):
    name = "newton"
    # "cuda" is not declared: the device setting accepts "cuda" / "cuda:N" (Newton runs there), but
    # this backend has not been run on a CUDA machine.
    CAPABILITIES = frozenset({
        "snapshot",
        "gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links", "hand_motion",
        "particles", "particle_contact", "particle_sheet_contact", "friction", "table", "container_contact",
    })
    KNOWN_LIMITS: dict[str, str] = {
        "hang": "held by the apex alone the roll-60 cone collapses to 27.9 deg half-angle against the model's 56.2 "
                "(rim 45.4 mm against 83.3; measured, VBD 10 x 5 iterations); with the grip it is 56.42 deg. Cause: "
                "VBD not converged at 5 iterations (its per-vertex sweeps barely reach the sheet's global bending "
                "mode that only the apex holds): at 20 iterations the same roll gives 54.38 deg, rim 81.77 mm, "
                "out-of-round 7.40 mm, tilt 11.8 deg, not settled (drift -0.96 deg/s) for 686 s of CPU (measured), "
                "still outside 0.5 deg: not fixed",
        "cup": "kept 1 of 10 balls, 9 spilled over the rim, none through the sheet, deepest penetration 0.27 mm "
               "(measured, 743 s of CPU); after a roll of 20 ms stages instead (0.29 s before release, the rest "
               "alike) all ten are kept and at rest (below 0.5 mm/s, 0.22 mm into the sheet) 2.9 s after release "
               "(measured): the loss comes with the contract's full roll (balls held 1.7 s before release), "
               "cause not yet found",
    }
    # A roll 60 costs ~166 s of CPU here (VBD, 10 substeps x 5 iterations, on the CPU): the rolls are -m slow.
    # With balls every step also detects contacts: ~0.2 s of CPU per simulated ms in the cup, so the
    # cup is slow, and so are the short cup-scene claims (same_seed ~35 s, balls_wait ~20 s of CPU).
    # So are the claims that step Newton's solver at all (snapshot ~35 s, built_objects, batch,
    # material_fields ~40 s together, warm): on a fresh machine the first of them also compiles
    # Newton's kernels (the default-run Newton rows took 4 min of CPU cold, snapshot alone 130 s),
    # which a two-core CI run cannot afford; the material mapping is checked without stepping in
    # tests/backends/test_newton.py.
    SLOW_CLAIMS: frozenset[str] = frozenset({"roll_bucket", "model_gap", "hang", "hard_case", "cup", "same_seed",
                                             "balls_wait", "snapshot", "built_objects", "batch", "material_fields"})
    # substeps 5: h = 0.2 ms instead of 0.1 ms
    FIDELITY_LEVELS = {**MESH_LEVELS, "coarse-substeps5": {**MESH_LEVELS["coarse"], "settings.newton.substeps": 5},
                       "substeps5": {"settings.newton.substeps": 5}}
    DEFAULT_CHEAP_LEVEL = "coarse"

    @classmethod
    def version(cls) -> str:
        try:
            return f"newton {importlib.metadata.version('newton')}"
        except importlib.metadata.PackageNotFoundError:
            raise BackendUnavailable("backend 'newton' needs the package newton (pip install 'xsim[newton]')") from None

    @classmethod
    def default_settings(cls) -> dict[str, Any]:
        return {
            "solver": "vbd",  # "vbd" (vertex block descent) or "xpbd"
            "dt": 1e-3,  # s, one protocol step
            "substeps": 10,  # solver steps per protocol step
            "iterations": 5,  # solver iterations per substep
            "device": "cpu",  # "cpu", "cuda" or "cuda:N"
            "membrane": "auto",  # "triangles" (Newton's neo-Hookean, VBD only), "springs" (the shared k_s); auto: by solver
            "membrane_damping": False,  # stiffness-proportional damping on the membrane too (off: see docstring)
            "membrane_scale": 1.0,  # factor on the membrane stiffness (a stated deviation when not 1)
            "link_stiffness": 1e5,  # N/m, a roll link (zero-length spring)
            "grip_ramp_s": 0.02,  # s: the grip moves onto a stage's places over this time
            "table_height": 0.0,  # m, world z of the table plane (effect "table")
            "contact_ke": 1e4,  # N/m, normal stiffness of every contact (sheet, balls, container, table)
            "contact_kd": 1e-3,  # N s/m, normal damping of every contact
            "contact_gap": 0.001,  # m, detection slack beyond touching (collisions are detected once a step)
            "container_azimuths": 64,  # facets around the container mesh (the shared geometry: 256)
            "container_levels": 12,  # facets from floor to rim of a curved (bowl) wall (shared: 32)
            "ball_sheet_contact": "surface",  # a ball as an icosphere against every sheet feature, or "vertices" (a sphere, vertices only)
            "ball_subdivisions": 1,  # icosphere subdivisions of a ball (ball_sheet_contact "surface")
        }

    @classmethod
    def _validated(cls, settings: dict) -> dict:
        out = dict(settings)
        if out["solver"] not in SOLVERS:
            raise SceneError(f"newton setting 'solver'={out['solver']!r}: allowed {', '.join(SOLVERS)}")
        if out["membrane"] not in MEMBRANES:
            raise SceneError(f"newton setting 'membrane'={out['membrane']!r}: allowed {', '.join(MEMBRANES)}")
        if out["membrane"] == "auto":
            out["membrane"] = "triangles" if out["solver"] == "vbd" else "springs"
        if out["membrane"] == "triangles" and out["solver"] != "vbd":
            raise SceneError("newton setting 'membrane'='triangles' needs solver 'vbd' "
                             "(Newton's XPBD has no triangle elements); use membrane 'springs'")
        for key in ("dt", "link_stiffness", "grip_ramp_s", "membrane_scale", "contact_ke", "contact_gap"):
            if not float(out[key]) > 0:
                raise SceneError(f"newton setting '{key}'={out[key]!r}: must be > 0")
        for key in ("substeps", "iterations"):
            if int(out[key]) < 1:
                raise SceneError(f"newton setting '{key}'={out[key]!r}: must be >= 1")
        if not float(out["contact_kd"]) >= 0:
            raise SceneError(f"newton setting 'contact_kd'={out['contact_kd']!r}: must be >= 0")
        for key in ("container_azimuths", "container_levels"):
            if int(out[key]) < 8:
                raise SceneError(f"newton setting '{key}'={out[key]!r}: must be >= 8")
        if out["ball_sheet_contact"] not in BALL_SHEET:
            raise SceneError(f"newton setting 'ball_sheet_contact'={out['ball_sheet_contact']!r}: "
                             f"allowed {', '.join(BALL_SHEET)}")
        if not 0 <= int(out["ball_subdivisions"]) <= 4:
            raise SceneError(f"newton setting 'ball_subdivisions'={out['ball_subdivisions']!r}: allowed 0 to 4")
        device = str(out["device"])
        if device != "cpu" and not (device == "cuda" or (device.startswith("cuda:") and device[5:].isdigit())):
            raise SceneError(f"newton setting 'device'={device!r}: allowed 'cpu', 'cuda' or 'cuda:N'")
        return out

    @classmethod
    def _build(cls, scene: Scene, settings: dict) -> "NewtonSimulation":
        settings = cls._validated(settings)
        mods = _newton()
        if settings["device"] != "cpu" and mods["wp"].get_cuda_device_count() == 0:
            raise BackendUnavailable(f"newton device '{settings['device']}' asked for, but this machine has no CUDA device")
        return NewtonSimulation(scene, settings)


class NewtonSimulation(Simulation):
    backend = "newton"

    def __init__(self, scene: Scene, settings: dict):
        super().__init__(scene, settings)
        m = _newton()
        self._nt, self._wp = m["newton"], m["wp"]
        self._origin = np.asarray(scene.hand.position, float).copy()  # Newton frame = world - origin
        self.deviations = self._deviations()
        self._build_model()
        self._held: dict[int, np.ndarray] = {}  # particle -> hand-frame place
        self._ramp: tuple[np.ndarray, np.ndarray, np.ndarray, int, int] | None = None
        self._hand_move: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._hold(np.array([self.hand.mount.apex]), np.zeros((1, 3)))
        self._grip_engaged = False

    # ---- model ------------------------------------------------------------------------------
    def _build_model(self) -> None:
        nt, wp, s, e = self._nt, self._wp, self.settings, self.scene.effects
        hand, mesh, prm = self.hand, self.hand.mesh, self.hand.params
        vbd = s["solver"] == "vbd"
        damping_s = prm.damping_s if e.sheet_damping else 0.0
        mat, t = hand.material, mesh.thickness
        scale = float(s["membrane_scale"])
        mu = scale * mat.youngs_modulus * t / (2 * (1 + mat.poisson))
        lam = scale * mat.youngs_modulus * t * mat.poisson / (1 - mat.poisson**2)
        triangles = s["membrane"] == "triangles" and e.sheet_stretch
        b = nt.ModelBuilder(up_axis=nt.Axis.Z, gravity=tuple(float(g) for g in self.scene.gravity()))
        flat = self.hand_to_world(mesh.vertices) - self._origin
        b.add_cloth_mesh(
            pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0, vel=wp.vec3(0.0, 0.0, 0.0),
            vertices=[wp.vec3(*v) for v in flat], indices=mesh.faces.ravel().tolist(),
            density=mat.surface_density(t),
            tri_ke=mu if triangles else 0.0, tri_ka=lam if triangles else 0.0,
            tri_kd=damping_s * mu / 2 if triangles and s["membrane_damping"] else 0.0, tri_drag=0.0, tri_lift=0.0,
            edge_ke=0.0, edge_kd=0.0, particle_radius=t / 2,
        )
        # Bending: Newton's edge (o0, o1, v0, v1) <- the shared hinge on the same edge.
        k_of = {}
        if e.sheet_bending:
            for (p, q, _, _), k in zip(prm.hinges, prm.k_bend):
                k_of[(min(p, q), max(p, q))] = float(k)
        self._edge_key = []
        for n, (o0, o1, v0, v1) in enumerate(b.edge_indices):
            key = (min(v0, v1), max(v0, v1))
            k = k_of.get(key, 0.0) if o0 >= 0 and o1 >= 0 else 0.0
            ke = k / b.edge_rest_length[n] if vbd else k
            b.edge_bending_properties[n] = (ke, damping_s * ke)
            b.edge_rest_angle[n] = 0.0
            self._edge_key.append(key)
        start = self._start - self._origin
        for i in range(mesh.n_vertices):
            b.particle_q[i] = wp.vec3(*start[i])
            b.particle_mass[i] = float(prm.mass[i])
        b.particle_mass[mesh.apex] = 0.0
        self._mass = np.asarray(prm.mass, float)
        # Springs: the shared stretch (membrane "springs"), then every stage's links.
        if e.sheet_stretch and not triangles:
            for (i, j), k in zip(prm.edges, prm.k_stretch):
                b.add_spring(int(i), int(j), float(scale * k), float(damping_s * scale * k * s["membrane_damping"]),
                             control=0.0)
            for n in range(len(prm.edges)):
                b.spring_rest_length[n] = float(prm.rest_length[n])
        self._n_stretch = len(b.spring_rest_length)
        links, stage_of = [], []
        if e.roll_links:
            for k, pairs in enumerate(hand.schedule.stages, start=1):
                for i, j in pairs:
                    b.add_spring(int(i), int(j), 0.0, 0.0, control=0.0)
                    links.append((int(i), int(j)))
                    stage_of.append(k)
        self._links = np.asarray(links, int).reshape(-1, 2)
        self._link_stage = np.asarray(stage_of, int)
        self._n_links = len(links)
        for n in range(self._n_stretch, self._n_stretch + self._n_links):
            b.spring_rest_length[n] = 0.0
        self._build_contact_shapes(b)
        if vbd:
            graph = np.concatenate([prm.edges, prm.hinges[:, 2:], self._links]) if len(prm.hinges) else prm.edges
            b.set_coloring(_vertex_colouring(mesh.n_vertices, graph))
            # Free balls share no joint: one colour (their contacts are solved within each sweep).
            b.body_color_groups = [np.arange(self._n_balls, dtype=int)] if self._n_balls else []
        device = s["device"]
        self.model = b.finalize(device=device)
        contact = b.shape_count > 0
        if contact:
            self.model.soft_contact_ke = float(s["contact_ke"])
            self.model.soft_contact_kd = float(s["contact_kd"])
            self.model.soft_contact_mu = float(self.scene.friction_coefficient())
        if vbd:
            self.solver = nt.solvers.SolverVBD(self.model, iterations=int(s["iterations"]),
                                               rigid_body_particle_contact_buffer_size=1024)
        else:
            self.solver = nt.solvers.SolverXPBD(self.model, iterations=int(s["iterations"]))
        self.state_0, self.state_1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        self.pipeline = self.contacts = None
        if contact:
            full = bool(self._container_shapes or self._ball_mesh_shapes)
            self.pipeline = nt.CollisionPipeline(self.model, broad_phase="nxn",
                                                 soft_contact_gap=float(s["contact_gap"]),
                                                 enable_rigid_soft_full_surface_contact=full)
            self.contacts = self.pipeline.contacts()
        self._released = False
        self._ball_q0 = self.state_0.body_q.numpy().copy() if self._n_balls else None
        self._container_mesh = None
        if self._container_shapes:
            cm = self._container_trimesh()
            self._container_mesh = wp.Mesh(points=wp.array(np.asarray(cm.vertices - self._origin, np.float32),
                                                            dtype=wp.vec3, device=device),
                                           indices=wp.array(np.asarray(cm.faces, np.int32).ravel(), dtype=int,
                                                            device=device))
        self._spring_k = self.model.spring_stiffness.numpy().astype(np.float64)
        self._spring_kd = self.model.spring_damping.numpy().astype(np.float64)
        self._spring_rest = self.model.spring_rest_length.numpy().astype(np.float64)
        self._inv_mass = self.model.particle_inv_mass.numpy().copy()
        self._pmass = self.model.particle_mass.numpy().copy()

    def _container_trimesh(self):
        """The scene's container as one closed triangle mesh, ``container_azimuths`` around."""
        c = self.scene.container_model()
        levels = None if c.profile != "spherical" else int(self.settings["container_levels"])
        return c.mesh(n_azimuth=int(self.settings["container_azimuths"]), n_levels=levels)

    def _build_contact_shapes(self, b) -> None:
        """The contact shapes the scene's effects name: the table plane, the container (one
        static triangle mesh, concave), the balls (rigid bodies: a sphere against each other, the
        container and the table; an icosphere mesh of the same radius against the sheet)."""
        nt, wp, s, e, sc = self._nt, self._wp, self.settings, self.scene.effects, self.scene
        mu = sc.friction_coefficient()
        gap = float(s["contact_gap"])
        b.rigid_gap = gap

        def cfg(particles: bool, shapes: bool):
            return nt.ModelBuilder.ShapeConfig(
                density=0.0, ke=float(s["contact_ke"]), kd=float(s["contact_kd"]), mu=mu, mu_torsional=0.0,
                mu_rolling=0.0, margin=0.0, gap=gap, has_particle_collision=particles, has_shape_collision=shapes)

        self._table_shape = None
        self._container_shapes: list[int] = []
        self._ball_mesh_shapes: list[int] = []
        self._ball_bodies: list[int] = []
        self._n_balls = 0
        if e.table:
            self._table_shape = b.add_ground_plane(height=float(s["table_height"]) - float(self._origin[2]),
                                                   cfg=cfg(True, True))
        if e.container_contact:
            cm = self._container_trimesh()
            mesh = nt.Mesh(np.asarray(cm.vertices - self._origin, np.float32), np.asarray(cm.faces, np.int32).ravel(),
                           compute_inertia=False)
            self._container_shapes.append(b.add_shape_mesh(-1, mesh=mesh, cfg=cfg(True, True)))
        if not e.particles:
            return
        import trimesh

        balls = sc.balls
        r = balls.diameter / 2
        inertia = 0.4 * balls.mass * r * r
        ico = None
        surface = s["ball_sheet_contact"] == "surface"
        if e.particle_sheet_contact and surface:
            sphere = trimesh.creation.icosphere(subdivisions=int(s["ball_subdivisions"]), radius=1.0)
            # Facets between the circumscribed and the inscribed radius: vertices and face centres
            # lie on either side of the ball's radius by the same distance.
            inner = float(np.linalg.norm(sphere.triangles_center, axis=1).min())
            sphere.vertices *= 2 * r / (1 + inner)
            ico = nt.Mesh(np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.int32).ravel(),
                          compute_inertia=False)
        spheres = []
        for x in self.ball_start_positions() - self._origin:
            body = b.add_body(xform=wp.transform(wp.vec3(*x), wp.quat_identity()), mass=float(balls.mass),
                              inertia=wp.mat33(inertia, 0.0, 0.0, 0.0, inertia, 0.0, 0.0, 0.0, inertia),
                              lock_inertia=True)
            self._ball_bodies.append(body)
            spheres.append(b.add_shape_sphere(body, radius=r,
                                              cfg=cfg(e.particle_sheet_contact and not surface, True)))
            if ico is not None:
                self._ball_mesh_shapes.append(b.add_shape_mesh(body, mesh=ico, cfg=cfg(True, False)))
        self._n_balls = len(spheres)
        if not e.particle_contact:
            for i in range(len(spheres)):
                for j in range(i + 1, len(spheres)):
                    b.add_shape_collision_filter_pair(spheres[i], spheres[j])

    def _deviations(self) -> list[Deviation]:
        out, e, s = [], self.scene.effects, self.settings
        if e.sheet_stretch and s["membrane"] == "triangles":
            out.append(Deviation(
                what="membrane stiffness", asked="the shared k_s per edge (youngs_modulus, poisson, thickness)",
                used="Newton's neo-Hookean triangle membrane, mu = E t / (2 (1 + nu)), lambda = E t nu / (1 - nu^2)",
                why="membrane 'triangles' asks for Newton's own membrane element"))
        if e.sheet_damping and self.hand.params.damping_s > 0:
            membrane = s["membrane"] == "triangles"
            out.append(Deviation(
                what="damping matrix", asked="-damping_s K v with K the full elastic Hessian",
                used="Newton's element damping kd = damping_s k along each hinge"
                     + (" and spring" if not membrane and s["membrane_damping"] else "")
                     + ("" if s["membrane_damping"] else "; none on the membrane")
                     + ("; membrane: C-rate damping kd = damping_s mu t / 2 (shear part only)"
                        if membrane and s["membrane_damping"] else ""),
                why="VBD's implicit element damping adds damping_s / h = 20 times the membrane stiffness to its "
                    "Hessian and its sweeps stop converging (2.5 % strain before stage 1 at roll 60, measured)"
                    if not s["membrane_damping"] else "Newton damps each element along its own constraint gradient"))
            out.append(Deviation(
                what="mass damping (mass_damping_per_s)", asked="-c m v in the implicit step",
                used="-c m v as an external force set before every substep (explicit; c h ~ 4e-4)",
                why="Newton's cloth particles have no linear drag of their own"))
        if e.particles:
            out.append(Deviation(
                what="balls", asked="rigid spheres",
                used=("rigid bodies; against the sheet an icosphere of 80 facets within 0.26 mm of the radius"
                      if e.particle_sheet_contact and s["ball_sheet_contact"] == "surface" else
                      "rigid bodies; against the sheet a sphere touching its vertices only"
                      if e.particle_sheet_contact else "rigid bodies"),
                why="Newton collides cloth with a primitive sphere at the cloth's vertices only; a mesh shape "
                    "gets its full-surface (vertex-face, edge-edge) contacts"))
        if e.container_contact:
            out.append(Deviation(
                what="container mesh", asked="the shared container mesh (256 around, 32 levels on a bowl)",
                used=f"{s['container_azimuths']} around, {s['container_levels']} levels on a bowl",
                why="Newton's full-surface sheet-container contacts scale with the facets (CPU time)"))
        if e.any_contact or e.particles:
            out.append(Deviation(
                what="contact law", asked="rigid, non-penetrating contacts",
                used=f"Newton's penalty contacts: ke {s['contact_ke']:g} N/m, kd {s['contact_kd']:g} N s/m, "
                     f"detected once per step with {1e3 * s['contact_gap']:g} mm slack",
                why="VBD's contact model"))
        out.append(Deviation(
            what="precision", asked="float64", used="float32 (Newton's), coordinates relative to the hand position at build",
            why="Newton stores particle state in float32"))
        return out

    # ---- mount -------------------------------------------------------------------------------
    def _hold(self, index: np.ndarray, local: np.ndarray) -> None:
        """Make particles ``index`` kinematic at hand-frame places ``local`` (placed now)."""
        for i, x in zip(np.asarray(index, int), np.asarray(local, float)):
            self._held[int(i)] = x.copy()
        self._set_mass(index, 0.0)
        self._place(np.asarray(index, int), self._to_newton(np.asarray(local, float)))

    def _set_mass(self, index, mass: float) -> None:
        index = np.asarray(index, int)
        self._pmass[index] = mass
        self._inv_mass[index] = 0.0 if mass == 0 else 1.0 / mass
        self.model.particle_mass.assign(self._pmass)
        self.model.particle_inv_mass.assign(self._inv_mass)

    def _to_newton(self, local: np.ndarray) -> np.ndarray:
        return self.hand_to_world(local) - self._origin

    def _place(self, index: np.ndarray, target: np.ndarray) -> None:
        wp, dev = self._wp, self.model.device
        wp.launch(_mods["place"], dim=len(index),
                  inputs=[wp.array(index.astype(np.int32), dtype=int, device=dev),
                          wp.array(target.astype(np.float32), dtype=wp.vec3, device=dev),
                          self.state_0.particle_q, self.state_0.particle_qd], device=dev)

    def _move_hand(self, R: np.ndarray, p: np.ndarray) -> None:
        """The held particles go from where they are to their places in the new hand frame over
        the substeps of the next step (a jump of a kinematic vertex would be a shock to its
        neighbours)."""
        index = np.array(sorted(self._held))
        self._ramp = None
        here = self.state_0.particle_q.numpy()[index].astype(np.float64)
        self._hand_move = (index, here, self._to_newton(np.array([self._held[i] for i in index])))

    def release_particles(self) -> None:
        if not self.scene.effects.particles:
            raise NotImplementedError("newton: this scene has no particles")
        self._released = True

    def particles(self) -> np.ndarray:
        if not self._n_balls:
            return np.zeros((0, 3))
        if not self._released:  # held at their start until released
            return self.ball_start_positions()
        return self.state_0.body_q.numpy()[:, :3].astype(np.float64) + self._origin

    def _set_grip_targets(self, targets: np.ndarray) -> None:
        grip = np.asarray(self.hand.mount.grip, int)
        if not self._grip_engaged:
            self._grip_engaged = True
            here = self.world_to_hand(self.sheet_vertices()[grip])
            self._hold(grip, here)
        start = np.array([self._held[int(i)] for i in grip])
        total = max(1, int(round(float(self.settings["grip_ramp_s"]) / self.dt)))
        self._ramp = (grip, start, np.asarray(targets, float), total, 0)

    # ---- links -------------------------------------------------------------------------------
    def _activate_links(self, stage: int) -> None:
        if not self._n_links:
            return
        on = self._link_stage == stage
        k = self._spring_k.copy()
        kd = self._spring_kd.copy()
        sl = slice(self._n_stretch, self._n_stretch + self._n_links)
        k[sl] = np.where(on, float(self.settings["link_stiffness"]), 0.0)
        kd[sl] = 0.0
        self._spring_k, self._spring_kd = k, kd
        self.model.spring_stiffness.assign(k.astype(np.float32))
        self.model.spring_damping.assign(kd.astype(np.float32))

    # ---- stepping ----------------------------------------------------------------------------
    def _step(self, n: int) -> None:
        wp = self._wp
        sub = int(self.settings["substeps"])
        h = self.dt / sub
        c = self.hand.params.mass_damping_per_s if self.scene.effects.sheet_damping else 0.0
        for _ in range(n):
            if self._ramp is not None:
                index, start, goal, total, done = self._ramp
                done += 1
                f = min(done / total, 1.0)
                local = (1 - f) * start + f * goal
                for i, x in zip(index, local):
                    self._held[int(i)] = x
                self._place(index, self._to_newton(local))
                self._ramp = None if done >= total else (index, start, goal, total, done)
            move, self._hand_move = self._hand_move, None
            if self.pipeline is not None:
                self.pipeline.collide(self.state_0, self.contacts)
            for j in range(sub):
                if move is not None:
                    index, here, there = move
                    f = (j + 1) / sub
                    self._place(index, (1 - f) * here + f * there)
                self.state_0.clear_forces()
                if c > 0:
                    wp.launch(_mods["mass_damping"], dim=self.model.particle_count,
                              inputs=[self.state_0.particle_qd, self.model.particle_mass, float(c)],
                              outputs=[self.state_0.particle_f], device=self.model.device)
                self.solver.step(self.state_0, self.state_1, self.control, self.contacts, h)
                self.state_0, self.state_1 = self.state_1, self.state_0
                if self._n_balls and not self._released:
                    self.state_0.body_q.assign(self._ball_q0)
                    self.state_0.body_qd.zero_()

    # ---- state -------------------------------------------------------------------------------
    def sheet_vertices(self) -> np.ndarray:
        return self.state_0.particle_q.numpy().astype(np.float64) + self._origin

    def get_state(self) -> dict:
        return {
            "backend": "newton",
            "q": self.state_0.particle_q.numpy().copy(), "qd": self.state_0.particle_qd.numpy().copy(),
            "stage": self.stage, "steps_taken": self.steps_taken,
            "hand_R": self._hand_R.copy(), "hand_p": self._hand_p.copy(),
            "held": {int(i): x.copy() for i, x in self._held.items()},
            "ramp": None if self._ramp is None else tuple(np.copy(v) if isinstance(v, np.ndarray) else v
                                                         for v in self._ramp),
            "grip_engaged": self._grip_engaged,
            "spring_k": self._spring_k.copy(), "spring_kd": self._spring_kd.copy(),
            "mass": self._pmass.copy(), "inv_mass": self._inv_mass.copy(),
            "hand_move": None if self._hand_move is None else tuple(v.copy() for v in self._hand_move),
            "released": self._released,
            "body_q": self.state_0.body_q.numpy().copy() if self._n_balls else None,
            "body_qd": self.state_0.body_qd.numpy().copy() if self._n_balls else None,
            "solver": self._solver_state(),
        }

    # Arrays of SolverVBD that carry from one step into the next (rigid-body history).
    _SOLVER_ARRAYS = ("body_q_prev", "body_inertia_q")

    def _solver_state(self) -> dict:
        out = {}
        for name in self._SOLVER_ARRAYS:
            a = getattr(self.solver, name, None)
            if a is not None and hasattr(a, "numpy"):
                out[name] = a.numpy().copy()
        return out

    def set_state(self, state: dict) -> None:
        if state.get("backend") != "newton" or "q" not in state:
            raise ValueError("not a newton state: pass what get_state() of a newton simulation returned")
        if np.shape(state["q"]) != (self.model.particle_count, 3) or len(state["spring_k"]) != len(self._spring_k):
            raise ValueError(f"newton state does not fit this simulation ({self.model.particle_count} particles, "
                             f"{self._n_links} links): snapshots resume only the scene they came from")
        self.state_0.particle_q.assign(state["q"])
        self.state_0.particle_qd.assign(state["qd"])
        self.stage, self.steps_taken = int(state["stage"]), int(state["steps_taken"])
        self._hand_R, self._hand_p = state["hand_R"].copy(), state["hand_p"].copy()
        self._held = {int(i): np.asarray(x, float).copy() for i, x in state["held"].items()}
        self._ramp = None if state["ramp"] is None else tuple(
            np.copy(v) if isinstance(v, np.ndarray) else v for v in state["ramp"])
        self._grip_engaged = bool(state["grip_engaged"])
        self._spring_k, self._spring_kd = state["spring_k"].copy(), state["spring_kd"].copy()
        self._pmass, self._inv_mass = state["mass"].copy(), state["inv_mass"].copy()
        self.model.spring_stiffness.assign(self._spring_k.astype(np.float32))
        self.model.spring_damping.assign(self._spring_kd.astype(np.float32))
        self.model.particle_mass.assign(self._pmass)
        self.model.particle_inv_mass.assign(self._inv_mass)
        move = state.get("hand_move")
        self._hand_move = None if move is None else tuple(np.copy(v) for v in move)
        self._released = bool(state.get("released", False))
        if self._n_balls:
            self.state_0.body_q.assign(state["body_q"])
            self.state_0.body_qd.assign(state["body_qd"])
        for name, value in state.get("solver", {}).items():
            getattr(self.solver, name).assign(value)

    def contact_objects(self) -> dict[str, int]:
        return {"balls": self._n_balls, "table": int(self._table_shape is not None),
                "container": len(self._container_shapes), "self_collision": 0}

    def _max_penetration(self) -> float:
        """Deepest overlap (m) of a ball with the sheet (its mid-surface thickened by t / 2), the
        container or the table, and of a sheet vertex (radius t / 2) with the container or table."""
        e, half = self.scene.effects, self.hand.mesh.thickness / 2
        x = self.sheet_vertices()
        balls = self.particles() if self._released else np.zeros((0, 3))
        r = self.scene.balls.diameter / 2 if self._n_balls else 0.0
        pen = 0.0
        if len(balls) and e.particle_sheet_contact:
            f = self.hand.mesh.faces
            d = _distance_to_triangles(balls, x[f[:, 0]], x[f[:, 1]], x[f[:, 2]])
            pen = max(pen, float((r + half - d).max()))
        if self._table_shape is not None:
            z0 = float(self.settings["table_height"])
            pen = max(pen, float((z0 - (x[:, 2] - half)).max()))
            if len(balls):
                pen = max(pen, float((z0 - (balls[:, 2] - r)).max()))
        if self._container_mesh is not None:
            pen = max(pen, self._container_overlap(x, half))
            if len(balls):
                pen = max(pen, self._container_overlap(balls, r))
        return max(pen, 0.0)

    def _container_overlap(self, x: np.ndarray, radius: float) -> float:
        wp, dev = self._wp, self.model.device
        out = wp.zeros(len(x), dtype=float, device=dev)
        wp.launch(_mods["mesh_overlap"], dim=len(x),
                  inputs=[self._container_mesh.id, wp.array((x - self._origin).astype(np.float32), dtype=wp.vec3, device=dev),
                          float(radius), 0.05, out], device=dev)
        return float(out.numpy().max())

    def _engine_warnings(self) -> list[str]:
        x = self.sheet_vertices()
        if not np.isfinite(x).all():
            return ["instability: non-finite positions in the newton solver"]
        strain = self.max_edge_strain()
        return [f"stretch: an edge is strained {100 * strain:.1f}% (solver not converged)"] if strain > 0.05 else []

    def newton_elastic_energy(self, x_hand: np.ndarray | None = None) -> dict[str, float]:
        """Newton's own elastic energy (J) of a sheet (hand frame; default: the current one),
        from the model's arrays and its element formulas: springs 1/2 k (l - l0)^2 (the links
        excluded), bending 1/2 ke [L] (theta - theta0)^2 with theta Newton's dihedral angle."""
        x = self._to_newton(self.sheet_in_hand_frame() if x_hand is None else np.asarray(x_hand, float))
        m = self.model
        out = {"stretch": 0.0, "membrane": 0.0, "bending": 0.0}
        if m.tri_count:
            tri = m.tri_indices.numpy()
            mat = m.tri_materials.numpy().astype(float)
            pose = m.tri_poses.numpy().astype(float)
            area = m.tri_areas.numpy().astype(float)
            x0 = x[tri[:, 0]]
            D = np.stack([x[tri[:, 1]] - x0, x[tri[:, 2]] - x0], axis=2)  # (T, 3, 2)
            F = D @ pose
            mu, lam = mat[:, 0], mat[:, 1] + mat[:, 0]
            alpha = 1 + mu / lam
            Ic = np.einsum("tij,tij->t", F, F)
            Js = np.linalg.norm(np.cross(F[:, :, 0], F[:, :, 1]), axis=1)
            psi = mu / 2 * (Ic - 2) + lam / 2 * ((Js - alpha) ** 2 - (1 - alpha) ** 2)  # 0 at rest
            out["membrane"] = float(np.sum(area * psi))
        if self._n_stretch:
            ij = m.spring_indices.numpy().reshape(-1, 2)[: self._n_stretch]
            k = m.spring_stiffness.numpy()[: self._n_stretch].astype(float)
            l0 = m.spring_rest_length.numpy()[: self._n_stretch].astype(float)
            length = np.linalg.norm(x[ij[:, 0]] - x[ij[:, 1]], axis=1)
            out["stretch"] = float(0.5 * np.sum(k * (length - l0) ** 2))
        ed = m.edge_indices.numpy()
        props = m.edge_bending_properties.numpy().astype(float)
        ok = (ed[:, 0] >= 0) & (ed[:, 1] >= 0)
        ed, props = ed[ok], props[ok]
        rest = m.edge_rest_angle.numpy()[ok].astype(float)
        L = m.edge_rest_length.numpy()[ok].astype(float)
        x0, x1, x2, x3 = (x[ed[:, c]] for c in range(4))
        n1 = np.cross(x2 - x0, x3 - x0)
        n2 = np.cross(x3 - x1, x2 - x1)
        n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
        n2 /= np.linalg.norm(n2, axis=1, keepdims=True)
        e = (x3 - x2) / np.linalg.norm(x3 - x2, axis=1, keepdims=True)
        theta = np.arctan2(np.einsum("ij,ij->i", np.cross(n1, n2), e), np.einsum("ij,ij->i", n1, n2))
        scale = L if self.settings["solver"] == "vbd" else 1.0
        out["bending"] = float(0.5 * np.sum(props[:, 0] * scale * (theta - rest) ** 2))
        return out
