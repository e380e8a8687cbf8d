"""Warp kernels of xsim's sheet solver (XPBD, Gauss-Seidel over graph colours).

Element functions (the spring constraint and the signed atan2 dihedral angle with its gradient)
are generic: the solver instantiates them in float32, ``elastic_energy_and_gradient`` in
float64 (or float32) so that the solver's own energy and forces can be checked against the NumPy
reference of ``xsim.hand_models.energy``. The same formulas, in the same order, as there.

Every array is flat over all worlds: a particle, edge, hinge, link, face or ball index is global;
``particle_world`` / ``ball_world`` say which world it belongs to. The functions here are one
element's work (a constraint, a contact, a particle); ``step.py`` runs them colour after colour,
a world to a thread block. No two constraints of one colour share a dynamic vertex, so a colour
writes positions without atomics (Gauss-Seidel between colours, exact parallelism inside one).
Contacts are the exception: they accumulate corrections with atomics and apply their average
(Jacobi), because which balls touch which faces is only known at run time.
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
    # atan2((n1 x n2) . e / |e|, n1 . n2) with both arguments scaled by |e| (no division)
    return wp.atan2(wp.dot(wp.cross(n1, n2), e), wp.length(e) * wp.dot(n1, n2))


@wp.func
def dihedral_gradient(p: Any, q: Any, a: Any, b: Any):
    """d theta / d(p, q, a, b): Bridson et al. 2003's closed form, as in the NumPy reference."""
    e = q - p
    n1 = wp.cross(e, a - p)
    n2 = wp.cross(b - p, e)
    ee = wp.dot(e, e)
    le = wp.sqrt(ee)
    one = type(le)(1.0)
    tiny = type(le)(1.0e-30)
    g_a = -(le / wp.max(wp.dot(n1, n1), tiny)) * n1
    g_b = -(le / wp.max(wp.dot(n2, n2), tiny)) * n2
    inv_ee = one / ee
    ta = wp.dot(a - p, e) * inv_ee
    tb = wp.dot(b - p, e) * inv_ee
    g_p = -(one - ta) * g_a - (one - tb) * g_b
    g_q = -ta * g_a - tb * g_b
    return g_p, g_q, g_a, g_b


@wp.func
def wrap_angle(x: Any):
    """x folded into (-pi, pi]: a hinge folded through pi is the same fold. ``x`` is a difference
    of two angles in (-pi, pi], so one fold of 2 pi suffices (unchanged, bit for bit, inside)."""
    pi = type(x)(3.14159265358979323846)
    if x > pi:
        return x - type(x)(2.0) * pi
    if x <= -pi:
        return x + type(x)(2.0) * pi
    return x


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
# One element of a substep (generic: float64 positions by default, float32 on request; see solver.py)
# ------------------------------------------------------------------------------------------


@wp.func
def predict_at(
    i: int,
    x: Any,
    v: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    particle_world: wp.array(dtype=int),
    gravity: wp.array(dtype=Any),
    mass_damping_per_s: wp.array(dtype=Any),
    target_prev: wp.array(dtype=Any),
    target: wp.array(dtype=Any),
    alpha: Any,
    h: Any,
):
    """Symplectic Euler prediction; kinematic particles (inverse mass 0) follow their target.

    The paper's mass damping -c v (per particle: the sheet's air drag, 0 for balls) is implicit
    (v / (1 + h c)): unconditionally stable."""
    x_prev[i] = x[i]
    if inv_mass[i] > type(h)(0.0):
        w = particle_world[i]
        vi = (v[i] + h * gravity[w]) / (type(h)(1.0) + h * mass_damping_per_s[i])
        v[i] = vi
        x[i] = x[i] + h * vi
    else:
        x[i] = wp.lerp(target_prev[i], target[i], alpha)


@wp.func
def update_velocity_at(i: int, x: Any, x_prev: Any, v: Any, inv_mass: wp.array(dtype=Any), h: Any):
    if inv_mass[i] > type(h)(0.0):
        v[i] = (x[i] - x_prev[i]) / h
    else:
        v[i] = type(v[i])()


@wp.func
def solve_stretch_at(
    t: int,
    lt: int,
    p0: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=Any),
    stiffness: wp.array(dtype=Any),
    lam: Any,
    h: Any,
    keep_spin: int,
):
    """One XPBD update (Macklin et al. 2016, eq. 18) of spring C = |xj - xi| - l0, compliance 1/k_s:
    spring ``t`` (particles ``p0`` + its ends), multiplier ``lam[lt]``."""
    i = p0 + edges[t][0]
    j = p0 + edges[t][1]
    wi = inv_mass[i]
    wj = inv_mass[j]
    wsum = wi + wj
    zero = type(h)(0.0)
    if wsum == zero:
        return
    c, n = spring_value_and_direction(x[i], x[j], rest[t])
    alpha = type(h)(1.0) / (stiffness[t] * h * h)
    dlam = (-c - alpha * lam[lt]) / (wsum + alpha)
    lam[lt] = lam[lt] + dlam
    xi = x[i]
    xj = x[j]
    impulse = dlam * n
    xi1 = xi - wi * impulse
    xj1 = xj + wj * impulse
    if keep_spin != 0:
        xi1, xj1 = pair_without_spin(xi1, xj1, impulse, xi - x_prev[i], xj - x_prev[j], wi, wj)
    if wi > zero:
        x[i] = xi1
    if wj > zero:
        x[j] = xj1


@wp.func
def mass_of(w: Any):
    """1 / w for a free vertex, 0 for a kinematic one (w = 0)."""
    if w > type(w)(0.0):
        return type(w)(1.0) / w
    return type(w)(0.0)


