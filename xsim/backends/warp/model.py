"""Host-side assembly: W scenes -> flat NumPy arrays over all worlds, constraints coloured.

Layout: world w owns particles ``particle_start[w] : particle_start[w] + n_sheet[w] + n_balls[w]``,
its sheet vertices first (mesh order), then its balls. Edges, hinges, links and faces hold global
particle indices. Edges and hinges are sorted by colour, then world: colour c of edges is the
slice ``edge_colour_start[c] : edge_colour_start[c + 1]``, no two of its constraints sharing a
dynamic vertex in any world. The solver reads them as ``Templates`` (the worlds with equal springs
share one), from which those lists are made on first use.

Worlds of one hand, one set of effects and one kind of balls are one ``_Kind``, built once; a
batch's arrays are its kinds' tiled with each world's particle offset, the worlds' own start
places made once per distinct hand rotation, position and ball placement.

Nothing here imports warp: the arrays are plain NumPy so they can be checked in tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from types import SimpleNamespace

import numpy as np

from ...hand_models import Hand
from ...scene import Scene
from ...placement import ball_starts_many

__all__ = ["WorldsModel", "RigidHand", "Templates", "assemble", "greedy_colouring", "hand_key", "ranges"]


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
    edge_templates: "Templates"  # every world's springs as shared templates
    hinge_templates: "Templates"  # and its hinges
    effects: list = field(default_factory=list)
    containers: list = field(default_factory=list)  # (W,) container name or None per world
    container_meshes: dict = field(default_factory=dict)  # name -> closed trimesh, world frame
    # name -> (K, 2) (radius, z) cross-section of a solid of revolution (``Container.section``), or None
    container_sections: dict = field(default_factory=dict)

    # Every world's springs and hinges as one list, sorted by colour, then world (a world's own
    # in its template's order); global particle indices. Built from the templates on first use.
    @cached_property
    def _edge_list(self) -> tuple:
        return self.edge_templates.listed(self.particle_start)

    @cached_property
    def _hinge_list(self) -> tuple:
        return self.hinge_templates.listed(self.particle_start)

    edges = property(lambda self: self._edge_list[0])  # (E, 2)
    edge_rest = property(lambda self: self._edge_list[1])
    edge_k = property(lambda self: self._edge_list[2])
    edge_damping_s = property(lambda self: self._edge_list[3])
    edge_colour_start = property(lambda self: self._edge_list[4])  # (C_e + 1,)
    hinges = property(lambda self: self._hinge_list[0])  # (H, 4)
    hinge_rest = property(lambda self: self._hinge_list[1])
    hinge_k = property(lambda self: self._hinge_list[2])
    hinge_damping_s = property(lambda self: self._hinge_list[3])
    hinge_colour_start = property(lambda self: self._hinge_list[4])  # (C_h + 1,)

    def sheet_slice(self, w: int) -> slice:
        s = int(self.particle_start[w])
        return slice(s, s + int(self.n_sheet[w]))

    def ball_slice(self, w: int) -> slice:
        s = int(self.particle_start[w]) + int(self.n_sheet[w])
        return slice(s, s + int(self.n_balls[w]))


def ranges(start: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The indices start[i], start[i] + 1, ..., start[i] + count[i] - 1 of every i, one run after
    another (int64): the rows a gather takes from blocks laid end to end."""
    start, count = np.asarray(start, np.int64), np.asarray(count, np.int64)
    first = np.cumsum(count) - count
    return np.repeat(start - first, count) + np.arange(int(count.sum()))


@dataclass
class _Kind:
    """What a world's arrays hold before its particle offset: equal for the worlds of one hand,
    one set of effects and one kind of balls (the particles' own places are the world's).
    Indices are local to the world; edges and hinges in colour order (stable)."""

    hand: object
    n_sheet: int
    n_balls: int
    start_local: np.ndarray  # (N, 3) sheet start, hand frame
    inv_mass: np.ndarray  # (N + B,) and the three below
    free_inv_mass: np.ndarray
    contact_radius: np.ndarray
    friction: np.ndarray
    edges: tuple  # (elements (E, 2), colour (E,), rest, k, damping_s)
    hinges: tuple  # (elements (H, 4), colour (H,), rest, k, damping_s)
    links: np.ndarray  # (L, 2) every stage
    link_stage: np.ndarray  # (L,)
    partners: np.ndarray  # (2 L,) each particle's roll-link partners, particle after particle
    partner_count: np.ndarray  # (N + B,)
    faces: np.ndarray  # (F, 3) the faces the world lists (contact or self-collision)
    face_count: int
    self_face_count: int
    ball_radius: float
    ball_friction: float
    gravity: np.ndarray
    mass_damping_per_s: float
    half_thickness: float


