"""Warp kernels of xsim's sheet solver (XPBD, Gauss-Seidel over graph colours).

Element functions (the spring constraint and the signed atan2 dihedral angle with its gradient)
are generic: the solver instantiates them in float32, ``elastic_energy_and_gradient`` in
float64 (or float32) so that the solver's own energy and forces can be checked against the NumPy
reference of ``xsim.hand_models.energy``. The same formulas, in the same order, as there.

Every array is flat over all worlds: a particle, edge, hinge, link, face or ball index is global;
``particle_world`` / ``ball_world`` say which world it belongs to. Constraint kernels are launched
once per colour over a contiguous slice (``offset`` + tid) in which no two constraints share a
dynamic vertex, so each launch writes positions without atomics (Gauss-Seidel between colours,
exact parallelism inside one). Contacts are the exception: they accumulate corrections with
atomics and apply their average (Jacobi), because which balls touch which faces is only known
at run time.
"""

from typing import Any

import warp as wp

# ------------------------------------------------------------------------------------------
# Element functions, generic over float32 / float64
# ------------------------------------------------------------------------------------------


@wp.func
def spring_value_and_direction(xi: Any, xj: Any, rest: Any):
    """Stretch constraint C = |xj - xi| - rest and its gradient dC/dxj (= -dC/dxi)."""
    d = xj - xi
    length = wp.length(d)
    n = d / wp.max(length, type(length)(1.0e-20))
    return length - rest, n


@wp.func
def dihedral_angle(p: Any, q: Any, a: Any, b: Any):
    """Signed dihedral angle of hinge (p, q, a, b), faces (p, q, a) and (q, p, b); 0 when flat."""
    e = q - p
    n1 = wp.cross(e, a - p)
    n2 = wp.cross(b - p, e)
    e_hat = wp.normalize(e)
    return wp.atan2(wp.dot(wp.cross(n1, n2), e_hat), wp.dot(n1, n2))


@wp.func
def dihedral_gradient(p: Any, q: Any, a: Any, b: Any):
    """d theta / d(p, q, a, b): Bridson et al. 2003's closed form, as in the NumPy reference."""
    e = q - p
    n1 = wp.cross(e, a - p)
    n2 = wp.cross(b - p, e)
    le = wp.length(e)
    one = type(le)(1.0)
    tiny = type(le)(1.0e-30)
    e_hat = e / le
    g_a = -(le / wp.max(wp.dot(n1, n1), tiny)) * n1
    g_b = -(le / wp.max(wp.dot(n2, n2), tiny)) * n2
    ta = wp.dot(a - p, e_hat) / le
    tb = wp.dot(b - p, e_hat) / le
    g_p = -(one - ta) * g_a - (one - tb) * g_b
    g_q = -ta * g_a - tb * g_b
    return g_p, g_q, g_a, g_b


@wp.func
def wrap_angle(x: Any):
    """x folded into (-pi, pi]: a hinge folded through pi is the same fold."""
    return wp.atan2(wp.sin(x), wp.cos(x))


# ------------------------------------------------------------------------------------------
# The solver's own energy and gradient (generic; used to check against the NumPy reference)
# ------------------------------------------------------------------------------------------


@wp.kernel
def stretch_energy_and_gradient(
    x: wp.array(dtype=Any),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=Any),
    stiffness: wp.array(dtype=Any),
    energy: wp.array(dtype=Any),
    grad: wp.array(dtype=Any),
):
    t = wp.tid()
    i = edges[t][0]
    j = edges[t][1]
    c, n = spring_value_and_direction(x[i], x[j], rest[t])
    k = stiffness[t]
    wp.atomic_add(energy, 0, type(c)(0.5) * k * c * c)
    f = (k * c) * n
    wp.atomic_add(grad, j, f)
    wp.atomic_sub(grad, i, f)