@wp.func
def second_moment(m: Any, r: Any):
    """m r r^T of a point mass at r, its six entries (xx, yy, zz, xy, xz, yz)."""
    mx = m * r[0]
    my = m * r[1]
    return mx * r[0], my * r[1], m * r[2] * r[2], mx * r[1], mx * r[2], my * r[2]


@wp.func
def spin_turn(m0: Any, m1: Any, m2: Any, m3: Any, r0: Any, r1: Any, r2: Any, r3: Any, spin_h: Any,
              spin_reg: Any):
    """The turn theta = -h I^-1 spin (``spin_h`` = h spin) of four point masses at r0..r3 from their centre of mass,
    I = sum m (|r|^2 Id - r r^T) regularised by ``spin_reg`` tr(I) on its diagonal; zero when
    tr(I) = 0. I is symmetric: solved by its adjugate in closed form (no general 3x3 inverse)."""
    a0, b0, c0, d0, e0, f0 = second_moment(m0, r0)
    a1, b1, c1, d1, e1, f1 = second_moment(m1, r1)
    a2, b2, c2, d2, e2, f2 = second_moment(m2, r2)
    a3, b3, c3, d3, e3, f3 = second_moment(m3, r3)
    sxx = a0 + a1 + a2 + a3
    syy = b0 + b1 + b2 + b3
    szz = c0 + c1 + c2 + c3
    tr_s = sxx + syy + szz  # tr(I) = 2 tr(S)
    if tr_s <= type(spin_reg)(0.0):
        return type(spin_h)()
    reg = spin_reg * (tr_s + tr_s)
    # I = tr(S) Id - S, entries [[a, b, c], [b, d, e], [c, e, f]]
    a = tr_s - sxx + reg
    d = tr_s - syy + reg
    f = tr_s - szz + reg
    b = -(d0 + d1 + d2 + d3)
    c = -(e0 + e1 + e2 + e3)
    e = -(f0 + f1 + f2 + f3)
    k00 = d * f - e * e
    k01 = c * e - b * f
    k02 = b * e - c * d
    k11 = a * f - c * c
    k12 = b * c - a * e
    k22 = a * d - b * b
    s = type(spin_reg)(-1.0) / (a * k00 + b * k01 + c * k02)
    return limit_turn(type(spin_h)(s * (k00 * spin_h[0] + k01 * spin_h[1] + k02 * spin_h[2]),
                                   s * (k01 * spin_h[0] + k11 * spin_h[1] + k12 * spin_h[2]),
                                   s * (k02 * spin_h[0] + k12 * spin_h[1] + k22 * spin_h[2])))


@wp.func
def limit_turn(theta: Any):
    """The spin correction's turn (rad), at most 0.01 rad: it cancels a second-order error,
    normally ~1e-6 rad per update; a larger one (nearly collinear free vertices, or a sheet
    crushed against a wall) is no longer a small correction, and unlimited (measured: 30-170 mm
    moves in one sweep) it blew up scoops."""
    cap = type(theta[0])(1.0e-2)
    if wp.dot(theta, theta) > cap * cap:  # the square root only for a turn that is capped
        return theta * (cap / wp.length(theta))
    return theta


@wp.func
def pair_without_spin(xi1: Any, xj1: Any, impulse: Any, di: Any, dj: Any, wi: Any, wj: Any):
    """The updated pair (xi1, xj1) turned rigidly about its centre of mass so that the update
    adds no angular momentum (see ``solve_bending_at``): the update moved i by -w_i ``impulse``
    and j by +w_j ``impulse``, so it added impulse x (v_j - v_i) with v = d / h, d = x - x_prev
    before the update (``di``, ``dj``).

    A pair's inertia about its centre is mu r^2 across the line (1 / mu = w_i + w_j) and 0
    along it, where the error has no component: the turn -h I^-1 (impulse x (d_j - d_i)) / h is
    closed-form (h cancels), no 3x3 inverse; the centre of mass is (w_j x_i + w_i x_j) / (w_i + w_j)."""
    zero = type(wi)(0.0)
    if wi == zero or wj == zero:
        return xi1, xj1
    spin = wp.cross(impulse, dj - di)
    r = xj1 - xi1
    r2 = wp.dot(r, r)
    if r2 <= zero:
        return xi1, xj1
    inv_r2 = type(wi)(1.0) / r2
    across = spin - (wp.dot(spin, r) * inv_r2) * r
    wsum = wi + wj
    theta = limit_turn(across * (-wsum * inv_r2))
    centre = (wj * xi1 + wi * xj1) * (type(wi)(1.0) / wsum)
    return xi1 + wp.cross(theta, xi1 - centre), xj1 + wp.cross(theta, xj1 - centre)


