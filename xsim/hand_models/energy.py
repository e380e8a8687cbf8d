"""The reference elastic energy of the sheet, the paper's eq. (2), in NumPy (float64).

    E(x) = 1/2 sum_edges k_s (|x_i - x_j| - l_ij0)^2 + 1/2 sum_hinges k_b (theta_pq - theta_pq0)^2

theta is the signed dihedral angle of hinge (p, q, a, b) (faces (p, q, a) and (q, p, b)),
computed with atan2 so that it is well defined for a flat sheet (acos is not differentiable at 0).
Any backend's state can be scored with ``reference_energy``; ``reference_hessian`` gives its
exact second derivative as a sparse matrix (the static backend's Newton solver uses it).
"""

from __future__ import annotations

import numpy as np

from .material import SheetParameters

__all__ = ["element_dofs", "hessian_blocks", "reference_energy", "reference_energy_and_gradient", "reference_hessian"]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (n, 3) arrays (np.cross is several times slower at this size)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=1)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def _frames(x: np.ndarray, hinges: np.ndarray):
    """Per hinge: p, hinge edge e = q - p, w1 = a - p, w2 = b - p, normals n1 = e x w1 of face
    (p, q, a) and n2 = w2 x e of face (q, p, b) (the same side when flat)."""
    p = x[hinges[:, 0]]
    e = x[hinges[:, 1]] - p
    w1 = x[hinges[:, 2]] - p
    w2 = x[hinges[:, 3]] - p
    return e, w1, w2, _cross(e, w1), _cross(w2, e)


def _dihedral(e, n1, n2):
    le = np.sqrt(_dot(e, e))
    sin = _dot(_cross(n1, n2), e) / le
    return np.arctan2(sin, _dot(n1, n2)), le


def _dihedral_gradient(x: np.ndarray, hinges: np.ndarray):
    """d theta / d x for the four vertices of each hinge, shape (H, 4, 3).

    The standard closed form (Bridson, Marino and Fedkiw 2003; Tamstorf and Grinspun 2013): the
    opposite vertices move along their face normals scaled by |e| / |n|^2, and the hinge vertices
    take the balancing combination, so the gradient is translation invariant.
    """
    e, w1, w2, n1, n2 = _frames(np.asarray(x, np.float64), hinges)
    return _gradient_parts(e, w1, w2, n1, n2)[0]


def _gradient_parts(e, w1, w2, n1, n2):
    le = np.sqrt(_dot(e, e))
    s1 = _dot(n1, n1)
    s2 = _dot(n2, n2)
    g_a = -(le / s1)[:, None] * n1
    g_b = -(le / s2)[:, None] * n2
    # Position of a and b along the hinge, as fractions of |e| measured from p.
    ta = _dot(w1, e) / le**2
    tb = _dot(w2, e) / le**2
    g_p = -(1 - ta)[:, None] * g_a - (1 - tb)[:, None] * g_b
    g_q = -ta[:, None] * g_a - tb[:, None] * g_b
    return np.stack([g_p, g_q, g_a, g_b], axis=1), (le, s1, s2, ta, tb, g_a, g_b)


def _scatter(n: int, index: np.ndarray, values: np.ndarray) -> np.ndarray:
    """sum of ``values`` (m, 3) into rows ``index`` (m,) of an (n, 3) array (np.add.at, faster)."""
    return np.stack([np.bincount(index, weights=values[:, c], minlength=n) for c in range(3)], axis=1)


def reference_energy(x: np.ndarray, params: SheetParameters) -> float:
    return reference_energy_and_gradient(x, params, gradient=False)[0]


def _terms(x: np.ndarray, params: SheetParameters):
    i, j = params.edges[:, 0], params.edges[:, 1]
    d = x[j] - x[i]
    length = np.sqrt(_dot(d, d))
    stretch = length - params.rest_length
    e, w1, w2, n1, n2 = _frames(x, params.hinges)
    theta, _ = _dihedral(e, n1, n2)
    bend = theta - params.rest_angle
    bend = (bend + np.pi) % (2 * np.pi) - np.pi  # a hinge folded through pi is the same fold
    return d, length, stretch, (e, w1, w2, n1, n2), bend


def reference_energy_and_gradient(
    x: np.ndarray, params: SheetParameters, gradient: bool = True
) -> tuple[float, np.ndarray | None]:
    """Energy in joules and its gradient dE/dx (N, 3) in newtons (the negative elastic force)."""
    x = np.asarray(x, dtype=np.float64)
    d, length, stretch, frames, bend = _terms(x, params)
    energy = 0.5 * np.sum(params.k_stretch * stretch**2) + 0.5 * np.sum(params.k_bend * bend**2)
    if not gradient:
        return float(energy), None
    f = (params.k_stretch * stretch / np.maximum(length, 1e-300))[:, None] * d
    g = _gradient_parts(*frames)[0] * (params.k_bend * bend)[:, None, None]
    index = np.concatenate([params.edges[:, 1], params.edges[:, 0], params.hinges.T.ravel()])
    values = np.concatenate([f, -f, g.transpose(1, 0, 2).reshape(-1, 3)])
    return float(energy), _scatter(len(x), index, values)


# ---- the exact Hessian ------------------------------------------------------------------------
def _skew(v: np.ndarray) -> np.ndarray:
    """[v]_x, (n, 3, 3): [v]_x w = v x w."""
    out = np.zeros(v.shape[:1] + (3, 3))
    out[:, 0, 1], out[:, 0, 2] = -v[:, 2], v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = v[:, 2], -v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = -v[:, 1], v[:, 0]
    return out


