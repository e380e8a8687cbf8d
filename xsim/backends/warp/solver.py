"""The XPBD engine: W worlds on one Warp device, every world advanced by a whole step in one launch.

One step of ``dt`` is ``substeps`` substeps of h = dt / substeps (Macklin et al. 2019, "Small
steps in physics simulation": substeps beat iterations for stiff constraints). Each substep:

1. predict (symplectic Euler; kinematic mount vertices follow the hand frame, interpolated
   across the step);
2. ``iterations`` sweeps of: bending colours, stretch colours (XPBD, Gauss-Seidel by colour),
   contacts (Jacobi average: balls against the sheet and each other, and, where the scene
   asks for ``sheet_self_collision``, each sheet vertex against every face of its own sheet
   but its own and its link partners', kept a thickness apart on the side it came from),
   container and table, roll links (hard, shrinking allowed gap);
3. velocities from positions;
4. Rayleigh damping as a split, implicit velocity step per spring and hinge (same colours).
   XPBD's built-in damping (gamma = damping_s / h in the constraint update) was tried first:
   at h = 0.1 ms gamma = 20 divides every constraint correction by 21, the stiff network no
   longer converged and the rolled cone collapsed under gravity (half-angle 26 deg at roll 60).

Self-collision tests every vertex against every face of its sheet (no broad phase): on the
default mesh (4 rings x 72) a roll 120 cost 140 s of CPU against 10.9 s without it, and there
the held cone's result was unchanged to 0.001 deg / 0.001 mm (no vertex within 1.08 mm of a face
other than its own and its partners': the overlap's layers meet only at the links; measured).

One kernel (``step.py``) advances every world by a whole step, a thread block per world (one
thread on the CPU, where a launch runs its threads in turn): each phase of a substep is a loop
over the block's threads, phases apart by a block barrier. An earlier path launched each colour
and contact family over all worlds; on the CPU the two gave the same numbers bit for bit, and the
one-launch step was the faster on both devices (cloth at 1024 worlds in float32 on an H200: 1.8x,
reports/gpu/summary.json), so the other was removed (tests/data holds its states, which this step reproduces).
Container contacts skip the mesh query where a distance grid of the container puts a particle clear
of the wall (``container_cull``; the same results).

The step is captured once as a graph and replayed (on CUDA, and on the CPU, where it removes
Python's launch overhead). Everything the host changes between steps (link switches, mount
targets, inverse masses) lives in arrays, so the graph stays valid.
"""

from __future__ import annotations

import hashlib

import numpy as np
import warp as wp

from . import kernels as K
from .model import WorldsModel
from .step import FACE_CHUNK, Topology, step_worlds

__all__ = ["Engine", "elastic_energy_and_gradient"]


# A container's distance grid, made once per process for each mesh, section, grid and device.
_GRIDS: dict[str, np.ndarray] = {}


def _vec(a, dtype, device):
    return wp.array(np.ascontiguousarray(a), dtype=dtype, device=device)


