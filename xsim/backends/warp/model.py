"""Host-side assembly: W scenes -> flat NumPy arrays over all worlds, constraints coloured.

Layout: world w owns particles ``particle_start[w] : particle_start[w] + n_sheet[w] + n_balls[w]``,
its sheet vertices first (mesh order), then its balls. Edges, hinges, links and faces hold global
particle indices. Edges and hinges are sorted by colour, then world: colour c of edges is the
slice ``edge_colour_start[c] : edge_colour_start[c + 1]``, one kernel launch on a card, no two
of its constraints sharing a dynamic vertex in any world.

Nothing here imports warp: the arrays are plain NumPy so they can be checked in tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np

from ...hand_models import Hand
from ...scene import Scene
from ...placement import ball_starts

__all__ = ["WorldsModel", "RigidHand", "Templates", "assemble", "constraint_templates", "greedy_colouring",
           "hand_key"]

def greedy_colouring(elements: np.ndarray, n_vertices: int, fixed: np.ndarray) -> np.ndarray:
    """Colour each element (row of vertex indices) so no two of a colour share a non-fixed vertex.

    Fixed (kinematic) vertices are never written by a constraint, so sharing them is harmless:
    leaving the apex out keeps its fan of 72 edges from needing 72 colours.
    """
    is_fixed = np.zeros(n_vertices, bool)
    is_fixed[np.asarray(fixed, int)] = True
    used: list[set[int]] = [set() for _ in range(n_vertices)]
    colours = np.empty(len(elements), dtype=np.int64)
    for k, element in enumerate(np.asarray(elements)):
        verts = [int(v) for v in element if not is_fixed[v]]
        taken = set().union(*(used[v] for v in verts)) if verts else set()
        c = 0
        while c in taken:
            c += 1
        colours[k] = c
        for v in verts:
            used[v].add(c)
    return colours


def hand_key(scene: Scene) -> str:
    """Scenes with equal keys have equal hand models (model, mesh, material, roll)."""
    h = scene.hand
    return f"{h.model}|{h.sheet.model_dump_json()}|{h.material.model_dump_json()}|{h.roll_deg!r}"


class RigidHand:
    """A rigid hand (the spoon of ``xsim.hand_models.spoon``) in the shape ``assemble`` reads from
    a sheet ``Hand``: the mid-surface mesh as particles that the hand holds, every one of them
    (vertex 0, the bowl's lowest point, is the apex; the rest are the grip, held at their
    hand-frame places), with no springs, hinges or roll links. The particles meet the balls as
    the sheet's do (faces, half the thickness as their radius)."""

    def __init__(self, spoon):
        x = np.asarray(spoon.vertices, float)
        if not np.allclose(x[0], 0.0):
            raise ValueError("a rigid hand's vertex 0 must be its origin (the apex)")
        n = len(x)
        self.spoon = spoon
        self.mesh = SimpleNamespace(n_vertices=n, apex=0, faces=np.asarray(spoon.faces, np.int64),
                                    thickness=float(spoon.thickness))
        self.params = SimpleNamespace(mass=np.ones(n), edges=np.zeros((0, 2), np.int64),
                                      hinges=np.zeros((0, 4), np.int64))
        self.mount = SimpleNamespace(grip=np.arange(1, n))
        self.schedule = SimpleNamespace(stages=[], steps=0)
        self.grip_local = x[1:]  # hand frame

    def start_positions(self, precone_slope: float = 0.0) -> np.ndarray:
        return np.asarray(self.spoon.vertices, float)


