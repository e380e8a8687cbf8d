"""One launch per step: every world advanced by all its substeps and iterations in one kernel.

Thread block = world (``block`` threads). Inside, each phase of a substep (prediction, each colour
of bending and of stretch, contacts, links, velocities, damping colours) is a loop strided over the
block's threads, and phases are separated by a block barrier. The element functions are
``kernels.py``'s, so the arithmetic is the per-launch path's, element for element.

Constraint topology is per *template* (worlds with equal hands and effects share one): local
particle indices, rest values, stiffness, colour offsets; a world reads its template through the
cache instead of a copy of its own. Multipliers are per world.

On the CPU a launch runs its threads one after another, so the block is one thread (the barrier
is then a no-op) and a world's elements run in the per-launch path's order: the same numbers.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from .kernels import (DistanceGrid, apply_contact_delta_at, ball_ball_contacts_direct_at, ball_face_contact_at,
                      container_contacts_at, damp_bending_at, damp_stretch_at, predict_at, sheet_self_contacts_at,
                      shrink_link_gap_at, solve_bending_at, solve_link_at, solve_stretch_at, table_contacts_at,
                      update_velocity_at)


# The CUDA block a world gets by default (``threads_per_world``): the module is built for it, so
# a kernel cache made for this size serves a card without compiling there.
THREADS_PER_WORLD = 64
wp.set_module_options({"block_dim": THREADS_PER_WORLD})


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
    world_ball_count: wp.array(dtype=int),
    faces: wp.array(dtype=wp.vec3i), face_start: wp.array(dtype=int), face_count: wp.array(dtype=int),
    face_reach: wp.array(dtype=Any), half_thickness: wp.array(dtype=Any),
    self_particles: wp.array(dtype=int), self_face_count: wp.array(dtype=int), partner_start: wp.array(dtype=int),
    partners: wp.array(dtype=int),
    contact_radius: wp.array(dtype=Any), particle_friction: wp.array(dtype=Any),
    world_mesh: wp.array(dtype=wp.uint64), grid: DistanceGrid, container_query_m: float, table_height: Any,
    delta: wp.array(dtype=Any), count: wp.array(dtype=Any),
    features: wp.vec4i,  # ball-sheet, ball-ball, self-collision, container
    use_table: int, use_friction: int, keep_spin: int, damped: int,
    h: Any, substeps: int, iterations: int, close_speed: Any, spin_reg: Any, block: int,
):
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
    use_ball_ball = features[1] != 0 and b1 > b0
    use_self = features[2] != 0 and s1 > s0
    use_deltas = use_ball_sheet or use_ball_ball or use_self
    use_container = features[3] != 0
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
            if use_ball_sheet:
                # (ball, face) pairs over the block, ball after ball: a ball's faces in their order
                for t in range(lane, (b1 - b0) * n_faces, block):
                    k = t // n_faces
                    ball_face_contact_at(b0 + k, f0 + t - k * n_faces, x, x_prev, inv_mass, ball_particle,
                                         ball_radius, ball_world, ball_friction, faces, face_reach, half_thickness,
                                         use_friction, delta, count)
            if use_ball_ball:
                for b in range(b0 + lane, b1, block):
                    ball_ball_contacts_direct_at(b, x, x_prev, inv_mass, ball_particle, ball_radius, ball_world,
                                                 ball_friction, world_ball_start, world_ball_count, use_friction,
                                                 delta, count)
            if use_self:
                for s in range(s0 + lane, s1, block):
                    sheet_self_contacts_at(s, x, x_prev, inv_mass, self_particles, particle_world,
                                           particle_friction, faces, face_start, self_face_count, face_reach,
                                           half_thickness, partner_start, partners, use_friction, delta, count)
            block_sync()
            # Per particle: the Jacobi average, then the container, then the table (the per-launch
            # path's order; each touches only its own particle).
            for i in range(p0 + lane, p1, block):
                if use_deltas:
                    apply_contact_delta_at(i, x, delta, count)
                if use_container:
                    container_contacts_at(i, x, x_prev, inv_mass, particle_world, contact_radius, particle_friction,
                                          world_mesh, grid, container_query_m, use_friction)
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