@wp.func
def solve_bending_at(
    t: int,
    lt: int,
    p0: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    hinges: wp.array(dtype=wp.vec4i),
    rest_angle: wp.array(dtype=Any),
    stiffness: wp.array(dtype=Any),
    lam: Any,
    h: Any,
    keep_spin: int,
    spin_reg: Any,
):
    """One XPBD update of the dihedral constraint C = theta - theta0, compliance 1/k_b (hinge ``t``
    on particles ``p0`` + its vertices, multiplier ``lam[lt]``)."""
    hv = hinges[t] + wp.vec4i(p0, p0, p0, p0)
    p = x[hv[0]]
    q = x[hv[1]]
    a = x[hv[2]]
    b = x[hv[3]]
    w0 = inv_mass[hv[0]]
    w1 = inv_mass[hv[1]]
    w2 = inv_mass[hv[2]]
    w3 = inv_mass[hv[3]]
    zero = type(h)(0.0)
    c = wrap_angle(dihedral_angle(p, q, a, b) - rest_angle[t])
    g0, g1, g2, g3 = dihedral_gradient(p, q, a, b)
    wgrad = w0 * wp.dot(g0, g0) + w1 * wp.dot(g1, g1) + w2 * wp.dot(g2, g2) + w3 * wp.dot(g3, g3)
    if wgrad == zero:
        return
    alpha = type(h)(1.0) / (stiffness[t] * h * h)
    dlam = (-c - alpha * lam[lt]) / (wgrad + alpha)
    lam[lt] = lam[lt] + dlam
    p1 = p + (w0 * dlam) * g0
    q1 = q + (w1 * dlam) * g1
    a1 = a + (w2 * dlam) * g2
    b1 = b + (w3 * dlam) * g3
    f0 = wp.where(w0 > zero, type(h)(1.0), zero)  # 1 for a free vertex, 0 for a kinematic one
    f1 = wp.where(w1 > zero, type(h)(1.0), zero)
    f2 = wp.where(w2 > zero, type(h)(1.0), zero)
    f3 = wp.where(w3 > zero, type(h)(1.0), zero)
    if keep_spin != 0 and f0 + f1 + f2 + f3 > type(h)(2.5):
        # The update conserves angular momentum only to first order: it adds
        # dlam sum_free g_i x v_i (v = (x - x_prev) / h before the update), which a stiff hinge
        # turns into a steady spurious torque on the free spin of a cone held at one point.
        # Cancel it with a rigid rotation of the hinge's free vertices about their centre of
        # mass (their linear momentum is unchanged; so is the angle when all four are free).
        # At most one vertex may be kinematic: a point hold (the apex) takes no torque about
        # axes through it, so the spin error stays spurious; a hinge with two held vertices
        # (an edge on the grip) is held against turning. (An earlier version corrected every
        # hinge: it inverted a one-free-vertex "inertia" of rounding noise, which blew up every
        # float64 gripped sheet within one step, the former "float64 contact bug", and turned
        # two free vertices against the springs, which blew up scoops of bowl-big.)
        # h times the spin (h cancels in the turn -h I^-1 spin)
        spin = dlam * (f0 * wp.cross(g0, p - x_prev[hv[0]]) + f1 * wp.cross(g1, q - x_prev[hv[1]])
                       + f2 * wp.cross(g2, a - x_prev[hv[2]]) + f3 * wp.cross(g3, b - x_prev[hv[3]]))
        m0 = zero
        m1 = zero
        m2 = zero
        m3 = zero
        if f0 + f1 + f2 + f3 > type(h)(3.5):  # all four free (most hinges): one division for the four masses
            w01 = w0 * w1
            w23 = w2 * w3
            r = type(h)(1.0) / (w01 * w23)
            m0 = w1 * w23 * r
            m1 = w0 * w23 * r
            m2 = w3 * w01 * r
            m3 = w2 * w01 * r
        else:
            m0 = mass_of(w0)
            m1 = mass_of(w1)
            m2 = mass_of(w2)
            m3 = mass_of(w3)
        msum = m0 + m1 + m2 + m3
        centre = (m0 * p1 + m1 * q1 + m2 * a1 + m3 * b1) * (type(h)(1.0) / msum)
        # Regularised (relative ``spin_reg``: 1e-6 in float64, 1e-3 in float32) for free
        # vertices on one line.
        theta = spin_turn(m0, m1, m2, m3, p1 - centre, q1 - centre, a1 - centre, b1 - centre, spin, spin_reg)
        p1 = p1 + wp.cross(theta, p1 - centre) * f0
        q1 = q1 + wp.cross(theta, q1 - centre) * f1
        a1 = a1 + wp.cross(theta, a1 - centre) * f2
        b1 = b1 + wp.cross(theta, b1 - centre) * f3
    if w0 > zero:
        x[hv[0]] = p1
    if w1 > zero:
        x[hv[1]] = q1
    if w2 > zero:
        x[hv[2]] = a1
    if w3 > zero:
        x[hv[3]] = b1


@wp.func
def damp_stretch_at(
    t: int,
    p0: int,
    x: Any,
    v: Any,
    inv_mass: wp.array(dtype=Any),
    edges: wp.array(dtype=wp.vec2i),
    stiffness: wp.array(dtype=Any),
    damping_s: wp.array(dtype=Any),
    h: Any,
):
    """Rayleigh damping force -damping_s k grad C (grad C . v) of one spring, implicit in v.

    Minimises 1/2 dv^T M dv + h/2 beta (grad C . (v + dv))^2 with beta = damping_s k: the
    relative velocity along the spring is divided by 1 + h beta sum w |grad C|^2. A split
    step after the position solve, so that damping never slows the constraints' convergence.
    """
    i = p0 + edges[t][0]
    j = p0 + edges[t][1]
    wi = inv_mass[i]
    wj = inv_mass[j]
    wsum = wi + wj
    zero = type(h)(0.0)
    if wsum == zero:
        return
    c, n = spring_value_and_direction(x[i], x[j], zero)
    hb = h * damping_s[t] * stiffness[t]
    mu = hb * wp.dot(n, v[j] - v[i]) / (type(h)(1.0) + hb * wsum)
    if wi > zero:
        v[i] = v[i] + (wi * mu) * n
    if wj > zero:
        v[j] = v[j] - (wj * mu) * n