@wp.kernel
def bending_energy_and_gradient(
    x: wp.array(dtype=Any),
    hinges: wp.array(dtype=wp.vec4i),
    rest_angle: wp.array(dtype=Any),
    stiffness: wp.array(dtype=Any),
    energy: wp.array(dtype=Any),
    grad: wp.array(dtype=Any),
):
    t = wp.tid()
    h = hinges[t]
    p = x[h[0]]
    q = x[h[1]]
    a = x[h[2]]
    b = x[h[3]]
    c = wrap_angle(dihedral_angle(p, q, a, b) - rest_angle[t])
    k = stiffness[t]
    wp.atomic_add(energy, 0, type(c)(0.5) * k * c * c)
    g_p, g_q, g_a, g_b = dihedral_gradient(p, q, a, b)
    s = k * c
    wp.atomic_add(grad, h[0], s * g_p)
    wp.atomic_add(grad, h[1], s * g_q)
    wp.atomic_add(grad, h[2], s * g_a)
    wp.atomic_add(grad, h[3], s * g_b)


# ------------------------------------------------------------------------------------------
# XPBD substep (float32)
# ------------------------------------------------------------------------------------------


@wp.kernel
def predict(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    particle_world: wp.array(dtype=int),
    gravity: wp.array(dtype=wp.vec3),
    mass_damping_per_s: wp.array(dtype=float),
    target_prev: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    alpha: float,
    h: float,
):
    """Symplectic Euler prediction; kinematic particles (inverse mass 0) follow their target."""
    i = wp.tid()
    x_prev[i] = x[i]
    if inv_mass[i] > 0.0:
        w = particle_world[i]
        vi = (v[i] + h * gravity[w]) / (1.0 + h * mass_damping_per_s[w])
        v[i] = vi
        x[i] = x[i] + h * vi
    else:
        x[i] = wp.lerp(target_prev[i], target[i], alpha)


@wp.kernel
def update_velocity(x: wp.array(dtype=wp.vec3), x_prev: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                    inv_mass: wp.array(dtype=float), h: float):
    i = wp.tid()
    if inv_mass[i] > 0.0:
        v[i] = (x[i] - x_prev[i]) / h
    else:
        v[i] = wp.vec3(0.0)


@wp.kernel
def solve_stretch(
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=float),
    stiffness: wp.array(dtype=float),
    lam: wp.array(dtype=float),
    offset: int,
    h: float,
):
    """One XPBD update (Macklin et al. 2016, eq. 18) of spring C = |xj - xi| - l0, compliance 1/k_s."""
    t = wp.tid() + offset
    i = edges[t][0]
    j = edges[t][1]
    wi = inv_mass[i]
    wj = inv_mass[j]
    wsum = wi + wj
    if wsum == 0.0:
        return
    c, n = spring_value_and_direction(x[i], x[j], rest[t])
    alpha = 1.0 / (stiffness[t] * h * h)
    dlam = (-c - alpha * lam[t]) / (wsum + alpha)
    lam[t] = lam[t] + dlam
    if wi > 0.0:
        x[i] = x[i] - (wi * dlam) * n
    if wj > 0.0:
        x[j] = x[j] + (wj * dlam) * n


@wp.kernel
def solve_bending(
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    hinges: wp.array(dtype=wp.vec4i),
    rest_angle: wp.array(dtype=float),
    stiffness: wp.array(dtype=float),
    lam: wp.array(dtype=float),
    offset: int,
    h: float,
):
    """One XPBD update of the dihedral constraint C = theta - theta0, compliance 1/k_b."""
    t = wp.tid() + offset
    hv = hinges[t]
    p = x[hv[0]]
    q = x[hv[1]]
    a = x[hv[2]]
    b = x[hv[3]]
    w0 = inv_mass[hv[0]]
    w1 = inv_mass[hv[1]]
    w2 = inv_mass[hv[2]]
    w3 = inv_mass[hv[3]]
    c = wrap_angle(dihedral_angle(p, q, a, b) - rest_angle[t])
    g0, g1, g2, g3 = dihedral_gradient(p, q, a, b)
    wgrad = w0 * wp.dot(g0, g0) + w1 * wp.dot(g1, g1) + w2 * wp.dot(g2, g2) + w3 * wp.dot(g3, g3)
    if wgrad == 0.0:
        return
    alpha = 1.0 / (stiffness[t] * h * h)
    dlam = (-c - alpha * lam[t]) / (wgrad + alpha)
    lam[t] = lam[t] + dlam
    if w0 > 0.0:
        x[hv[0]] = p + (w0 * dlam) * g0
    if w1 > 0.0:
        x[hv[1]] = q + (w1 * dlam) * g1
    if w2 > 0.0:
        x[hv[2]] = a + (w2 * dlam) * g2
    if w3 > 0.0:
        x[hv[3]] = b + (w3 * dlam) * g3