class Engine:
    """State and launches of the solver. Host-facing arrays are NumPy, float64 on the way out."""

    def __init__(self, model: WorldsModel, settings: dict):
        self.model = m = model
        self.settings = settings
        self.device = wp.get_device(settings["device"])
        d = self.device
        self.dt = float(settings["dt"])
        self.substeps = int(settings["substeps"])
        self.iterations = int(settings["iterations"])
        self.h = self.dt / self.substeps
        self.precision = str(settings.get("precision", "float64"))
        if self.precision == "float64":
            self.real, self.vec, f = wp.float64, wp.vec3d, np.float64
        else:
            self.real, self.vec, f = wp.float32, wp.vec3, np.float32
        self.np_real = f
        R, V = self.real, self.vec

        self.x = _vec(m.x0.astype(f, copy=False), V, d)
        self._x_host = None  # positions() cache, dropped whenever x changes
        self.v = wp.zeros_like(self.x)
        self.x_prev = wp.clone(self.x)
        self.target = wp.clone(self.x)
        self.target_prev = wp.clone(self.x)
        # Host copies of the targets: only the host writes ``target``, and every step ends with
        # target_prev = target on the device (``_prev_is_target``), so neither is read back.
        self.target_host = m.x0.astype(f)
        self._target_prev_host = self.target_host.copy()
        self._prev_is_target = True
        self.inv_mass_host = m.inv_mass.astype(f)
        self.inv_mass = _vec(self.inv_mass_host, R, d)
        self.particle_world = _vec(m.particle_world, int, d)
        self.gravity = _vec(m.gravity.astype(f, copy=False), V, d)
        # The paper's c is the sheet's (air drag on a 1.4 g plate); balls get none.
        damping_of = m.mass_damping_per_s[m.particle_world]
        damping_of[m.ball_particle] = 0.0
        self.mass_damping = _vec(damping_of.astype(f, copy=False), R, d)
        self.contact_radius = _vec(m.contact_radius.astype(f, copy=False), R, d)
        self.particle_friction = _vec(m.particle_friction.astype(f, copy=False), R, d)

        self.damped = any(bool((t.values[2] > 0).any()) for t in (m.edge_templates, m.hinge_templates))
        self.links = _vec(m.links, wp.vec2i, d)
        self.link_active_host = np.zeros(len(m.links), np.int32)
        self.link_active = _vec(self.link_active_host, int, d)
        self.link_gap = wp.zeros(len(m.links), dtype=R, device=d)
        self.stage = np.zeros(m.n_worlds, np.int64)

        self.n_balls = len(m.ball_particle)
        self.use_friction = int(any(e.friction for e in m.effects))
        self.use_table = any(e.table for e in m.effects)
        self.use_ball_sheet = self.n_balls > 0 and int(np.sum(m.face_count)) > 0  # faces balls meet
        self.use_ball_ball = self.n_balls > 0 and any(e.particle_contact for e in m.effects)
        self.table_height = float(settings.get("table_height", 0.0))
        self.use_self = len(m.self_particles) > 0  # sheet self-collision in some world
        if self.n_balls or self.use_self:
            self.half_thickness = _vec(m.sheet_half_thickness.astype(f, copy=False), R, d)
            self.faces = _vec(m.faces.reshape(-1, 3), wp.vec3i, d)
            self.face_start = _vec(m.face_start, int, d)
            self.face_count = _vec(m.face_count, int, d)
            self.face_reach = _vec(m.face_reach.astype(f, copy=False), R, d)
        if self.use_self:
            self.self_particles = _vec(m.self_particles, int, d)
            self.self_face_count = _vec(m.self_face_count, int, d)
            self.partner_start = _vec(m.partner_start, int, d)
            self.partners = _vec(m.partners if len(m.partners) else np.zeros(1, np.int32), int, d)
        if self.use_ball_sheet or self.use_ball_ball or self.use_self:
            self.delta = wp.zeros_like(self.x)
            self.count = wp.zeros(len(m.x0), dtype=R, device=d)
        if self.n_balls:
            self.ball_particle = _vec(m.ball_particle, int, d)
            self.ball_world = _vec(m.ball_world, int, d)
            self.ball_radius = _vec(m.ball_radius.astype(f, copy=False), R, d)
            self.ball_friction = _vec(m.ball_friction.astype(f, copy=False), R, d)
            self.penetration = wp.zeros(self.n_balls, dtype=R, device=d)
        if self.use_ball_ball:
            # each ball's neighbours, listed at the start of every step, with room for a step's travel
            # at ``ball_speed_bound`` m/s on both balls, and again where a ball went farther
            self.neighbour_capacity = max(1, int(np.max(m.n_balls)) - 1)  # every other ball of the biggest world
            self.neighbours = wp.zeros(self.n_balls * self.neighbour_capacity, dtype=int, device=d)
            self.neighbour_count = wp.zeros(self.n_balls, dtype=int, device=d)
            # each ball may move this far from where its list was made (made again past it)
            self.neighbour_slack = float(settings["ball_speed_bound"]) * self.dt
            self.neighbour_reach = 2.0 * float(m.ball_radius.max()) + 2.0 * self.neighbour_slack
            self.neighbour_origin = wp.zeros(self.n_balls, dtype=V, device=d)
            self.neighbour_stale = wp.zeros(m.n_worlds, dtype=int, device=d)
        else:
            self.neighbour_capacity, self.neighbour_reach, self.neighbour_slack = 1, 0.0, 0.0
        self._build_containers()
        self._build_topology()
        self.keep_spin = int(bool(settings.get("conserve_angular_momentum", True)))
        self.graph = None
        self._want_graph = bool(settings["graph"])
        self.graph_used = False
        self._register_overloads()

    def _build_topology(self) -> None:
        """The one-launch step's templates, world ranges and per-world multipliers."""
        m, d, f, R = self.model, self.device, self.np_real, self.real
        W = m.n_worlds
        # A CUDA block per world; on the CPU one thread (a CPU launch runs threads in turn).
        self.block = 1 if d.is_cpu else int(self.settings.get("threads_per_world", 64))
        e, hg = m.edge_templates.cast(f), m.hinge_templates.cast(f)
        top = Topology()
        top.edges = _vec(e.elements.reshape(-1, 2), wp.vec2i, d)
        top.edge_colour_start = _vec(e.colour_start, int, d)
        top.n_edge_colours = e.n_colours
        top.edges_per_world = e.per_world
        top.hinges = _vec(hg.elements.reshape(-1, 4), wp.vec4i, d)
        top.hinge_colour_start = _vec(hg.colour_start, int, d)
        top.n_hinge_colours = hg.n_colours
        top.hinges_per_world = hg.per_world
        top.world_edge_template = _vec(e.world_template, int, d)
        top.world_hinge_template = _vec(hg.world_template, int, d)
        top.world_particle_start = _vec(m.particle_start.astype(np.int32), int, d)
        top.world_particle_count = _vec((m.n_sheet + m.n_balls).astype(np.int32), int, d)
        links_per_world = np.bincount(m.link_world, minlength=W) if len(m.links) else np.zeros(W, np.int64)
        top.world_link_start = _vec(np.concatenate([[0], np.cumsum(links_per_world)]).astype(np.int32), int, d)
        self_per_world = np.where(m.self_face_count > 0, m.n_sheet, 0)
        top.world_self_start = _vec(np.concatenate([[0], np.cumsum(self_per_world)]).astype(np.int32), int, d)
        # The ball-sheet broad phase: per world, its contact faces in chunks of FACE_CHUNK, each
        # chunk's bound recomputed on the current positions before every ball-sheet pass.
        chunks = (m.face_count + FACE_CHUNK - 1) // FACE_CHUNK if self.use_ball_sheet else np.zeros(W, np.int64)
        top.world_chunk_start = _vec(np.concatenate([[0], np.cumsum(chunks)]).astype(np.int32), int, d)
        self.chunk_centre = wp.zeros(max(1, int(chunks.sum())), dtype=self.vec, device=d)
        self.chunk_reach = wp.zeros(max(1, int(chunks.sum())), dtype=R, device=d)
        self.topology = top
        self.t_edge = [_vec(v, R, d) for v in e.values]  # rest, stiffness, damping
        self.t_hinge = [_vec(v, R, d) for v in hg.values]
        self.w_edge_lambda = wp.zeros(max(1, W * e.per_world), dtype=R, device=d)
        self.w_hinge_lambda = wp.zeros(max(1, W * hg.per_world), dtype=R, device=d)
        self.world_ball_start = _vec(np.concatenate([[0], np.cumsum(m.n_balls)[:-1]]).astype(np.int32), int, d)
        self.world_ball_count = _vec(np.asarray(m.n_balls, np.int32), int, d)
        # Arrays of features no world has: empty stand-ins (no loop reaches them).
        for name, dtype in (("delta", self.vec), ("count", R), ("ball_particle", int), ("ball_world", int),
                            ("neighbours", int), ("neighbour_count", int), ("neighbour_origin", self.vec),
                            ("neighbour_stale", int),
                            ("ball_radius", R), ("ball_friction", R), ("faces", wp.vec3i), ("face_start", int),
                            ("face_count", int), ("face_reach", R), ("half_thickness", R), ("self_particles", int),
                            ("self_face_count", int), ("partner_start", int), ("partners", int)):
            if not hasattr(self, name):
                setattr(self, name, wp.zeros(0, dtype=dtype, device=d))

    def _launch_one_step(self) -> None:
        R = self.real
        m = self.model
        features = wp.vec4i(int(self.use_ball_sheet), int(self.use_ball_ball), int(self.use_self),
                            int(self.use_container))
        inputs = [self.topology, *self.t_edge, self.w_edge_lambda, *self.t_hinge, self.w_hinge_lambda,
                  self.x, self.x_prev, self.v, self.target, self.target_prev, self.inv_mass, self.particle_world,
                  self.gravity, self.mass_damping, self.links, self.link_gap, self.link_active,
                  self.ball_particle, self.ball_radius, self.ball_world, self.ball_friction, self.world_ball_start,
                  self.world_ball_count, self.neighbours, self.neighbour_count, self.neighbour_capacity,
                  R(self.neighbour_reach), self.neighbour_origin, R(self.neighbour_slack), self.neighbour_stale,
                  self.faces, self.face_start, self.face_count, self.face_reach,
                  self.half_thickness, self.chunk_centre, self.chunk_reach, self.self_particles, self.self_face_count,
                  self.partner_start, self.partners,
                  self.contact_radius, self.particle_friction, self.world_mesh, self.container_grid,
                  self.container_query_m, R(self.table_height), self.delta, self.count, features, int(self.use_table), self.use_friction,
                  self.keep_spin, int(self.damped), R(self.h), self.substeps, self.iterations,
                  R(self.settings["link_close_speed"]), R(1e-6 if self.precision == "float64" else 1e-3),
                  self.block]
        kernel = step_worlds
        if self._registering:
            wp.overload(kernel, kernel.infer_argument_types(inputs))
        else:
            wp.launch(kernel, m.n_worlds * self.block, inputs, device=self.device, block_dim=self.block)

    def _build_containers(self) -> None:
        """One ``wp.Mesh`` per distinct container; each world points at its own (0: none)."""
        m, d = self.model, self.device
        self.use_container = any(c is not None for c in m.containers)
        names = [name for name in dict.fromkeys(m.containers) if name is not None]  # in the worlds' order
        self.container_meshes: dict[str, wp.Mesh] = {}
        for name in names:
            tm = m.container_meshes[name]
            self.container_meshes[name] = wp.Mesh(
                points=wp.array(np.asarray(tm.vertices, np.float32), dtype=wp.vec3, device=d),
                indices=wp.array(np.asarray(tm.faces, np.int32).ravel(), dtype=int, device=d),
            )
        of_name = {name: i for i, name in enumerate(names)}
        which = np.array([of_name.get(name, -1) for name in m.containers], np.int64)  # -1: none
        ids = np.array([self.container_meshes[name].id for name in names] + [0], np.uint64)[which]
        self.world_mesh = wp.array(ids, dtype=wp.uint64, device=d)
        # Queries reach a little beyond the largest particle: deeper is never a contact.
        self.container_query_m = float(m.contact_radius.max()) + 0.01 if len(m.contact_radius) else 0.01
        self._build_distance_grids(names, which)

    GRID_CELL_M = 0.004  # distance-grid cell: a particle more than ~3.5 mm clear of the wall skips the query
    GRID_MARGIN_M = 0.02  # the grid reaches this far beyond the container's box

    def _build_distance_grids(self, names: list[str], which: np.ndarray) -> None:
        """Per container, the wall's signed distance on a grid (``K.DistanceGrid``): the contact
        query runs only for particles the grid cannot put clear of the wall (setting
        ``container_cull``; the results are the same either way). ``names``: the distinct
        containers, ``which``: each world's (index into names, -1: none)."""
        m, d = self.model, self.device
        cull = bool(self.settings.get("container_cull", True))
        # The section of a container that is a solid of revolution (setting ``container_query``:
        # "section", the default, or "mesh" to query the triangle mesh everywhere)
        sections = self._container_sections()
        n = len(names)
        origin = np.zeros((n + 1, 3), np.float32)  # per container, and a last row for worlds without one
        dims = np.zeros((n + 1, 3), np.int32)
        start = np.zeros(n + 1, np.int32)
        sec_start = np.zeros(n + 1, np.int32)
        sec_count = np.zeros(n + 1, np.int32)
        sec_points, sec_offset, values, offset = [], 0, [], 0
        for i, name in enumerate(names):
            sec = sections.get(name)
            if sec is not None:
                sec_start[i], sec_count[i] = sec_offset, len(sec)
                sec_points.append(sec)
                sec_offset += len(sec)
            if not cull:
                continue
            lo = np.asarray(m.container_meshes[name].bounds[0]) - self.GRID_MARGIN_M
            hi = np.asarray(m.container_meshes[name].bounds[1]) + self.GRID_MARGIN_M
            cells = np.ceil((hi - lo) / self.GRID_CELL_M).astype(np.int32)
            tm = m.container_meshes[name]
            key = hashlib.sha1(b"|".join(np.ascontiguousarray(a).tobytes() for a in (
                np.asarray(tm.vertices, np.float32), np.asarray(tm.faces, np.int32),
                np.zeros(0) if sec is None else sec, lo, cells, self.GRID_CELL_M))).hexdigest() + f"|{d}"
            if key not in _GRIDS:
                out = wp.zeros(int(np.prod(cells)), dtype=float, device=d)
                sec_arr = wp.array(sec if sec is not None else np.zeros((1, 2), np.float32), dtype=wp.vec2, device=d)
                wp.launch(K.container_distance_grid, int(np.prod(cells)),
                          [self.container_meshes[name].id, sec_arr, 0 if sec is None else len(sec), wp.vec3(*lo),
                           wp.vec3i(*cells), self.GRID_CELL_M, 1.0, out], device=d)
                if len(_GRIDS) >= 64:
                    _GRIDS.clear()
                _GRIDS[key] = out.numpy().copy()
            origin[i], dims[i], start[i] = lo, cells, offset
            values.append(_GRIDS[key])
            offset += int(np.prod(cells))
        g = K.DistanceGrid()
        g.origin = wp.array(origin[which], dtype=wp.vec3, device=d)
        g.dims = wp.array(dims[which], dtype=wp.vec3i, device=d)
        g.start = wp.array(start[which], dtype=int, device=d)
        g.values = wp.array(np.concatenate(values) if values else np.zeros(1, np.float32), dtype=float, device=d)
        g.cell = self.GRID_CELL_M
        g.margin = self.GRID_MARGIN_M
        g.section_start = wp.array(sec_start[which], dtype=int, device=d)
        g.section_count = wp.array(sec_count[which], dtype=int, device=d)
        g.section_points = wp.array(np.concatenate(sec_points) if sec_points else np.zeros((1, 2), np.float32),
                                    dtype=wp.vec2, device=d)
        self.container_grid = g

    def _container_sections(self) -> dict:
        """Container name -> its (radius, z) cross-section, float32, where the container is a solid
        of revolution (``Container.section``) and the setting ``container_query`` is "section";
        else None (its mesh is queried). The mesh is the section revolved through 256 chords: the
        section's distances differ from the mesh's by at most the chords' sagitta."""
        if str(self.settings.get("container_query", "section")) != "section":
            return {}
        return {name: None if sec is None else np.asarray(sec, np.float32)
                for name, sec in self.model.container_sections.items()}

    # ---- stepping ----------------------------------------------------------------------------
    _registering = False

    def _launch(self, kernel, dim: int, inputs: list) -> None:
        if not self._registering:
            wp.launch(kernel, dim, inputs, device=self.device)
        elif kernel.is_generic:
            wp.overload(kernel, kernel.infer_argument_types(inputs))

    def _register_overloads(self) -> None:
        """Instantiate every kernel this solver launches, with its argument types, before the
        first launch. The kernels are generic over the precision, and an overload added after
        its module was loaded changes the module's hash: Warp then compiles the whole module
        again. Registered up front, a solver's first step compiles the module once per device,
        and a cached build serves every later solver of the same features. The passes below
        launch nothing."""
        self._registering = True
        try:
            self._launch_one_step()
            self.container_penetration()
            self.ball_penetration()
        finally:
            self._registering = False

    def step(self, n: int) -> None:
        self._x_host = None
        self._prev_is_target = True
        for _ in range(int(n)):
            if self.graph is None and self._want_graph:
                self._capture()
            if self.graph is not None:
                wp.capture_launch(self.graph)
            else:
                self._launch_one_step()

    def _capture(self) -> None:
        """Record one step's launches as a graph (nothing runs: ``step`` replays it).

        Only the modules the step launches are loaded before the capture (a capture cannot load
        one), at the block it launches with: forcing every module loaded (``ScopedCapture``'s
        ``force_module_load``) would build modules this solver never launches, with whatever
        overloads they have so far, and those builds match neither a later load nor a kernel
        cache made where nothing captures (the CPU)."""
        try:
            wp.load_module(step_worlds.module, device=self.device, block_dim=self.block)
            with wp.ScopedCapture(device=self.device, force_module_load=False) as capture:
                self._launch_one_step()
        except Exception as err:  # capture is an optimisation: fall back to plain launches
            self._want_graph = False
            self.capture_error = f"{type(err).__name__}: {err}"
            return
        self.graph = capture.graph
        self.graph_used = True

    # ---- host access ----------------------------------------------------------------------
    def positions(self, index: slice | np.ndarray | int | None = None) -> np.ndarray:
        """All positions, or those at ``index`` (a float64 copy); read from the device once per
        step, however often asked (a world's view copies only its own rows)."""
        if self._x_host is None:
            self._x_host = self.x.numpy().astype(np.float64)
        return (self._x_host if index is None else self._x_host[index]).copy()

    def velocities(self) -> np.ndarray:
        return self.v.numpy().astype(np.float64)

    def set_targets(self, index: np.ndarray, world_positions: np.ndarray, jump: bool = False) -> None:
        """Kinematic targets of particles ``index``; reached at the end of the next step."""
        if jump:
            tp = self.target_prev_host
            tp[index] = world_positions
            self.target_prev.assign(tp)
        self.target_host[index] = world_positions
        self.target.assign(self.target_host)

    @property
    def target_prev_host(self) -> np.ndarray:
        """The device's target_prev, kept on the host (a step makes it the target)."""
        if self._prev_is_target:
            self._target_prev_host = self.target_host.copy()
            self._prev_is_target = False
        return self._target_prev_host

    def set_inverse_mass(self, index: np.ndarray, values: np.ndarray) -> None:
        self.inv_mass_host[index] = values
        self.inv_mass.assign(self.inv_mass_host)

    def set_stages(self, stages: np.ndarray) -> None:
        """Per world: the links of ``stages[w]`` on (gap allowed: their current distance), others off."""
        m = self.model
        stages = np.asarray(stages, np.int64)
        active = (m.link_stage == stages[m.link_world]).astype(np.int32)
        newly = (active == 1) & (self.link_active_host == 0)
        gap = self.link_gap.numpy()
        if newly.any():
            x = self.x.numpy()
            pairs = m.links[newly]
            gap[newly] = np.linalg.norm(x[pairs[:, 1]] - x[pairs[:, 0]], axis=1)
        gap[active == 0] = 0.0
        self.link_active_host = active
        self.link_active.assign(active)
        self.link_gap.assign(gap)
        self.stage = stages.copy()

    STATE_KEYS = ("x", "v", "target", "target_prev", "inv_mass", "link_active", "link_gap", "stage")

    def get_state(self) -> dict[str, np.ndarray]:
        """Everything the next substep reads (copies, in the engine's own precision).

        Constraint multipliers, contact accumulators and the balls' neighbour lists are rebuilt at
        every substep or step, so they are not state."""
        return {
            "x": self.x.numpy().copy(), "v": self.v.numpy().copy(), "target": self.target_host.copy(),
            "target_prev": self.target_prev_host.copy(), "inv_mass": self.inv_mass_host.copy(),
            "link_active": self.link_active_host.copy(), "link_gap": self.link_gap.numpy().copy(),
            "stage": self.stage.copy(),
        }

    def set_state(self, state: dict) -> None:
        """Restore a ``get_state`` snapshot in place (the captured graph stays valid)."""
        missing = [k for k in self.STATE_KEYS if k not in state]
        if missing:
            raise ValueError(f"warp state lacks '{missing[0]}'; a snapshot has {', '.join(self.STATE_KEYS)}")
        if np.shape(state["x"]) != (len(self.model.x0), 3):
            raise ValueError(f"warp state has {np.shape(state['x'])[0]} particles; this model has {len(self.model.x0)}")
        f = self.np_real
        self._x_host = None
        for key in ("x", "v", "target", "target_prev"):
            getattr(self, key).assign(np.asarray(state[key], f))
        self.target_host = np.asarray(state["target"], f).copy()
        self._target_prev_host = np.asarray(state["target_prev"], f).copy()
        self._prev_is_target = False
        self.inv_mass_host = np.asarray(state["inv_mass"], f).copy()
        self.inv_mass.assign(self.inv_mass_host)
        self.link_active_host = np.asarray(state["link_active"], np.int32).copy()
        self.link_active.assign(self.link_active_host)
        self.link_gap.assign(np.asarray(state["link_gap"], f))
        self.stage = np.asarray(state["stage"], np.int64).copy()

    def load_worlds(self, groups: list[tuple]) -> None:
        """Put one-world snapshots (``get_state``'s) into some worlds; the others keep theirs. A
        group is (particles (G, N), links (G, L), worlds (G,), snapshot): G worlds given one."""
        f = self.np_real
        x, v, gap = self.x.numpy().copy(), self.v.numpy().copy(), self.link_gap.numpy().copy()
        target_prev = self.target_prev_host
        for part, links, worlds, one in groups:
            for host, key in ((x, "x"), (v, "v"), (self.target_host, "target"), (target_prev, "target_prev"),
                              (self.inv_mass_host, "inv_mass")):
                host[part] = np.asarray(one[key], f)
            self.link_active_host[links] = one["link_active"]
            gap[links] = one["link_gap"]
            self.stage[worlds] = one["stage"][0]
        self._x_host = None
        for device, host in ((self.x, x), (self.v, v), (self.target, self.target_host), (self.target_prev, target_prev),
                             (self.inv_mass, self.inv_mass_host), (self.link_active, self.link_active_host),
                             (self.link_gap, gap)):
            device.assign(host)

    def container_penetration(self) -> np.ndarray:
        """(P,) overlap of every particle with its world's container, m (0 without one)."""
        if not self.use_container:
            return np.zeros(len(self.model.x0))
        out = wp.zeros(len(self.model.x0), dtype=self.real, device=self.device)
        self._launch(K.container_penetration, len(self.model.x0),
                     [self.x, self.particle_world, self.contact_radius, self.world_mesh, self.container_grid,
                      self.container_query_m, out])
        return out.numpy().astype(np.float64)

    def ball_penetration(self) -> np.ndarray:
        """(B,) deepest ball-sheet overlap per ball, m."""
        if not self.use_ball_sheet:
            return np.zeros(self.n_balls)
        self._launch(K.ball_penetration, self.n_balls,
                     [self.x, self.ball_particle, self.ball_radius, self.ball_world, self.faces, self.face_start,
                      self.face_count, self.half_thickness, self.penetration])
        return self.penetration.numpy().astype(np.float64)