@wp.func
def damp_bending_at(
    t: int,
    p0: int,
    x: Any,
    v: Any,
    inv_mass: wp.array(dtype=Any),
    hinges: wp.array(dtype=wp.vec4i),
    stiffness: wp.array(dtype=Any),
    damping_s: wp.array(dtype=Any),
    h: Any,
):
    """Rayleigh damping of one hinge, implicit in v (as ``damp_stretch_at``, with grad theta)."""
    hv = hinges[t] + wp.vec4i(p0, p0, p0, p0)
    w0 = inv_mass[hv[0]]
    w1 = inv_mass[hv[1]]
    w2 = inv_mass[hv[2]]
    w3 = inv_mass[hv[3]]
    zero = type(h)(0.0)
    g0, g1, g2, g3 = dihedral_gradient(x[hv[0]], x[hv[1]], x[hv[2]], x[hv[3]])
    wgrad = w0 * wp.dot(g0, g0) + w1 * wp.dot(g1, g1) + w2 * wp.dot(g2, g2) + w3 * wp.dot(g3, g3)
    if wgrad == zero:
        return
    hb = h * damping_s[t] * stiffness[t]
    rate = wp.dot(g0, v[hv[0]]) + wp.dot(g1, v[hv[1]]) + wp.dot(g2, v[hv[2]]) + wp.dot(g3, v[hv[3]])
    mu = hb * rate / (type(h)(1.0) + hb * wgrad)
    if w0 > zero:
        v[hv[0]] = v[hv[0]] - (w0 * mu) * g0
    if w1 > zero:
        v[hv[1]] = v[hv[1]] - (w1 * mu) * g1
    if w2 > zero:
        v[hv[2]] = v[hv[2]] - (w2 * mu) * g2
    if w3 > zero:
        v[hv[3]] = v[hv[3]] - (w3 * mu) * g3


@wp.func
def shrink_link_gap_at(l: int, gap: wp.array(dtype=Any), active: wp.array(dtype=int), close_speed: Any, h: Any):
    """Active links close at ``close_speed`` (m/s) until their allowed gap is zero."""
    if active[l] != 0:
        gap[l] = wp.max(gap[l] - close_speed * h, type(h)(0.0))


@wp.func
def solve_link_at(
    l: int,
    x: Any,
    inv_mass: wp.array(dtype=Any),
    links: wp.array(dtype=wp.vec2i),
    gap: wp.array(dtype=Any),
    active: wp.array(dtype=int),
):
    """Roll links: hard constraints |xj - xi| <= gap (gap -> 0: the pair coincides).

    The links of one stage share no vertex, so they run in one launch without atomics.
    """
    if active[l] == 0:
        return
    i = links[l][0]
    j = links[l][1]
    wi = inv_mass[i]
    wj = inv_mass[j]
    wsum = wi + wj
    zero = type(wsum)(0.0)
    if wsum == zero:
        return
    d = x[j] - x[i]
    length = wp.length(d)
    g = gap[l]
    if length <= g:
        return
    corr = d * ((length - g) / length)
    xi = x[i]
    xj = x[j]
    # No spin correction here: a closed link's pair coincides, and a pair at one point cannot be
    # turned (its angular-momentum error, measured, is negligible next to the hinges').
    xi1 = xi + (wi / wsum) * corr
    xj1 = xj - (wj / wsum) * corr
    if wi > zero:
        x[i] = xi1
    if wj > zero:
        x[j] = xj1


# ------------------------------------------------------------------------------------------
# Contacts. Ball-sheet and ball-ball: Jacobi (accumulate with atomics, apply the average).
# Table and container: each particle against static geometry, written in place.
# ------------------------------------------------------------------------------------------