@wp.kernel
def damp_stretch(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    edges: wp.array(dtype=wp.vec2i),
    stiffness: wp.array(dtype=float),
    damping_s: wp.array(dtype=float),
    offset: int,
    h: float,
):
    """Rayleigh damping force -damping_s k grad C (grad C . v) of one spring, implicit in v.

    Minimises 1/2 dv^T M dv + h/2 beta (grad C . (v + dv))^2 with beta = damping_s k: the
    relative velocity along the spring is divided by 1 + h beta sum w |grad C|^2. A split
    step after the position solve, so that damping never slows the constraints' convergence.
    """
    t = wp.tid() + offset
    i = edges[t][0]
    j = edges[t][1]
    wi = inv_mass[i]
    wj = inv_mass[j]
    wsum = wi + wj
    if wsum == 0.0:
        return
    c, n = spring_value_and_direction(x[i], x[j], float(0.0))
    hb = h * damping_s[t] * stiffness[t]
    mu = hb * wp.dot(n, v[j] - v[i]) / (1.0 + hb * wsum)
    if wi > 0.0:
        v[i] = v[i] + (wi * mu) * n
    if wj > 0.0:
        v[j] = v[j] - (wj * mu) * n


@wp.kernel
def damp_bending(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    hinges: wp.array(dtype=wp.vec4i),
    stiffness: wp.array(dtype=float),
    damping_s: wp.array(dtype=float),
    offset: int,
    h: float,
):
    """Rayleigh damping of one hinge, implicit in v (as ``damp_stretch``, with grad theta)."""
    t = wp.tid() + offset
    hv = hinges[t]
    w0 = inv_mass[hv[0]]
    w1 = inv_mass[hv[1]]
    w2 = inv_mass[hv[2]]
    w3 = inv_mass[hv[3]]
    g0, g1, g2, g3 = dihedral_gradient(x[hv[0]], x[hv[1]], x[hv[2]], x[hv[3]])
    wgrad = w0 * wp.dot(g0, g0) + w1 * wp.dot(g1, g1) + w2 * wp.dot(g2, g2) + w3 * wp.dot(g3, g3)
    if wgrad == 0.0:
        return
    hb = h * damping_s[t] * stiffness[t]
    rate = wp.dot(g0, v[hv[0]]) + wp.dot(g1, v[hv[1]]) + wp.dot(g2, v[hv[2]]) + wp.dot(g3, v[hv[3]])
    mu = hb * rate / (1.0 + hb * wgrad)
    if w0 > 0.0:
        v[hv[0]] = v[hv[0]] - (w0 * mu) * g0
    if w1 > 0.0:
        v[hv[1]] = v[hv[1]] - (w1 * mu) * g1
    if w2 > 0.0:
        v[hv[2]] = v[hv[2]] - (w2 * mu) * g2
    if w3 > 0.0:
        v[hv[3]] = v[hv[3]] - (w3 * mu) * g3


@wp.kernel
def shrink_link_gaps(gap: wp.array(dtype=float), active: wp.array(dtype=int), close_speed: float, h: float):
    """Active links close at ``close_speed`` (m/s) until their allowed gap is zero."""
    l = wp.tid()
    if active[l] != 0:
        gap[l] = wp.max(gap[l] - close_speed * h, 0.0)


@wp.kernel
def solve_links(
    x: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    links: wp.array(dtype=wp.vec2i),
    gap: wp.array(dtype=float),
    active: wp.array(dtype=int),
):
    """Roll links: hard constraints |xj - xi| <= gap (gap -> 0: the pair coincides).

    The links of one stage share no vertex, so they run in one launch without atomics.
    """
    l = wp.tid()
    if active[l] == 0:
        return
    i = links[l][0]
    j = links[l][1]
    wi = inv_mass[i]
    wj = inv_mass[j]
    wsum = wi + wj
    if wsum == 0.0:
        return
    d = x[j] - x[i]
    length = wp.length(d)
    g = gap[l]
    if length <= g:
        return
    corr = d * ((length - g) / length)
    if wi > 0.0:
        x[i] = x[i] + (wi / wsum) * corr
    if wj > 0.0:
        x[j] = x[j] - (wj / wsum) * corr


