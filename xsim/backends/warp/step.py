"""One launch per step: every world advanced by all its substeps and iterations in one kernel.

Thread block = world (``block`` threads). Inside, each phase of a substep (prediction, each colour
of bending and of stretch, contacts, links, velocities, damping colours) is a loop strided over the
block's threads, and phases are separated by a block barrier. The element functions are
``kernels.py``'s.

Constraint topology is per *template* (worlds with equal hands and effects share one): local
particle indices, rest values, stiffness, colour offsets; a world reads its template through the
cache instead of a copy of its own. Multipliers are per world.

A world's changing state (positions, previous positions, velocities, contact accumulators) stays
in the global arrays: a copy in the block's shared memory for the whole step was built and measured
on an H100 and gained nothing (cloth float32 1.00x at 1024 worlds, 0.75x at 1 and 64; the scoop's
control step slower at 12 worlds; reports/gpu/summary.json), so it was removed.

Ball-ball contacts: each ball's neighbours within reach of a step's travel (its world's balls in
index order, ``kernels.ball_neighbours_at``) are listed once per step, then every iteration meets
only those, and a world lists them again wherever a ball has moved farther than that travel
(``kernels.ball_moved_at``): the same sums as a test of every pair, at any speed, in a batch as
alone, for any number of balls.

On the CPU a launch runs its threads one after another, so the block is one thread (the barrier
is then a no-op) and a world's elements run colour after colour in index order. On
CUDA every thread of a block must reach every ``block_sync``: the body has no ``return`` and its
barriers sit only in loops whose bounds are the same for the whole block.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .kernels import (DistanceGrid, apply_contact_delta_at, ball_ball_contacts_at, ball_face_contact_at,
                      ball_moved_at, ball_neighbours_at, container_contacts_at, damp_bending_at, damp_stretch_at, predict_at,
                      sheet_self_contacts_at, shrink_link_gap_at, solve_bending_at, solve_link_at, solve_stretch_at,
                      table_contacts_at, update_velocity_at)


# The CUDA block a world gets by default (``threads_per_world``): the module is built for it, so
# a kernel cache made for this size serves a card without compiling there.
THREADS_PER_WORLD = 64
# Forward only: nothing differentiates the step (the backward kernels doubled its compile time).
wp.set_module_options({"block_dim": THREADS_PER_WORLD, "enable_backward": False})


@wp.func_native(snippet="WP_TILE_SYNC();")
def block_sync(): ...


@wp.struct
class Topology:
    """Constraint templates: element ``t`` of template ``k``'s colour ``c`` lies in
    ``edge_colour_start[k * (n_edge_colours + 1) + c] : ...[... + c + 1]``; local particle indices."""

    edges: wp.array(dtype=wp.vec2i)
    edge_colour_start: wp.array(dtype=int)
    n_edge_colours: int
    edges_per_world: int  # the multiplier stride
    hinges: wp.array(dtype=wp.vec4i)
    hinge_colour_start: wp.array(dtype=int)
    n_hinge_colours: int
    hinges_per_world: int
    world_edge_template: wp.array(dtype=int)
    world_hinge_template: wp.array(dtype=int)
    world_particle_start: wp.array(dtype=int)
    world_particle_count: wp.array(dtype=int)
    world_link_start: wp.array(dtype=int)  # (W + 1,) CSR into the global links
    world_self_start: wp.array(dtype=int)  # (W + 1,) CSR into self_particles
    world_chunk_start: wp.array(dtype=int)  # (W + 1,) CSR into the face chunks' bounds


# Faces a chunk of the ball-sheet broad phase holds (consecutive faces of one world's sheet).
FACE_CHUNK = 16
# Slack of the chunk test, m: a chunk is skipped only when it is clear by more than this, so
# rounding in the triangle inequality never skips a face its own test would keep.
CHUNK_SLACK_M = 1.0e-6


@wp.func
def chunk_bound_at(c: int, ch0: int, f0: int, n_faces: int, x: Any, faces: wp.array(dtype=wp.vec3i),
                   face_reach: wp.array(dtype=Any), centre: Any, reach: Any):
    """Chunk ``c`` of a world (faces f0 + 16 c ...): its centre (the first face's first vertex)
    and the largest |first vertex - centre| + face reach over its faces, so that a ball farther
    than that plus its own reach from the centre passes no face's own test."""
    a = f0 + c * FACE_CHUNK
    b = wp.min(a + FACE_CHUNK, f0 + n_faces)
    x0 = x[faces[a][0]]
    r = face_reach[a]
    for f in range(a + 1, b):
        r = wp.max(r, wp.length(x[faces[f][0]] - x0) + face_reach[f])
    centre[ch0 + c] = x0
    reach[ch0 + c] = r


@wp.func
def chunk_is_clear(ball: Any, reach: Any, centre: Any, chunk_reach: Any):
    """Whether a ball at ``ball`` (its reach: radius + the sheet's half thickness) is clear of
    every face of a chunk (``chunk_bound_at``): then each face's own test (``face_is_clear``)
    says so too, by the triangle inequality."""
    return wp.length(ball - centre) > reach + chunk_reach + type(reach)(CHUNK_SLACK_M)


@wp.kernel
def step_worlds(
    top: Topology,
    edge_rest: wp.array(dtype=Any), edge_k: wp.array(dtype=Any), edge_damping: wp.array(dtype=Any),
    edge_lambda: wp.array(dtype=Any),
    hinge_rest: wp.array(dtype=Any), hinge_k: wp.array(dtype=Any), hinge_damping: wp.array(dtype=Any),
    hinge_lambda: wp.array(dtype=Any),
    x: wp.array(dtype=Any), x_prev: wp.array(dtype=Any), v: wp.array(dtype=Any),
    target: wp.array(dtype=Any), target_prev: wp.array(dtype=Any), inv_mass: wp.array(dtype=Any),
    particle_world: wp.array(dtype=int), gravity: wp.array(dtype=Any), mass_damping: wp.array(dtype=Any),
    links: wp.array(dtype=wp.vec2i), link_gap: wp.array(dtype=Any), link_active: wp.array(dtype=int),
    ball_particle: wp.array(dtype=int), ball_radius: wp.array(dtype=Any), ball_world: wp.array(dtype=int),
    ball_friction: wp.array(dtype=Any), world_ball_start: wp.array(dtype=int),
    world_ball_count: wp.array(dtype=int), neighbours: wp.array(dtype=int), neighbour_count: wp.array(dtype=int),
    neighbour_capacity: int, neighbour_reach: Any, neighbour_origin: wp.array(dtype=Any),
    neighbour_slack: Any, neighbour_stale: wp.array(dtype=int),
    faces: wp.array(dtype=wp.vec3i), face_start: wp.array(dtype=int), face_count: wp.array(dtype=int),
    face_reach: wp.array(dtype=Any), half_thickness: wp.array(dtype=Any),
    chunk_centre: wp.array(dtype=Any), chunk_reach: wp.array(dtype=Any),
    self_particles: wp.array(dtype=int), self_face_count: wp.array(dtype=int), partner_start: wp.array(dtype=int),
    partners: wp.array(dtype=int),
    contact_radius: wp.array(dtype=Any), particle_friction: wp.array(dtype=Any),
    world_mesh: wp.array(dtype=wp.uint64), grid: DistanceGrid, container_query_m: float, table_height: Any,
    delta: wp.array(dtype=Any), count: wp.array(dtype=Any),
    features: wp.vec4i,  # ball-sheet, ball-ball, self-collision, container
    use_table: int, use_friction: int, keep_spin: int, damped: int,
    h: Any, substeps: int, iterations: int, close_speed: Any, spin_reg: Any, block: int,
):
    """Every world's whole step, ``block`` threads a world (``worlds * block`` threads); thread
    ``lane`` of world ``w``."""
    tid = wp.tid()
    w = tid // block
    lane = tid - w * block
    p0 = top.world_particle_start[w]
    p1 = p0 + top.world_particle_count[w]
    l0 = top.world_link_start[w]
    l1 = top.world_link_start[w + 1]
    b0 = world_ball_start[w]
    b1 = b0 + world_ball_count[w]
    s0 = top.world_self_start[w]
    s1 = top.world_self_start[w + 1]
    ec0 = top.world_edge_template[w] * (top.n_edge_colours + 1)
    hc0 = top.world_hinge_template[w] * (top.n_hinge_colours + 1)
    e_lam = w * top.edges_per_world - top.edge_colour_start[ec0]
    h_lam = w * top.hinges_per_world - top.hinge_colour_start[hc0]
    f0 = int(0)
    n_faces = int(0)
    if features[0] != 0:
        f0 = face_start[w]
        n_faces = face_count[w]
    use_ball_sheet = features[0] != 0 and b1 > b0 and n_faces > 0
    ch0 = top.world_chunk_start[w]
    n_chunks = top.world_chunk_start[w + 1] - ch0
    use_ball_ball = features[1] != 0 and b1 > b0
    use_self = features[2] != 0 and s1 > s0
    use_deltas = use_ball_sheet or use_ball_ball or use_self
    use_container = features[3] != 0
    if use_ball_ball:
        for b in range(b0 + lane, b1, block):
            ball_neighbours_at(b, x, ball_particle, ball_world, world_ball_start, world_ball_count,
                               neighbour_reach, neighbours, neighbour_count, neighbour_capacity, neighbour_origin)
        block_sync()
    for k in range(substeps):
        alpha = type(h)(k + 1) / type(h)(substeps)
        for i in range(p0 + lane, p1, block):
            predict_at(i, x, v, x_prev, inv_mass, particle_world, gravity, mass_damping, target_prev, target,
                       alpha, h)
        for l in range(l0 + lane, l1, block):
            shrink_link_gap_at(l, link_gap, link_active, close_speed, h)
        for e in range(lane, top.edges_per_world, block):
            edge_lambda[w * top.edges_per_world + e] = type(h)(0.0)
        for e in range(lane, top.hinges_per_world, block):
            hinge_lambda[w * top.hinges_per_world + e] = type(h)(0.0)
        block_sync()
        for it in range(iterations):
            for c in range(top.n_hinge_colours):
                for t in range(top.hinge_colour_start[hc0 + c] + lane, top.hinge_colour_start[hc0 + c + 1], block):
                    solve_bending_at(t, h_lam + t, p0, x, x_prev, inv_mass, top.hinges, hinge_rest, hinge_k,
                                     hinge_lambda, h, keep_spin, spin_reg)
                block_sync()
            for c in range(top.n_edge_colours):
                for t in range(top.edge_colour_start[ec0 + c] + lane, top.edge_colour_start[ec0 + c + 1], block):
                    solve_stretch_at(t, e_lam + t, p0, x, x_prev, inv_mass, top.edges, edge_rest, edge_k,
                                     edge_lambda, h, keep_spin)
                block_sync()
            if use_ball_ball:
                # The lists hold every pair that can touch while no ball is more than the slack
                # from where they were made; past that (a ball faster than ``ball_speed_bound``),
                # the world makes them again before its contacts.
                for b in range(b0 + lane, b1, block):
                    ball_moved_at(b, x, ball_particle, neighbour_origin, neighbour_slack, neighbour_stale, w)
                block_sync()
                if neighbour_stale[w] != 0:  # read by every thread between two barriers: one branch for the block
                    for b in range(b0 + lane, b1, block):
                        ball_neighbours_at(b, x, ball_particle, ball_world, world_ball_start, world_ball_count,
                                           neighbour_reach, neighbours, neighbour_count, neighbour_capacity,
                                           neighbour_origin)
                    block_sync()
            if use_ball_sheet:
                # Broad phase: each chunk of faces bounded on the current positions, then (ball,
                # chunk) pairs over the block, ball after ball, chunks and their faces in order
                # (the faces a ball meets in the order of a test of every face: the same sums).
                for c in range(lane, n_chunks, block):
                    chunk_bound_at(c, ch0, f0, n_faces, x, faces, face_reach, chunk_centre, chunk_reach)
                block_sync()
                for t in range(lane, (b1 - b0) * n_chunks, block):
                    k = t // n_chunks
                    c = t - k * n_chunks
                    b = b0 + k
                    if not chunk_is_clear(x[ball_particle[b]], ball_radius[b] + half_thickness[w],
                                          chunk_centre[ch0 + c], chunk_reach[ch0 + c]):
                        for f in range(f0 + c * FACE_CHUNK, wp.min(f0 + (c + 1) * FACE_CHUNK, f0 + n_faces)):
                            ball_face_contact_at(b, f, x, x_prev, inv_mass, ball_particle, ball_radius,
                                                 ball_world, ball_friction, faces, face_reach, half_thickness,
                                                 use_friction, delta, count)
            if use_ball_ball:
                for b in range(b0 + lane, b1, block):
                    ball_ball_contacts_at(b, x, x_prev, inv_mass, ball_particle, ball_radius, ball_friction,
                                          neighbours, neighbour_count, neighbour_capacity, use_friction, delta, count)
            if use_self:
                for s in range(s0 + lane, s1, block):
                    sheet_self_contacts_at(s, x, x_prev, inv_mass, self_particles, particle_world,
                                           particle_friction, faces, face_start, self_face_count, face_reach,
                                           half_thickness, partner_start, partners, use_friction, delta, count)
            block_sync()
            if use_ball_ball and lane == 0:
                neighbour_stale[w] = 0  # every thread read it before the barrier above
            # Per particle: the Jacobi average, then the container, then the table (the per-launch
            # path's order; each touches only its own particle).
            for i in range(p0 + lane, p1, block):
                if use_deltas:
                    apply_contact_delta_at(i, x, delta, count)
                if use_container:
                    container_contacts_at(i, x, x_prev, inv_mass, particle_world, contact_radius,
                                          particle_friction, world_mesh, grid, container_query_m, use_friction)
                if use_table != 0:
                    table_contacts_at(i, x, x_prev, inv_mass, contact_radius, particle_friction, table_height,
                                      use_friction)
            block_sync()
            for l in range(l0 + lane, l1, block):
                solve_link_at(l, x, inv_mass, links, link_gap, link_active)
            block_sync()
        for i in range(p0 + lane, p1, block):
            update_velocity_at(i, x, x_prev, v, inv_mass, h)
        block_sync()
        if damped != 0:
            for c in range(top.n_hinge_colours):
                for t in range(top.hinge_colour_start[hc0 + c] + lane, top.hinge_colour_start[hc0 + c + 1], block):
                    damp_bending_at(t, p0, x, v, inv_mass, top.hinges, hinge_k, hinge_damping, h)
                block_sync()
            for c in range(top.n_edge_colours):
                for t in range(top.edge_colour_start[ec0 + c] + lane, top.edge_colour_start[ec0 + c + 1], block):
                    damp_stretch_at(t, p0, x, v, inv_mass, top.edges, edge_k, edge_damping, h)
                block_sync()
    for i in range(p0 + lane, p1, block):
        target_prev[i] = target[i]