def _kind(scene: Scene, hand, colours: tuple[np.ndarray, np.ndarray]) -> _Kind:
    eff, prm, mesh = scene.effects, hand.params, hand.mesh
    n = mesh.n_vertices
    nb = scene.balls.count if eff.particles and scene.balls is not None else 0
    damping_s = prm.damping_s if eff.sheet_damping else 0.0
    rigid = isinstance(hand, RigidHand)
    im = np.zeros(n) if rigid else 1.0 / prm.mass  # a rigid hand is held everywhere
    im[mesh.apex] = 0.0  # the apex is always held by the hand
    ball_mass = scene.balls.mass if scene.balls is not None else 1.0
    fc = scene.friction_coefficient()

    def family(elements, rest, k, colour) -> tuple:
        order = np.argsort(colour, kind="stable")
        return elements[order], colour[order], rest[order], k[order], np.full(len(elements), damping_s)

    def none(width: int) -> tuple:
        return np.zeros((0, width), np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0)

    stages = hand.schedule.stages if eff.roll_links else []
    links = np.concatenate([np.zeros((0, 2), np.int64), *stages])
    ends = np.concatenate([links[:, 0], links[:, 1]])  # a link's partners, both ways
    listed = eff.particle_sheet_contact or eff.sheet_self_collision
    return _Kind(
        hand=hand, n_sheet=n, n_balls=nb,
        start_local=hand.start_positions(scene.hand.precone_slope),
        inv_mass=np.concatenate([im, np.zeros(nb)]),  # balls are held until released
        free_inv_mass=np.concatenate([im.copy() if rigid else 1.0 / prm.mass, np.full(nb, 1.0 / ball_mass)]),
        contact_radius=np.concatenate([np.full(n, mesh.thickness / 2),
                                       np.full(nb, scene.balls.diameter / 2 if nb else 0.0)]),
        friction=np.full(n + nb, fc),
        edges=family(prm.edges, prm.rest_length, prm.k_stretch, colours[0]) if eff.sheet_stretch else none(2),
        hinges=family(prm.hinges, prm.rest_angle, prm.k_bend, colours[1]) if eff.sheet_bending else none(4),
        links=links,
        link_stage=np.repeat(np.arange(1, len(stages) + 1), [len(s) for s in stages]),
        partners=np.concatenate([links[:, 1], links[:, 0]])[np.argsort(ends, kind="stable")],
        partner_count=np.bincount(ends, minlength=n + nb),
        faces=np.asarray(mesh.faces) if listed else np.zeros((0, 3), np.int64),
        face_count=len(mesh.faces) if eff.particle_sheet_contact else 0,
        self_face_count=len(mesh.faces) if eff.sheet_self_collision else 0,
        ball_radius=scene.balls.diameter / 2 if nb else 0.0, ball_friction=fc,
        gravity=scene.gravity(),
        mass_damping_per_s=prm.mass_damping_per_s if eff.sheet_damping else 0.0,
        half_thickness=mesh.thickness / 2,
    )


def _tiled(blocks: list[np.ndarray], world_kind: np.ndarray, offset: np.ndarray | None = None):
    """Each world's block (of its kind) one after another, ``offset[w]`` added to world w's
    (particle indices); returns (rows, rows per world)."""
    per_world = np.array([len(b) for b in blocks], np.int64)[world_kind]
    out = np.concatenate([blocks[0][:0]] + [blocks[k] for k in world_kind.tolist()])
    if offset is not None:
        shift = np.repeat(np.asarray(offset).astype(out.dtype), per_world)
        out += shift[:, None] if out.ndim == 2 else shift
    return out, per_world


