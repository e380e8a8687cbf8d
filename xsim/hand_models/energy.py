"""The reference elastic energy of the sheet, the paper's eq. (2), in NumPy (float64).

    E(x) = 1/2 sum_edges k_s (|x_i - x_j| - l_ij0)^2 + 1/2 sum_hinges k_b (theta_pq - theta_pq0)^2

theta is the signed dihedral angle of hinge (p, q, a, b) (faces (p, q, a) and (q, p, b)),
computed with atan2 so that it is well defined for a flat sheet (acos is not differentiable at 0).
Any backend's state can be scored with ``reference_energy``.
"""

from __future__ import annotations

import numpy as np

from .geometry import _hinge_frames, dihedral_angles
from .material import SheetParameters

__all__ = ["reference_energy", "reference_energy_and_gradient"]


def _dihedral_gradient(x: np.ndarray, hinges: np.ndarray):
    """d theta / d x for the four vertices of each hinge, shape (H, 4, 3).

    The standard closed form (Bridson, Marino and Fedkiw 2003; Tamstorf and Grinspun 2013): the
    opposite vertices move along their face normals scaled by |e| / |n|^2, and the hinge vertices
    take the balancing combination, so the gradient is translation invariant.
    """
    p, q, a, b, e, n1, n2 = _hinge_frames(x, hinges)
    le = np.linalg.norm(e, axis=1)
    e_hat = e / le[:, None]
    s1 = np.einsum("ij,ij->i", n1, n1)
    s2 = np.einsum("ij,ij->i", n2, n2)
    g_a = -(le / s1)[:, None] * n1
    g_b = -(le / s2)[:, None] * n2
    # Position of a and b along the hinge, as fractions of |e| measured from p.
    ta = np.einsum("ij,ij->i", a - p, e_hat) / le
    tb = np.einsum("ij,ij->i", b - p, e_hat) / le
    g_p = -(1 - ta)[:, None] * g_a - (1 - tb)[:, None] * g_b
    g_q = -ta[:, None] * g_a - tb[:, None] * g_b
    return np.stack([g_p, g_q, g_a, g_b], axis=1)


def reference_energy(x: np.ndarray, params: SheetParameters) -> float:
    return reference_energy_and_gradient(x, params, gradient=False)[0]


def reference_energy_and_gradient(
    x: np.ndarray, params: SheetParameters, gradient: bool = True
) -> tuple[float, np.ndarray | None]:
    """Energy in joules and its gradient dE/dx (N, 3) in newtons (the negative elastic force)."""
    x = np.asarray(x, dtype=np.float64)
    i, j = params.edges[:, 0], params.edges[:, 1]
    d = x[j] - x[i]
    length = np.linalg.norm(d, axis=1)
    stretch = length - params.rest_length
    energy = 0.5 * np.sum(params.k_stretch * stretch**2)

    theta = dihedral_angles(x, params.hinges)
    bend = theta - params.rest_angle
    bend = (bend + np.pi) % (2 * np.pi) - np.pi  # a hinge folded through pi is the same fold
    energy += 0.5 * np.sum(params.k_bend * bend**2)
    if not gradient:
        return float(energy), None

    grad = np.zeros_like(x)
    f = (params.k_stretch * stretch / np.maximum(length, 1e-300))[:, None] * d
    np.add.at(grad, j, f)
    np.add.at(grad, i, -f)
    g = _dihedral_gradient(x, params.hinges) * (params.k_bend * bend)[:, None, None]
    for k in range(4):
        np.add.at(grad, params.hinges[:, k], g[:, k])
    return float(energy), grad