@dataclass
class WorldsModel:
    """Everything the solver needs, flat over W worlds (SI units, world frame)."""

    n_worlds: int
    hands: list[Hand]
    particle_start: np.ndarray  # (W,)
    n_sheet: np.ndarray  # (W,)
    n_balls: np.ndarray  # (W,)
    x0: np.ndarray  # (P, 3)
    inv_mass: np.ndarray  # (P,) with the apex (and held balls) at 0
    free_inv_mass: np.ndarray  # (P,) inverse masses when nothing is held
    particle_world: np.ndarray  # (P,)
    contact_radius: np.ndarray  # (P,) half thickness for sheet vertices, radius for balls
    particle_friction: np.ndarray  # (P,)
    gravity: np.ndarray  # (W, 3)
    mass_damping_per_s: np.ndarray  # (W,)
    edges: np.ndarray  # (E, 2) sorted by colour
    edge_rest: np.ndarray
    edge_k: np.ndarray
    edge_damping_s: np.ndarray
    edge_colour_start: np.ndarray  # (C_e + 1,)
    hinges: np.ndarray  # (H, 4) sorted by colour
    hinge_rest: np.ndarray
    hinge_k: np.ndarray
    hinge_damping_s: np.ndarray
    hinge_colour_start: np.ndarray  # (C_h + 1,)
    links: np.ndarray  # (L, 2) every stage of every world
    link_stage: np.ndarray  # (L,) 1-based stage
    link_world: np.ndarray  # (L,)
    faces: np.ndarray  # (F, 3)
    face_start: np.ndarray  # (W,)
    face_count: np.ndarray  # (W,)
    face_reach: np.ndarray  # (F,) longest distance from a face's first vertex to its others
    self_face_count: np.ndarray  # (W,) faces of the world's sheet its own vertices meet (0: no self-collision)
    self_particles: np.ndarray  # (S,) sheet vertices of the worlds with sheet self-collision
    partner_start: np.ndarray  # (P + 1,) CSR into ``partners``: a vertex's roll-link partners
    partners: np.ndarray  # (2 L,) their faces are not pushed off (a link joins the two)
    sheet_half_thickness: np.ndarray  # (W,)
    ball_particle: np.ndarray  # (B,)
    ball_world: np.ndarray  # (B,)
    ball_radius: np.ndarray  # (B,)
    ball_friction: np.ndarray  # (B,)
    hand_R: np.ndarray  # (W, 3, 3) hand -> world
    hand_p: np.ndarray  # (W, 3)
    effects: list = field(default_factory=list)
    containers: list = field(default_factory=list)  # (W,) container name or None per world
    container_meshes: dict = field(default_factory=dict)  # name -> closed trimesh, world frame
    # name -> (K, 2) (radius, z) cross-section of a solid of revolution (``Container.section``), or None
    container_sections: dict = field(default_factory=dict)

    def sheet_slice(self, w: int) -> slice:
        s = int(self.particle_start[w])
        return slice(s, s + int(self.n_sheet[w]))

    def ball_slice(self, w: int) -> slice:
        s = int(self.particle_start[w]) + int(self.n_sheet[w])
        return slice(s, s + int(self.n_balls[w]))