def _reach(x: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F,) each face's reach at positions ``x``: the longer of its edges from its first vertex, with
    room for the sheet to stretch a little before the reach is underestimated."""
    reach = np.zeros(len(faces))
    for k in (1, 2):
        reach = np.maximum(reach, np.linalg.norm(x[faces[:, k]] - x[faces[:, 0]], axis=1))
    return 1.1 * reach + 1e-3


def _templates(parts: list[tuple], world_kind: np.ndarray) -> "Templates":
    """One constraint family's ``Templates`` from each kind's (elements, colour, rest, k, damping_s)."""
    n_colours = max((int(p[1].max()) + 1 for p in parts if len(p[1])), default=0)
    return Templates.merged([(p[0].astype(np.int32), p[1], list(p[2:])) for p in parts], n_colours, world_kind)


def assemble(scenes: list[Scene]) -> WorldsModel:
    """Flatten ``scenes`` (one per world) into a ``WorldsModel``. Worlds of one hand, effects and
    kind of balls share one ``_Kind`` (built once), tiled with each world's particle offset;
    equal hands are built once, each distinct ball placement and hand rotation is computed once."""
    W = len(scenes)
    hands: dict[str, object] = {}
    topo_colours: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    kinds: list[_Kind] = []
    kind_of: dict[tuple, int] = {}
    rotation_of: dict[tuple, int] = {}  # a hand's axis -> its rotation, once per axis
    rotations = []
    world_kind = np.empty(W, np.int64)
    world_rotation = np.empty(W, np.int64)
    for w, scene in enumerate(scenes):
        key = (hand_key(scene), scene.effects.model_dump_json(),
               None if scene.balls is None else scene.balls.model_dump_json(exclude={"seed", "drop_height"}))
        if key not in kind_of:
            if key[0] not in hands:
                hands[key[0]] = scene.hand_model() if scene.hand.model == "sheet" else RigidHand(scene.spoon_model())
            hand = hands[key[0]]
            topo = f"{scene.hand.model}|{scene.hand.sheet.model_dump_json()}"
            if topo not in topo_colours:
                fixed = np.array([hand.mesh.apex])
                prm = hand.params
                topo_colours[topo] = (greedy_colouring(prm.edges, hand.mesh.n_vertices, fixed),
                                      greedy_colouring(prm.hinges, hand.mesh.n_vertices, fixed))
            kind_of[key] = len(kinds)
            kinds.append(_kind(scene, hand, topo_colours[topo]))
        world_kind[w] = kind_of[key]
        axis = tuple(scene.hand.axis)
        if axis not in rotation_of:
            rotation_of[axis] = len(rotations)
            rotations.append(scene.hand_rotation())
        world_rotation[w] = rotation_of[axis]
    R = np.stack(rotations)[world_rotation]
    p = np.array([scene.hand.position for scene in scenes], float).reshape(W, 3)

    n_sheet = np.array([k.n_sheet for k in kinds], np.int64)[world_kind]
    n_balls = np.array([k.n_balls for k in kinds], np.int64)[world_kind]
    count = n_sheet + n_balls
    ps = np.cumsum(count) - count

    # The sheet's start, its hand-frame start turned and moved to the hand's position, and its faces'
    # reach, made once per kind, rotation and position (a "place"), each world taking its place's.
    place_of: dict[tuple, int] = {}
    world_place = np.array([place_of.setdefault(key, len(place_of)) for key in
                            zip(world_kind.tolist(), world_rotation.tolist(), map(tuple, p.tolist()))], np.int64)
    turned: dict[tuple, np.ndarray] = {}
    sheets, reaches = [], []
    for k, r, q in place_of:
        if (k, r) not in turned:
            turned[k, r] = kinds[k].start_local @ rotations[r].T
        x = turned[k, r] + np.array(q)
        sheets.append(x)
        reaches.append(_reach(x, kinds[k].faces))
    # the balls' places (``ball_starts_many``), then every world's particles: its sheet, its balls
    with_balls = np.flatnonzero(n_balls > 0)
    balls = dict.fromkeys(range(W), np.zeros((0, 3)))
    if len(with_balls):
        placed = ball_starts_many([scenes[w] for w in with_balls], [kinds[world_kind[w]].hand for w in with_balls],
                                  R[with_balls], p[with_balls])
        balls.update(zip(with_balls.tolist(), np.split(placed, np.cumsum(n_balls[with_balls])[:-1])))
    x0 = np.concatenate([np.zeros((0, 3))] + [x for w, g in enumerate(world_place.tolist())
                                              for x in (sheets[g], balls[w])])

    def per_particle(name):
        return _tiled([getattr(k, name) for k in kinds], world_kind)[0]

    def per_world(name):
        return np.asarray([getattr(k, name) for k in kinds])[world_kind]

    link_arr, links_per_world = _tiled([k.links.astype(np.int32) for k in kinds], world_kind, ps)
    face_arr, faces_per_world = _tiled([k.faces.astype(np.int32) for k in kinds], world_kind, ps)
    self_face_count = per_world("self_face_count").astype(np.int32)
    partners, _ = _tiled([k.partners.astype(np.int32) for k in kinds], world_kind, ps)
    worlds = np.arange(W)
    return WorldsModel(
        n_worlds=W,
        hands=[kinds[k].hand for k in world_kind.tolist()],
        particle_start=ps,
        n_sheet=n_sheet,
        n_balls=n_balls,
        x0=x0,
        inv_mass=per_particle("inv_mass"),
        free_inv_mass=per_particle("free_inv_mass"),
        particle_world=np.repeat(worlds, count).astype(np.int32),
        contact_radius=per_particle("contact_radius"),
        particle_friction=per_particle("friction"),
        gravity=per_world("gravity").reshape(W, 3),
        mass_damping_per_s=per_world("mass_damping_per_s").astype(float),
        links=link_arr,
        link_stage=_tiled([k.link_stage for k in kinds], world_kind)[0].astype(np.int32),
        link_world=np.repeat(worlds, links_per_world).astype(np.int32),
        faces=face_arr,
        face_start=(np.cumsum(faces_per_world) - faces_per_world).astype(np.int32),
        face_count=per_world("face_count").astype(np.int32),
        face_reach=_tiled(reaches, world_place)[0],
        self_face_count=self_face_count,
        self_particles=ranges(ps, np.where(self_face_count > 0, n_sheet, 0)).astype(np.int32),
        partner_start=np.concatenate([[0], np.cumsum(per_particle("partner_count"))]).astype(np.int32),
        partners=partners,
        sheet_half_thickness=per_world("half_thickness").astype(float),
        ball_particle=ranges(ps + n_sheet, n_balls).astype(np.int32),
        ball_world=np.repeat(worlds, n_balls).astype(np.int32),
        ball_radius=np.repeat(per_world("ball_radius").astype(float), n_balls),
        ball_friction=np.repeat(per_world("ball_friction").astype(float), n_balls),
        hand_R=R,
        hand_p=p,
        edge_templates=_templates([k.edges for k in kinds], world_kind),
        hinge_templates=_templates([k.hinges for k in kinds], world_kind),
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
    equal up to their particle offset (same local indices, colours and values) share one. A
    template keeps its world's order of the colour-sorted list (colour, then index)."""

    elements: np.ndarray  # (T_total, k) local particle indices, template after template
    values: list  # arrays (T_total,): rest, stiffness, damping_s
    colour_start: np.ndarray  # (n_templates * (n_colours + 1),) global offsets into elements
    n_colours: int
    per_world: int  # elements of the largest template (the stride of per-world multipliers)
    world_template: np.ndarray  # (W,)

    def cast(self, dtype) -> "Templates":
        """The templates with values in ``dtype`` (those that become equal, one)."""
        if all(v.dtype == dtype for v in self.values):
            return self
        c = self.n_colours + 1
        parts = []
        for t in range(len(self.colour_start) // c):
            rows = slice(self.colour_start[t * c], self.colour_start[t * c + self.n_colours])
            colour = np.repeat(np.arange(self.n_colours), np.diff(self.colour_start[t * c:(t + 1) * c]))
            parts.append((self.elements[rows], colour, [v[rows].astype(dtype) for v in self.values]))
        return self.merged(parts, self.n_colours, self.world_template)

    def listed(self, particle_start: np.ndarray) -> tuple:
        """Every world's elements as one list sorted by colour, then world (a world's own in its
        template's order), global particle indices: (elements, *values, colour starts (C + 1,))."""
        c = self.n_colours + 1
        first = self.world_template.astype(np.int64)[None, :] * c + np.arange(self.n_colours)[:, None]  # (C, W)
        src, lens = self.colour_start[first].ravel(), (self.colour_start[first + 1] - self.colour_start[first]).ravel()
        rows = ranges(src, lens)
        shift = np.repeat(np.broadcast_to(particle_start.astype(np.int32), first.shape).ravel(), lens)
        elements = np.take(self.elements, rows, axis=0)
        elements += shift[:, None]
        starts = np.concatenate([[0], np.cumsum(lens.reshape(first.shape).sum(axis=1))]).astype(np.int64)
        return (elements, *(np.take(v, rows) for v in self.values), starts)

    @classmethod
    def merged(cls, parts: list[tuple], n_colours: int, world_part: np.ndarray) -> "Templates":
        """Templates of ``parts`` (local elements, colour, values), equal ones merged, in the
        order their first world has them; ``world_part`` names each world's part."""
        index: dict[tuple, int] = {}
        of_part = np.empty(len(parts), np.int64)
        kept = []
        for j in dict.fromkeys(np.asarray(world_part).tolist()):  # parts in the order of their first world
            local, colour, values = parts[j]
            key = (local.tobytes(), colour.tobytes(), *(v.tobytes() for v in values))
            if key not in index:
                index[key] = len(kept)
                kept.append(parts[j])
            of_part[j] = index[key]
        base = np.cumsum([len(p[0]) for p in kept]) - [len(p[0]) for p in kept]
        starts = [b + np.searchsorted(p[1], np.arange(n_colours + 1)) for b, p in zip(base, kept)]
        width = parts[0][0].shape[1]
        return cls(
            elements=np.concatenate([p[0] for p in kept]) if kept else np.zeros((0, width), np.int32),
            values=[np.concatenate([p[2][i] for p in kept]) for i in range(len(kept[0][2]))] if kept else [],
            colour_start=np.concatenate(starts).astype(np.int32) if starts else np.zeros(n_colours + 1, np.int32),
            n_colours=n_colours,
            per_world=max((len(p[0]) for p in kept), default=0),
            world_template=of_part[world_part].astype(np.int32),
        )