@wp.func
def closest_point_barycentric(p: Any, a: Any, b: Any, c: Any):
    """Barycentric weights of the point of triangle abc closest to p (Ericson 2005, 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    zero = type(d1)(0.0)
    one = type(d1)(1.0)
    if d1 <= zero and d2 <= zero:
        return type(p)(one, zero, zero)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= zero and d4 <= d3:
        return type(p)(zero, one, zero)
    vc = d1 * d4 - d3 * d2
    if vc <= zero and d1 >= zero and d3 <= zero:
        s = d1 / (d1 - d3)
        return type(p)(one - s, s, zero)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= zero and d5 <= d6:
        return type(p)(zero, zero, one)
    vb = d5 * d2 - d1 * d6
    if vb <= zero and d2 >= zero and d6 <= zero:
        s = d2 / (d2 - d6)
        return type(p)(one - s, zero, s)
    va = d3 * d6 - d5 * d4
    if va <= zero and (d4 - d3) >= zero and (d5 - d6) >= zero:
        s = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return type(p)(zero, one - s, s)
    denom = one / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return type(p)(one - v - w, v, w)


@wp.func
def push_point_from_face(
    ip: int,
    tri: wp.vec3i,
    bc: Any,
    n: Any,
    pen: Any,
    mu: Any,
    use_friction: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    delta: Any,
    count: Any,
):
    """Point ip pushed ``pen`` along n off the point of face ``tri`` at barycentric bc (Jacobi
    accumulation into delta / count): the correction split by generalised inverse masses (the
    point vs. the face's vertices weighted by bc), with Coulomb friction in position form (Macklin
    et al. 2014, eq. 24-26): the tangential relative displacement of this substep is removed up
    to mu times the normal correction."""
    zero = type(pen)(0.0)
    one = type(pen)(1.0)
    wb = inv_mass[ip]
    w0 = inv_mass[tri[0]]
    w1 = inv_mass[tri[1]]
    w2 = inv_mass[tri[2]]
    wsum = wb + bc[0] * bc[0] * w0 + bc[1] * bc[1] * w1 + bc[2] * bc[2] * w2
    if wsum == zero:
        return
    corr = (pen / wsum) * n
    if use_friction != 0:
        rel = (x[ip] - x_prev[ip]) - (bc[0] * (x[tri[0]] - x_prev[tri[0]]) + bc[1] * (x[tri[1]] - x_prev[tri[1]])
                                      + bc[2] * (x[tri[2]] - x_prev[tri[2]]))
        rel_t = rel - wp.dot(rel, n) * n
        lt = wp.length(rel_t)
        if lt > zero:
            corr = corr - (wp.min(mu * pen / lt, one) / wsum) * rel_t
    # (a - b and a + (-b) are the same float: the face's shares are added negated)
    if wb > zero:
        wp.atomic_add(delta, ip, wb * corr)
        wp.atomic_add(count, ip, one)
    if w0 > zero:
        wp.atomic_add(delta, tri[0], -((bc[0] * w0) * corr))
        wp.atomic_add(count, tri[0], one)
    if w1 > zero:
        wp.atomic_add(delta, tri[1], -((bc[1] * w1) * corr))
        wp.atomic_add(count, tri[1], one)
    if w2 > zero:
        wp.atomic_add(delta, tri[2], -((bc[2] * w2) * corr))
        wp.atomic_add(count, tri[2], one)


@wp.func
def face_is_clear(ball: Any, reach: Any, x0: Any, face_reach: Any):
    """Whether a ball at ``ball`` (reach: radius + half thickness) is clear of a face whose first
    vertex is at ``x0`` and whose other vertices lie within ``face_reach`` of it."""
    return wp.length(ball - x0) > reach + face_reach


@wp.func
def ball_face_contact_at(
    b: int,
    f: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    ball_particle: wp.array(dtype=int),
    ball_radius: wp.array(dtype=Any),
    ball_world: wp.array(dtype=int),
    ball_friction: wp.array(dtype=Any),
    faces: wp.array(dtype=wp.vec3i),
    face_reach: wp.array(dtype=Any),
    sheet_half_thickness: wp.array(dtype=Any),
    use_friction: int,
    delta: Any,
    count: Any,
):
    """Ball b against face f of its world's sheet: pushed apart along the closest-point normal.

    The correction is split by generalised inverse masses (ball vs. the face's three vertices
    weighted by barycentric coordinates). Coulomb friction in position form (Macklin et al.
    2014, eq. 24-26): the tangential relative displacement of this substep is removed up to
    mu times the normal correction. Accumulated (Jacobi): positions are not written here.
    """
    ip = ball_particle[b]
    w = ball_world[b]
    cb = x[ip]
    reach = ball_radius[b] + sheet_half_thickness[w]
    mu = ball_friction[b]
    zero = type(reach)(0.0)
    tri = faces[f]
    x0 = x[tri[0]]
    if face_is_clear(cb, reach, x0, face_reach[f]):
        return
    x1 = x[tri[1]]
    x2 = x[tri[2]]
    bc = closest_point_barycentric(cb, x0, x1, x2)
    p = bc[0] * x0 + bc[1] * x1 + bc[2] * x2
    d = cb - p
    dist = wp.length(d)
    if dist >= reach:
        return
    n = type(d)()
    if dist > type(reach)(1.0e-9):
        n = d / dist
    else:
        n = wp.normalize(wp.cross(x1 - x0, x2 - x0))
        if wp.dot(n, x_prev[ip] - p) < zero:
            n = -n
    push_point_from_face(ip, tri, bc, n, reach - dist, mu, use_friction, x, x_prev, inv_mass, delta, count)


@wp.func
def is_partner(i: int, v: int, partner_start: wp.array(dtype=int), partners: wp.array(dtype=int)):
    for k in range(partner_start[i], partner_start[i + 1]):
        if partners[k] == v:
            return True
    return False


@wp.func
def sheet_self_contacts_at(
    t: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    self_particles: wp.array(dtype=int),
    particle_world: wp.array(dtype=int),
    particle_friction: wp.array(dtype=Any),
    faces: wp.array(dtype=wp.vec3i),
    face_start: wp.array(dtype=int),
    self_face_count: wp.array(dtype=int),
    face_reach: wp.array(dtype=Any),
    sheet_half_thickness: wp.array(dtype=Any),
    partner_start: wp.array(dtype=int),
    partners: wp.array(dtype=int),
    use_friction: int,
    delta: Any,
    count: Any,
):
    """A sheet vertex against every face of its own sheet but the faces around it and around its
    roll-link partners: the mid-surfaces are kept a thickness apart (vertex-face, Jacobi).

    The side is the one the vertex was on at the substep's start (measured against the same
    face point then), so a vertex that crossed a face within one substep is put back, not pushed
    on through. Corrections are split by generalised inverse masses as for balls, with Coulomb
    friction in position form where the scene has friction.
    """
    i = self_particles[t]
    w = particle_world[i]
    xi = x[i]
    reach = type(xi[0])(2.0) * sheet_half_thickness[w]
    mu = particle_friction[i]
    zero = type(reach)(0.0)
    for f in range(face_start[w], face_start[w] + self_face_count[w]):
        tri = faces[f]
        if tri[0] == i or tri[1] == i or tri[2] == i:
            continue
        x0 = x[tri[0]]
        if wp.length(xi - x0) > reach + face_reach[f]:
            continue
        if is_partner(i, tri[0], partner_start, partners) or is_partner(i, tri[1], partner_start, partners) \
                or is_partner(i, tri[2], partner_start, partners):
            continue
        x1 = x[tri[1]]
        x2 = x[tri[2]]
        bc = closest_point_barycentric(xi, x0, x1, x2)
        p = bc[0] * x0 + bc[1] * x1 + bc[2] * x2
        nf = wp.cross(x1 - x0, x2 - x0)
        if wp.length(nf) == zero:
            continue
        nf = wp.normalize(nf)
        p_prev = bc[0] * x_prev[tri[0]] + bc[1] * x_prev[tri[1]] + bc[2] * x_prev[tri[2]]
        side = wp.dot(nf, x_prev[i] - p_prev)
        n = nf
        if side < zero:
            n = -nf
        sd = wp.dot(n, xi - p)  # signed distance on the vertex's own side
        dist = wp.length(xi - p)
        # on its side and a thickness away (beside the face or above it); or too far to have
        # crossed within a substep
        if sd >= reach or (sd > zero and dist >= reach) or dist >= type(reach)(4.0) * reach:
            continue
        push_point_from_face(i, tri, bc, n, reach - sd, mu, use_friction, x, x_prev, inv_mass, delta, count)


@wp.func
def ball_pair_push(xi: Any, xpi: Any, wi: Any, ri: Any, mui: Any, xj: Any, xpj: Any, wj: Any, rj: Any, muj: Any,
                   use_friction: int):
    """Ball i's share of the push apart from ball j (zero when clear), with Coulomb friction."""
    zero = type(wi)(0.0)
    one = type(wi)(1.0)
    d = xi - xj
    dist = wp.length(d)
    reach = ri + rj
    corr = type(d)()
    if dist >= reach or dist < type(wi)(1.0e-12):
        return corr, zero
    n = d / dist
    wsum = wi + wj
    pen = reach - dist
    corr = (pen / wsum) * n
    if use_friction != 0:
        mu = type(wi)(0.5) * (mui + muj)
        rel = (xi - xpi) - (xj - xpj)
        rel_t = rel - wp.dot(rel, n) * n
        lt = wp.length(rel_t)
        if lt > zero:
            corr = corr - (wp.min(mu * pen / lt, one) / wsum) * rel_t
    return wi * corr, one