def elastic_energy_and_gradient(x: np.ndarray, params, dtype=np.float64, device: str = "cpu") -> tuple[float, np.ndarray]:
    """The solver's own sheet energy (J) and gradient dE/dx (N) at positions ``x`` (N, 3).

    Runs the solver's element functions (the same code as the XPBD constraints) in ``dtype``
    (float64 or float32) on ``device``. Compare with ``reference_energy_and_gradient``.
    """
    vec, scalar = (wp.vec3d, wp.float64) if dtype == np.float64 else (wp.vec3, wp.float32)
    xa = wp.array(np.asarray(x, dtype), dtype=vec, device=device)
    energy = wp.zeros(1, dtype=scalar, device=device)
    grad = wp.zeros(len(x), dtype=vec, device=device)
    wp.launch(K.stretch_energy_and_gradient, len(params.edges),
              [xa, wp.array(params.edges.astype(np.int32), dtype=wp.vec2i, device=device),
               wp.array(params.rest_length.astype(dtype), dtype=scalar, device=device),
               wp.array(params.k_stretch.astype(dtype), dtype=scalar, device=device), energy, grad],
              device=device)
    wp.launch(K.bending_energy_and_gradient, len(params.hinges),
              [xa, wp.array(params.hinges.astype(np.int32), dtype=wp.vec4i, device=device),
               wp.array(params.rest_angle.astype(dtype), dtype=scalar, device=device),
               wp.array(params.k_bend.astype(dtype), dtype=scalar, device=device), energy, grad],
              device=device)
    return float(energy.numpy()[0]), grad.numpy().astype(np.float64)