def _dihedral_hessian(e, w1, w2, n1, n2, grad_parts):
    """d^2 theta / dx^2 over the hinge's 12 coordinates (p, q, a, b), (H, 12, 12): the Jacobian of
    the closed-form gradient (``_gradient_parts``), differentiated term by term."""
    le, s1, s2, ta, tb, g_a, g_b = grad_parts
    h = len(e)
    eye = np.broadcast_to(np.eye(3), (h, 3, 3))
    zero = np.zeros((h, 3, 3))
    # Jacobians (H, 3, 12) of e = q - p, w1 = a - p, w2 = b - p.
    J_e = np.concatenate([-eye, eye, zero, zero], axis=2)
    J_w1 = np.concatenate([-eye, zero, eye, zero], axis=2)
    J_w2 = np.concatenate([-eye, zero, zero, eye], axis=2)
    # n1 = e x w1, n2 = w2 x e.
    J_n1 = -_skew(w1) @ J_e + _skew(e) @ J_w1
    J_n2 = -_skew(e) @ J_w2 + _skew(w2) @ J_e
    e_hat = e / le[:, None]
    J_le = np.einsum("hi,hij->hj", e_hat, J_e)

    def j_g(n, s, J_n):  # g = -le n / s
        m = eye - 2 * n[:, :, None] * n[:, None, :] / s[:, None, None]
        return (-(n / s[:, None])[:, :, None] * J_le[:, None, :]
                - (le / s)[:, None, None] * (m @ J_n))

    J_ga = j_g(n1, s1, J_n1)
    J_gb = j_g(n2, s2, J_n2)

    def j_t(w, t, J_w):  # t = (w . e) / le^2
        return (np.einsum("hi,hij->hj", e, J_w)
                + np.einsum("hi,hij->hj", w - 2 * t[:, None] * e, J_e)) / (le**2)[:, None]

    J_ta = j_t(w1, ta, J_w1)
    J_tb = j_t(w2, tb, J_w2)

    def outer(g, J):
        return g[:, :, None] * J[:, None, :]

    J_gp = outer(g_a, J_ta) - (1 - ta)[:, None, None] * J_ga + outer(g_b, J_tb) - (1 - tb)[:, None, None] * J_gb
    J_gq = -outer(g_a, J_ta) - ta[:, None, None] * J_ga - outer(g_b, J_tb) - tb[:, None, None] * J_gb
    Hth = np.concatenate([J_gp, J_gq, J_ga, J_gb], axis=1)
    return 0.5 * (Hth + Hth.transpose(0, 2, 1))


def hessian_blocks(x: np.ndarray, params: SheetParameters):
    """Element Hessians of the reference energy: springs (E, 6, 6) over (x_i, x_j) and hinges
    (H, 12, 12) over (x_p, x_q, x_a, x_b), both exact (N/m).

    Spring: K = k (I - l0 / l (I - u u^T)), u = d / l, in blocks [[K, -K], [-K, K]].
    Hinge: k (grad theta grad theta^T + (theta - theta0) d^2 theta / dx^2).
    """
    x = np.asarray(x, dtype=np.float64)
    d, length, _, frames, bend = _terms(x, params)
    length = np.maximum(length, 1e-300)  # as the gradient: a zero-length spring has no direction
    u = d / length[:, None]
    ratio = params.rest_length / length
    K = params.k_stretch[:, None, None] * (
        (1 - ratio)[:, None, None] * np.eye(3) + ratio[:, None, None] * u[:, :, None] * u[:, None, :])
    Ks = np.block([[K, -K], [-K, K]])
    grad, parts = _gradient_parts(*frames)
    gt = grad.reshape(-1, 12)
    Kh = params.k_bend[:, None, None] * (gt[:, :, None] * gt[:, None, :]
                                         + bend[:, None, None] * _dihedral_hessian(*frames, parts))
    return Ks, Kh


def element_dofs(params: SheetParameters) -> tuple[np.ndarray, np.ndarray]:
    """Flat coordinate indices (3 v + c) of the springs' (E, 6) and hinges' (H, 12) blocks."""
    c = np.arange(3)
    return ((3 * params.edges[:, :, None] + c).reshape(-1, 6),
            (3 * params.hinges[:, :, None] + c).reshape(-1, 12))


def reference_hessian(x: np.ndarray, params: SheetParameters) -> "scipy.sparse.csr_matrix":  # noqa: F821
    """The exact Hessian d^2 E / dx^2 of ``reference_energy`` (3N x 3N, N/m, flat coordinates
    3 v + c), a scipy.sparse CSR matrix."""
    Ks, Kh = hessian_blocks(x, params)
    ds, dh = element_dofs(params)
    rows = np.concatenate([np.repeat(ds, 6, axis=1).ravel(), np.repeat(dh, 12, axis=1).ravel()])
    cols = np.concatenate([np.tile(ds, (1, 6)).ravel(), np.tile(dh, (1, 12)).ravel()])
    n = 3 * len(x)
    import scipy.sparse as sp  # on first use: the command line need not pay its import

    return sp.coo_matrix((np.concatenate([Ks.ravel(), Kh.ravel()]), (rows, cols)), shape=(n, n)).tocsr()