@wp.func
def add_ball_pair(b: int, other: int, ip: int, wi: Any, x: Any, x_prev: Any,
                  inv_mass: wp.array(dtype=Any), ball_particle: wp.array(dtype=int), ball_radius: wp.array(dtype=Any),
                  ball_friction: wp.array(dtype=Any), use_friction: int, delta: Any, count: Any):
    """Accumulate ball b's share of its push from ball ``other`` (both kernels below)."""
    jp = ball_particle[other]
    push, hit = ball_pair_push(x[ip], x_prev[ip], wi, ball_radius[b], ball_friction[b], x[jp],
                               x_prev[jp], inv_mass[jp], ball_radius[other], ball_friction[other], use_friction)
    if hit > type(wi)(0.0):
        wp.atomic_add(delta, ip, push)
        wp.atomic_add(count, ip, hit)


@wp.func
def ball_neighbours_at(
    b: int,
    x: Any,
    ball_particle: wp.array(dtype=int),
    ball_world: wp.array(dtype=int),
    world_ball_start: wp.array(dtype=int),
    world_ball_count: wp.array(dtype=int),
    reach: Any,
    neighbours: wp.array(dtype=int),
    neighbour_count: wp.array(dtype=int),
    capacity: int,
    origin: Any,
):
    """The balls of b's world within ``reach`` of it (centre to centre), in index order, into
    ``neighbours[b * capacity ...]``, and b's centre then into ``origin[b]``: a world's broad
    phase. ``capacity`` is the most balls a world has, less one, so no list can overflow."""
    xb = x[ball_particle[b]]
    origin[b] = xb
    w = ball_world[b]
    r2 = reach * reach
    n = int(0)
    for other in range(world_ball_start[w], world_ball_start[w] + world_ball_count[w]):
        if other != b:
            d = x[ball_particle[other]] - xb
            if wp.dot(d, d) <= r2:
                neighbours[b * capacity + n] = other
                n += 1
    neighbour_count[b] = n


@wp.func
def ball_moved_at(b: int, x: Any, ball_particle: wp.array(dtype=int), origin: Any, slack: Any,
                  stale: wp.array(dtype=int), w: int):
    """Marks world w's lists stale when ball b is more than ``slack`` from where its list was made
    (``ball_neighbours_at``). With reach = 2 r_max + 2 slack, a list then still holds every ball
    that can touch b: two balls that touch are within 2 r_max, so they were within reach when the
    lists were made."""
    d = x[ball_particle[b]] - origin[b]
    if wp.dot(d, d) > slack * slack:
        stale[w] = 1


@wp.func
def ball_ball_contacts_at(
    b: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    ball_particle: wp.array(dtype=int),
    ball_radius: wp.array(dtype=Any),
    ball_friction: wp.array(dtype=Any),
    neighbours: wp.array(dtype=int),
    neighbour_count: wp.array(dtype=int),
    capacity: int,
    use_friction: int,
    delta: Any,
    count: Any,
):
    """Ball b's contacts with its listed neighbours (``ball_neighbours_at``), in index order: the
    same sums as a test against every other ball of its world (a ball beyond the list's reach
    adds nothing), and the same in a batch as alone. Each ball moves only itself (its share)."""
    ip = ball_particle[b]
    wi = inv_mass[ip]
    if wi == type(wi)(0.0):
        return
    for k in range(neighbour_count[b]):
        add_ball_pair(b, neighbours[b * capacity + k], ip, wi, x, x_prev, inv_mass, ball_particle, ball_radius,
                      ball_friction, use_friction, delta, count)