def _sorted_by_colour(colour: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Permutation sorting by (colour, world) and the colour start offsets."""
    order = np.lexsort((world, colour))
    n_colours = int(colour.max()) + 1 if len(colour) else 0
    starts = np.searchsorted(colour[order], np.arange(n_colours + 1))
    return order, starts.astype(np.int64)


def assemble(scenes: list[Scene]) -> WorldsModel:
    """Flatten ``scenes`` (one per world) into a ``WorldsModel``; equal hands are built once."""
    hands: dict[str, Hand] = {}
    topo_colours: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    per_world = []
    start = 0
    for w, scene in enumerate(scenes):
        key = hand_key(scene)
        if key not in hands:
            hands[key] = scene.hand_model() if scene.hand.model == "sheet" else RigidHand(scene.spoon_model())
        hand = hands[key]
        topo = f"{scene.hand.model}|{scene.hand.sheet.model_dump_json()}"
        if topo not in topo_colours:
            fixed = np.array([hand.mesh.apex])
            prm = hand.params
            topo_colours[topo] = (
                greedy_colouring(prm.edges, hand.mesh.n_vertices, fixed),
                greedy_colouring(prm.hinges, hand.mesh.n_vertices, fixed),
            )
        R = scene.hand_rotation()
        p = np.asarray(scene.hand.position, float)
        balls = ball_starts(scene, hand, R, p) if scene.effects.particles else np.zeros((0, 3))
        per_world.append((scene, hand, topo_colours[topo], R, p, balls, start))
        start += hand.mesh.n_vertices + len(balls)

    W = len(scenes)
    cat = np.concatenate
    ps = np.array([pw[6] for pw in per_world], dtype=np.int64)
    n_sheet = np.array([pw[1].mesh.n_vertices for pw in per_world], dtype=np.int64)
    n_balls = np.array([len(pw[5]) for pw in per_world], dtype=np.int64)

    x0, inv_m, free_inv_m, pw_world, radius, fric = [], [], [], [], [], []
    e_idx, e_rest, e_k, e_damp, e_col, e_world = [], [], [], [], [], []
    h_idx, h_rest, h_k, h_damp, h_col, h_world = [], [], [], [], [], []
    links, link_stage, link_world = [], [], []
    faces, face_start, face_count, self_face_count, self_particles = [], [], [], [], []
    b_part, b_world, b_radius, b_fric = [], [], [], []
    gravity, mass_damp, half_t, Rs, pos = [], [], [], [], []
    n_faces = 0
    for w, (scene, hand, (ecol, hcol), R, p, balls, off) in enumerate(per_world):
        eff = scene.effects
        prm = hand.params
        mesh = hand.mesh
        n = mesh.n_vertices
        damping_s = prm.damping_s if eff.sheet_damping else 0.0
        sheet_x = hand.start_positions(scene.hand.precone_slope) @ R.T + p
        rigid = isinstance(hand, RigidHand)
        im = np.zeros(n) if rigid else 1.0 / prm.mass  # a rigid hand is held everywhere
        im[mesh.apex] = 0.0  # the apex is always held by the hand
        ball_mass = scene.balls.mass if scene.balls is not None else 1.0
        x0 += [sheet_x, balls]
        inv_m += [im, np.zeros(len(balls))]  # balls are held until released
        free_inv_m += [im.copy() if rigid else 1.0 / prm.mass, np.full(len(balls), 1.0 / ball_mass)]
        pw_world.append(np.full(n + len(balls), w))
        radius += [np.full(n, mesh.thickness / 2),
                   np.full(len(balls), scene.balls.diameter / 2 if len(balls) else 0.0)]
        fric.append(np.full(n + len(balls), scene.friction_coefficient()))
        if eff.sheet_stretch:
            e_idx.append(prm.edges + off)
            e_rest.append(prm.rest_length)
            e_k.append(prm.k_stretch)
            e_damp.append(np.full(len(prm.edges), damping_s))
            e_col.append(ecol)
            e_world.append(np.full(len(prm.edges), w))
        if eff.sheet_bending:
            h_idx.append(prm.hinges + off)
            h_rest.append(prm.rest_angle)
            h_k.append(prm.k_bend)
            h_damp.append(np.full(len(prm.hinges), damping_s))
            h_col.append(hcol)
            h_world.append(np.full(len(prm.hinges), w))
        if eff.roll_links:
            for k, pairs in enumerate(hand.schedule.stages, start=1):
                links.append(pairs + off)
                link_stage.append(np.full(len(pairs), k))
                link_world.append(np.full(len(pairs), w))
        face_start.append(n_faces)
        face_count.append(len(mesh.faces) if eff.particle_sheet_contact else 0)
        self_face_count.append(len(mesh.faces) if eff.sheet_self_collision else 0)
        if eff.particle_sheet_contact or eff.sheet_self_collision:
            faces.append(mesh.faces + off)
            n_faces += len(mesh.faces)
        if eff.sheet_self_collision:
            self_particles.append(np.arange(off, off + mesh.n_vertices))
        if len(balls):
            b_part.append(np.arange(off + n, off + n + len(balls)))
            b_world.append(np.full(len(balls), w))
            b_radius.append(np.full(len(balls), scene.balls.diameter / 2))
            b_fric.append(np.full(len(balls), scene.friction_coefficient()))
        gravity.append(scene.gravity())
        mass_damp.append(prm.mass_damping_per_s if eff.sheet_damping else 0.0)
        half_t.append(mesh.thickness / 2)
        Rs.append(R)
        pos.append(p)

    def stack(parts, shape_tail, dtype):
        return cat(parts).astype(dtype) if parts else np.zeros((0, *shape_tail), dtype)

    edges = stack(e_idx, (2,), np.int32)
    e_colour = stack(e_col, (), np.int64)
    order, e_starts = _sorted_by_colour(e_colour, stack(e_world, (), np.int64))
    hinges = stack(h_idx, (4,), np.int32)
    h_colour = stack(h_col, (), np.int64)
    h_order, h_starts = _sorted_by_colour(h_colour, stack(h_world, (), np.int64))
    face_arr = stack(faces, (3,), np.int32)
    x0_arr = cat(x0)
    if len(face_arr):
        f0 = x0_arr[face_arr[:, 0]]
        reach = np.maximum(np.linalg.norm(x0_arr[face_arr[:, 1]] - f0, axis=1),
                           np.linalg.norm(x0_arr[face_arr[:, 2]] - f0, axis=1))
        # Room for the sheet to stretch a little before a face's reach is underestimated.
        reach = 1.1 * reach + 1e-3
    else:
        reach = np.zeros(0)
    link_arr = stack(links, (2,), np.int32)
    n_particles = len(x0_arr)
    # Roll-link partners, both ways, as CSR (a vertex may be linked at several stages).
    ends = np.concatenate([link_arr[:, 0], link_arr[:, 1]]) if len(link_arr) else np.zeros(0, np.int64)
    others = np.concatenate([link_arr[:, 1], link_arr[:, 0]]) if len(link_arr) else np.zeros(0, np.int64)
    by_end = np.argsort(ends, kind="stable")
    partner_start = np.searchsorted(ends[by_end], np.arange(n_particles + 1)).astype(np.int32)
    return WorldsModel(
        n_worlds=W,
        hands=[pw[1] for pw in per_world],
        particle_start=ps,
        n_sheet=n_sheet,
        n_balls=n_balls,
        x0=x0_arr,
        inv_mass=cat(inv_m),
        free_inv_mass=cat(free_inv_m),
        particle_world=cat(pw_world).astype(np.int32),
        contact_radius=cat(radius),
        particle_friction=cat(fric),
        gravity=np.asarray(gravity),
        mass_damping_per_s=np.asarray(mass_damp),
        edges=edges[order],
        edge_rest=stack(e_rest, (), float)[order],
        edge_k=stack(e_k, (), float)[order],
        edge_damping_s=stack(e_damp, (), float)[order],
        edge_colour_start=e_starts,
        hinges=hinges[h_order],
        hinge_rest=stack(h_rest, (), float)[h_order],
        hinge_k=stack(h_k, (), float)[h_order],
        hinge_damping_s=stack(h_damp, (), float)[h_order],
        hinge_colour_start=h_starts,
        links=link_arr,
        link_stage=stack(link_stage, (), np.int32),
        link_world=stack(link_world, (), np.int32),
        faces=face_arr,
        face_start=np.asarray(face_start, np.int32),
        face_count=np.asarray(face_count, np.int32),
        face_reach=reach,
        self_face_count=np.asarray(self_face_count, np.int32),
        self_particles=stack(self_particles, (), np.int32),
        partner_start=partner_start,
        partners=others[by_end].astype(np.int32),
        sheet_half_thickness=np.asarray(half_t),
        ball_particle=stack(b_part, (), np.int32),
        ball_world=stack(b_world, (), np.int32),
        ball_radius=stack(b_radius, (), float),
        ball_friction=stack(b_fric, (), float),
        hand_R=np.asarray(Rs),
        hand_p=np.asarray(pos),
        effects=[s.effects for s in scenes],
        containers=[s.container if s.effects.container_contact else None for s in scenes],
        container_meshes={name: sc.container_model().mesh() for name, sc in
                          {s.container: s for s in scenes if s.effects.container_contact}.items()},
        container_sections={name: _section(sc.container_model()) for name, sc in
                            {s.container: s for s in scenes if s.effects.container_contact}.items()},
    )


def _section(container) -> np.ndarray | None:
    """A container's cross-section where it is a solid of revolution (a user's mesh has none)."""
    section = getattr(container, "section", None)
    return None if section is None else section()


@dataclass
class Templates:
    """One constraint family (edges or hinges) as shared templates: worlds whose elements are
    equal up to their particle offset (same local indices, colours and values) share one."""

    elements: np.ndarray  # (T_total, k) local particle indices, template after template
    values: list  # arrays (T_total,) in the order given
    colour_start: np.ndarray  # (n_templates * (n_colours + 1),) global offsets into elements
    n_colours: int
    per_world: int  # elements of the largest template (the stride of per-world multipliers)
    world_template: np.ndarray  # (W,)


def constraint_templates(elements: np.ndarray, colour_start: np.ndarray, particle_world: np.ndarray,
                         particle_start: np.ndarray, *values: np.ndarray) -> Templates:
    """Templates of a colour-sorted constraint list (``assemble``'s edges or hinges). Within a
    template the elements keep the list's order restricted to the world (colour, then index)."""
    n_worlds = len(particle_start)
    n_colours = len(colour_start) - 1
    n = len(elements)
    colour = np.repeat(np.arange(n_colours), np.diff(colour_start))
    world = particle_world[elements[:, 0]] if n else np.zeros(0, np.int64)
    order = np.lexsort((np.arange(n), colour, world))
    bounds = np.concatenate([[0], np.cumsum(np.bincount(world, minlength=n_worlds))])
    index: dict[tuple, int] = {}
    world_template = np.zeros(n_worlds, np.int32)
    parts, locals_, starts = [], [], []  # per template: its rows of the list, local indices, colour offsets
    base = 0
    for w in range(n_worlds):
        rows = order[bounds[w]:bounds[w + 1]]
        local = (elements[rows] - particle_start[w]).astype(np.int32)
        col = colour[rows]
        key = (local.tobytes(), col.tobytes(), *(np.asarray(v)[rows].tobytes() for v in values))
        if key not in index:
            index[key] = len(parts)
            parts.append(rows)
            locals_.append(local)
            starts.append(base + np.searchsorted(col, np.arange(n_colours + 1)))
            base += len(rows)
        world_template[w] = index[key]
    rows = np.concatenate(parts) if parts else np.zeros(0, np.int64)
    return Templates(
        elements=np.concatenate(locals_) if locals_ else np.zeros((0, elements.shape[1]), np.int32),
        values=[np.asarray(v)[rows] for v in values],
        colour_start=(np.concatenate(starts) if starts else np.zeros(n_colours + 1)).astype(np.int32),
        n_colours=n_colours,
        per_world=max((len(r) for r in parts), default=0),
        world_template=world_template,
    )