# ------------------------------------------------------------------------------------------
# Contacts (Jacobi: accumulate with atomics, apply the average)
# ------------------------------------------------------------------------------------------


@wp.func
def closest_point_barycentric(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Barycentric weights of the point of triangle abc closest to p (Ericson 2005, 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec3(0.0, 1.0, 0.0)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        s = d1 / (d1 - d3)
        return wp.vec3(1.0 - s, s, 0.0)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec3(0.0, 0.0, 1.0)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        s = d2 / (d2 - d6)
        return wp.vec3(1.0 - s, 0.0, s)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        s = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3(0.0, 1.0 - s, s)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return wp.vec3(1.0 - v - w, v, w)


@wp.kernel
def ball_sheet_contacts(
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    ball_particle: wp.array(dtype=int),
    ball_radius: wp.array(dtype=float),
    ball_world: wp.array(dtype=int),
    ball_friction: wp.array(dtype=float),
    faces: wp.array(dtype=wp.vec3i),
    face_start: wp.array(dtype=int),
    face_count: wp.array(dtype=int),
    face_reach: wp.array(dtype=float),
    sheet_half_thickness: wp.array(dtype=float),
    use_friction: int,
    delta: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=float),
):
    """Ball against every face of its world's sheet: push apart along the closest-point normal.

    The correction is split by generalised inverse masses (ball vs. the face's three vertices
    weighted by barycentric coordinates). Coulomb friction in position form (Macklin et al.
    2014, eq. 24-26): the tangential relative displacement of this substep is removed up to
    mu times the normal correction.
    """
    b = wp.tid()
    ip = ball_particle[b]
    wb = inv_mass[ip]
    w = ball_world[b]
    cb = x[ip]
    reach = ball_radius[b] + sheet_half_thickness[w]
    mu = ball_friction[b]
    for f in range(face_start[w], face_start[w] + face_count[w]):
        tri = faces[f]
        x0 = x[tri[0]]
        if wp.length(cb - x0) > reach + face_reach[f]:
            continue
        x1 = x[tri[1]]
        x2 = x[tri[2]]
        bc = closest_point_barycentric(cb, x0, x1, x2)
        p = bc[0] * x0 + bc[1] * x1 + bc[2] * x2
        d = cb - p
        dist = wp.length(d)
        if dist >= reach:
            continue
        n = wp.vec3(0.0)
        if dist > 1.0e-9:
            n = d / dist
        else:
            n = wp.normalize(wp.cross(x1 - x0, x2 - x0))
            if wp.dot(n, x_prev[ip] - p) < 0.0:
                n = -n
        w0 = inv_mass[tri[0]]
        w1 = inv_mass[tri[1]]
        w2 = inv_mass[tri[2]]
        wsum = wb + bc[0] * bc[0] * w0 + bc[1] * bc[1] * w1 + bc[2] * bc[2] * w2
        if wsum == 0.0:
            continue
        pen = reach - dist
        corr = (pen / wsum) * n
        if use_friction != 0:
            rel = (cb - x_prev[ip]) - (bc[0] * (x0 - x_prev[tri[0]]) + bc[1] * (x1 - x_prev[tri[1]])
                                      + bc[2] * (x2 - x_prev[tri[2]]))
            rel_t = rel - wp.dot(rel, n) * n
            lt = wp.length(rel_t)
            if lt > 0.0:
                corr = corr - (wp.min(mu * pen / lt, 1.0) / wsum) * rel_t
        if wb > 0.0:
            wp.atomic_add(delta, ip, wb * corr)
            wp.atomic_add(count, ip, 1.0)
        if w0 > 0.0:
            wp.atomic_sub(delta, tri[0], (bc[0] * w0) * corr)
            wp.atomic_add(count, tri[0], 1.0)
        if w1 > 0.0:
            wp.atomic_sub(delta, tri[1], (bc[1] * w1) * corr)
            wp.atomic_add(count, tri[1], 1.0)
        if w2 > 0.0:
            wp.atomic_sub(delta, tri[2], (bc[2] * w2) * corr)
            wp.atomic_add(count, tri[2], 1.0)


@wp.kernel
def ball_grid_points(x: wp.array(dtype=wp.vec3), ball_particle: wp.array(dtype=int),
                     ball_world: wp.array(dtype=int), world_offset: wp.array(dtype=wp.vec3),
                     points: wp.array(dtype=wp.vec3)):
    """Ball centres moved to a per-world place so that one hash grid serves every world."""
    b = wp.tid()
    points[b] = x[ball_particle[b]] + world_offset[ball_world[b]]


@wp.kernel
def ball_ball_contacts(
    grid: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    ball_particle: wp.array(dtype=int),
    ball_radius: wp.array(dtype=float),
    ball_world: wp.array(dtype=int),
    ball_friction: wp.array(dtype=float),
    query_radius: float,
    use_friction: int,
    delta: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=float),
):
    """Ball-ball contacts from hash-grid neighbours; each ball moves only itself (its share)."""
    b = wp.tid()
    ip = ball_particle[b]
    wi = inv_mass[ip]
    if wi == 0.0:
        return
    w = ball_world[b]
    xi = x[ip]
    query = wp.hash_grid_query(grid, points[b], query_radius)
    other = int(0)
    while wp.hash_grid_query_next(query, other):
        if other == b:
            continue
        if ball_world[other] != w:
            continue
        jp = ball_particle[other]
        d = xi - x[jp]
        dist = wp.length(d)
        reach = ball_radius[b] + ball_radius[other]
        if dist >= reach or dist < 1.0e-12:
            continue
        n = d / dist
        wsum = wi + inv_mass[jp]
        pen = reach - dist
        corr = (pen / wsum) * n
        if use_friction != 0:
            mu = 0.5 * (ball_friction[b] + ball_friction[other])
            rel = (xi - x_prev[ip]) - (x[jp] - x_prev[jp])
            rel_t = rel - wp.dot(rel, n) * n
            lt = wp.length(rel_t)
            if lt > 0.0:
                corr = corr - (wp.min(mu * pen / lt, 1.0) / wsum) * rel_t
        wp.atomic_add(delta, ip, wi * corr)
        wp.atomic_add(count, ip, 1.0)