@wp.func
def static_contact(xi: Any, xp: Any, n: Any, pen: Any, mu: Any, use_friction: int):
    """xi pushed out by ``pen`` along the unit normal n, Coulomb friction against a static body:
    the tangential displacement of this substep is removed up to mu times the push."""
    x_new = xi + pen * n
    if use_friction != 0:
        rel = x_new - xp
        rel_t = rel - wp.dot(rel, n) * n
        lt = wp.length(rel_t)
        if lt > type(pen)(0.0):
            x_new = x_new - wp.min(mu * pen / lt, type(pen)(1.0)) * rel_t
    return x_new


@wp.func
def table_contacts_at(
    i: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    contact_radius: wp.array(dtype=Any),
    friction: wp.array(dtype=Any),
    table_height: Any,
    use_friction: int,
):
    """Particles against the table plane z = table_height (world), with Coulomb friction."""
    zero = type(table_height)(0.0)
    if inv_mass[i] == zero:
        return
    xi = x[i]
    pen = table_height + contact_radius[i] - xi[2]
    if pen <= zero:
        return
    up = type(xi)(zero, zero, type(table_height)(1.0))
    x[i] = static_contact(xi, x_prev[i], up, pen, friction[i], use_friction)


@wp.struct
class DistanceGrid:
    """Each world's container beyond its mesh. A lower bound on the signed distance to it
    (outside the wall material positive): the signed distance at cell centres, float32, C order;
    a world with zero ``dims`` has none; beyond a world's grid the container is at least
    ``margin`` away. And, for a solid of revolution about the world's z axis, its cross-section
    (``Container.section``): ``section_points[section_start[w] : ... + section_count[w]]``, a
    closed counter-clockwise polygon in (radius, z); count 0: the mesh is queried instead."""

    origin: wp.array(dtype=wp.vec3)  # (W,) the first cell's corner
    dims: wp.array(dtype=wp.vec3i)  # (W,)
    start: wp.array(dtype=int)  # (W,) offset into values
    values: wp.array(dtype=float)
    cell: float
    margin: float
    section_start: wp.array(dtype=int)  # (W,)
    section_count: wp.array(dtype=int)  # (W,)
    section_points: wp.array(dtype=wp.vec2)


@wp.func
def section_distance(points: wp.array(dtype=wp.vec2), s0: int, n: int, p: wp.vec3):
    """Signed distance from p to the solid of revolution of a closed counter-clockwise (radius, z)
    polygon (outside the material positive) and the outward normal there: the nearest point of
    the section's edges in p's half-plane, inside by the crossing count of a ray towards +radius."""
    rho = wp.sqrt(p[0] * p[0] + p[1] * p[1])
    q = wp.vec2(rho, p[2])
    best = float(1.0e30)
    nearest = wp.vec2()
    edge = wp.vec2(1.0, 0.0)
    crossings = int(0)
    for k in range(n):
        a = points[s0 + k]
        b = points[s0 + (k + 1) % n]
        ab = b - a
        t = wp.clamp(wp.dot(q - a, ab) / wp.max(wp.dot(ab, ab), 1.0e-30), 0.0, 1.0)
        c = a + t * ab
        d2 = wp.length_sq(q - c)
        if d2 < best:
            best = d2
            nearest = c
            edge = ab
        if (a[1] > q[1]) != (b[1] > q[1]):
            if q[0] < a[0] + (q[1] - a[1]) * ab[0] / ab[1]:
                crossings += 1
    dist = wp.sqrt(best)
    sign = float(1.0)
    if crossings % 2 == 1:
        sign = -1.0
    n2 = (q - nearest) * (sign / wp.max(dist, 1.0e-30))
    if dist <= 1.0e-7:  # on the wall: the edge's outward normal (counter-clockwise)
        n2 = wp.normalize(wp.vec2(edge[1], -edge[0]))
    er = wp.vec2(1.0, 0.0)
    if rho > 1.0e-9:
        er = wp.vec2(p[0] / rho, p[1] / rho)
    return sign * dist, wp.vec3(n2[0] * er[0], n2[0] * er[1], n2[1])


@wp.func
def container_distance(mesh: wp.uint64, grid: DistanceGrid, w: int, p: wp.vec3, max_dist: float):
    """(found, signed distance, outward normal) of p against world w's container: its section
    where it has one (exact for the solid of revolution), else the mesh within ``max_dist``."""
    n = grid.section_count[w]
    if n > 0:
        sd, normal = section_distance(grid.section_points, grid.section_start[w], n, p)
        return True, sd, normal
    q = wp.mesh_query_point_sign_normal(mesh, p, max_dist)
    if not q.result:
        return False, 0.0, wp.vec3()
    d = p - wp.mesh_eval_position(mesh, q.face, q.u, q.v)
    dist = wp.length(d)
    normal = wp.mesh_eval_face_normal(mesh, q.face)
    if dist > 1.0e-7:
        normal = d / dist * q.sign  # outward: away from the wall's material
    return True, q.sign * dist, normal