@wp.kernel
def table_contacts(
    x: wp.array(dtype=wp.vec3),
    x_prev: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    contact_radius: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    table_height: float,
    use_friction: int,
):
    """Particles against the table plane z = table_height (world), with Coulomb friction."""
    i = wp.tid()
    if inv_mass[i] == 0.0:
        return
    xi = x[i]
    pen = table_height + contact_radius[i] - xi[2]
    if pen <= 0.0:
        return
    xi = wp.vec3(xi[0], xi[1], xi[2] + pen)
    if use_friction != 0:
        rel = xi - x_prev[i]
        rel_t = wp.vec3(rel[0], rel[1], 0.0)
        lt = wp.length(rel_t)
        if lt > 0.0:
            xi = xi - wp.min(friction[i] * pen / lt, 1.0) * rel_t
    x[i] = xi


@wp.kernel
def apply_contact_deltas(x: wp.array(dtype=wp.vec3), delta: wp.array(dtype=wp.vec3), count: wp.array(dtype=float)):
    i = wp.tid()
    c = count[i]
    if c > 0.0:
        x[i] = x[i] + delta[i] / c
        delta[i] = wp.vec3(0.0)
        count[i] = 0.0


@wp.kernel
def ball_penetration(
    x: wp.array(dtype=wp.vec3),
    ball_particle: wp.array(dtype=int),
    ball_radius: wp.array(dtype=float),
    ball_world: wp.array(dtype=int),
    faces: wp.array(dtype=wp.vec3i),
    face_start: wp.array(dtype=int),
    face_count: wp.array(dtype=int),
    sheet_half_thickness: wp.array(dtype=float),
    out: wp.array(dtype=float),
):
    """Deepest overlap of each ball with its world's sheet (m; 0 when clear)."""
    b = wp.tid()
    w = ball_world[b]
    cb = x[ball_particle[b]]
    reach = ball_radius[b] + sheet_half_thickness[w]
    deepest = float(0.0)
    for f in range(face_start[w], face_start[w] + face_count[w]):
        tri = faces[f]
        x0 = x[tri[0]]
        x1 = x[tri[1]]
        x2 = x[tri[2]]
        bc = closest_point_barycentric(cb, x0, x1, x2)
        dist = wp.length(cb - (bc[0] * x0 + bc[1] * x1 + bc[2] * x2))
        deepest = wp.max(deepest, reach - dist)
    out[b] = deepest