@wp.func
def container_is_far(grid: DistanceGrid, w: int, p: wp.vec3, reach: float):
    """True where the container is certainly farther than ``reach`` from p (then no contact)."""
    dims = grid.dims[w]
    if dims[0] == 0:
        return False
    q = (p - grid.origin[w]) / grid.cell
    i = int(wp.floor(q[0]))
    j = int(wp.floor(q[1]))
    k = int(wp.floor(q[2]))
    if i < 0 or j < 0 or k < 0 or i >= dims[0] or j >= dims[1] or k >= dims[2]:
        return reach < grid.margin
    # p lies within half a cell diagonal of its cell's centre, and a distance is 1-Lipschitz
    half_diagonal = 0.8660254 * grid.cell
    return grid.values[grid.start[w] + (i * dims[1] + j) * dims[2] + k] - half_diagonal > reach


@wp.kernel
def container_distance_grid(mesh: wp.uint64, section: wp.array(dtype=wp.vec2), section_count: int, origin: wp.vec3,
                            dims: wp.vec3i, cell: float, max_dist: float, values: wp.array(dtype=float)):
    """Signed distance (the contact query's own, outside the material positive) at each cell centre;
    ``max_dist`` where the wall is farther (the section, where the container has one)."""
    t = wp.tid()
    k = t % dims[2]
    j = (t // dims[2]) % dims[1]
    i = t // (dims[1] * dims[2])
    c = origin + cell * wp.vec3(float(i) + 0.5, float(j) + 0.5, float(k) + 0.5)
    values[t] = max_dist
    if section_count > 0:
        sd, normal = section_distance(section, 0, section_count, c)
        values[t] = wp.min(sd, max_dist)
        return
    q = wp.mesh_query_point_sign_normal(mesh, c, max_dist)
    if q.result:
        values[t] = q.sign * wp.length(c - wp.mesh_eval_position(mesh, q.face, q.u, q.v))


@wp.func
def container_contacts_at(
    i: int,
    x: Any,
    x_prev: Any,
    inv_mass: wp.array(dtype=Any),
    particle_world: wp.array(dtype=int),
    contact_radius: wp.array(dtype=Any),
    friction: wp.array(dtype=Any),
    world_mesh: wp.array(dtype=wp.uint64),
    grid: DistanceGrid,
    max_dist: float,
    use_friction: int,
):
    """Particles (balls and sheet vertices) against their world's container, a closed
    ``wp.Mesh`` (outward normals): the signed distance to the wall is kept >= the particle's
    contact radius. The query runs in float32 (the mesh's precision); the push in x's type.
    Particles that the distance grid puts farther than their radius skip the query: it would
    find no contact there (1 um of slack covers the query's float32 rounding)."""
    r = contact_radius[i]
    zero = type(r)(0.0)
    if inv_mass[i] == zero:
        return
    w = particle_world[i]
    mesh = world_mesh[w]
    if mesh == wp.uint64(0):
        return
    xi = x[i]
    p = wp.vec3f(xi)
    if container_is_far(grid, w, p, float(r) + 1.0e-6):
        return
    found, sd, n32 = container_distance(mesh, grid, w, p, max_dist)
    if not found:
        return
    pen = r - type(r)(sd)
    if pen <= zero:
        return
    x[i] = static_contact(xi, x_prev[i], type(xi)(n32), pen, friction[i], use_friction)


@wp.func
def apply_contact_delta_at(i: int, x: Any, delta: Any, count: Any):
    """The Jacobi average of particle i's accumulated contact corrections, then the accumulators
    cleared."""
    c = count[i]
    zero = type(c)(0.0)
    if c > zero:
        x[i] = x[i] + delta[i] / c
        delta[i] = type(delta[i])()
        count[i] = zero


@wp.kernel
def ball_penetration(
    x: wp.array(dtype=Any),
    ball_particle: wp.array(dtype=int),
    ball_radius: wp.array(dtype=Any),
    ball_world: wp.array(dtype=int),
    faces: wp.array(dtype=wp.vec3i),
    face_start: wp.array(dtype=int),
    face_count: wp.array(dtype=int),
    sheet_half_thickness: wp.array(dtype=Any),
    out: wp.array(dtype=Any),
):
    """Deepest overlap of each ball with its world's sheet (m; 0 when clear)."""
    b = wp.tid()
    w = ball_world[b]
    cb = x[ball_particle[b]]
    reach = ball_radius[b] + sheet_half_thickness[w]
    deepest = type(reach)(0.0)
    for f in range(face_start[w], face_start[w] + face_count[w]):
        tri = faces[f]
        x0 = x[tri[0]]
        x1 = x[tri[1]]
        x2 = x[tri[2]]
        bc = closest_point_barycentric(cb, x0, x1, x2)
        dist = wp.length(cb - (bc[0] * x0 + bc[1] * x1 + bc[2] * x2))
        deepest = wp.max(deepest, reach - dist)
    out[b] = deepest


@wp.kernel
def container_penetration(
    x: wp.array(dtype=Any),
    particle_world: wp.array(dtype=int),
    contact_radius: wp.array(dtype=Any),
    world_mesh: wp.array(dtype=wp.uint64),
    grid: DistanceGrid,
    max_dist: float,
    out: wp.array(dtype=Any),
):
    """Overlap of each particle with its world's container (m; 0 when clear or no container)."""
    i = wp.tid()
    r = contact_radius[i]
    out[i] = type(r)(0.0)
    w = particle_world[i]
    mesh = world_mesh[w]
    if mesh == wp.uint64(0):
        return
    found, sd, normal = container_distance(mesh, grid, w, wp.vec3f(x[i]), max_dist)
    if found:
        out[i] = wp.max(r - type(r)(sd), type(r)(0.0))
