"""Static equilibrium of the abstract sheet: direct minimisation of its energy, no dynamics.

Backend-free maths of the shared model (hand frame, SI units). What is minimised:

    E(x) = reference_energy(x, params)          (``energy.py``: stretch + bending, eq. (2))
         - sum_i m_i g_hand . x_i + const        (gravity potential; g_hand = 0 without gravity)

* Links (the roll stage's pairs) are zero-length hard constraints: every connected group of
  linked vertices (union-find via ``scipy.sparse.csgraph.connected_components``) shares one
  position, so the links are eliminated rather than penalised.
* Held groups (the apex always, at the hand origin; the grip, if the caller holds it) keep the
  positions given to ``ReducedSheet.set_held``; the free groups are the variables, (n_free, 3).
* Minimiser (``minimise``): scipy L-BFGS-B (jac=True, ftol 0, gtol an absolute force in N), then
  a polish: scipy trust-exact and Newton steps with an energy line search, both with a
  finite-difference Hessian of the analytic gradient (central differences, compressed by a
  distance-2 colouring), on the slice transverse to the rigid rotations about a held apex that
  leave E unchanged (all three without gravity, the spin about the vertical with it). The
  smallest eigenvalue of that reduced Hessian at the end tells whether the point is a strict
  local minimum (> 0).

Callers pass gravity in the hand frame (``g_hand``); its magnitude is ``xsim.hand_models.GRAVITY``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.optimize import minimize
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .energy import reference_energy_and_gradient
from .material import SheetParameters

__all__ = ["EquilibriumResult", "ReducedSheet", "energy_split", "minimise", "null_basis"]

class ReducedSheet:
    """The sheet with linked groups merged and held groups fixed; variables are (n_free, 3).

    ``pairs``: (L, 2) links closed to zero length; ``held``: vertex indices held in place (the
    first is the apex, held at the hand origin); ``g_hand``: gravity's acceleration in the hand
    frame (m/s^2, zeros without gravity); ``g_const``: the constant part of the gravity potential
    (J), so that the energy is the potential measured from world z = 0.
    """

    def __init__(self, params: SheetParameters, pairs: np.ndarray, held: np.ndarray,
                 g_hand: np.ndarray, g_const: float = 0.0):
        self.params = params
        n = len(params.mass)
        pairs = np.asarray(pairs, int).reshape(-1, 2)
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        self.n_groups, self.label = connected_components(graph, directed=False)
        self.pairs = pairs
        self.held_vertices = np.asarray(held, int)
        self.apex = int(self.held_vertices[0])
        held_groups = np.unique(self.label[self.held_vertices])
        self.is_free_group = np.ones(self.n_groups, bool)
        self.is_free_group[held_groups] = False
        self.free_groups = np.flatnonzero(self.is_free_group)
        self.group_size = np.bincount(self.label, minlength=self.n_groups)
        self.g_hand = np.asarray(g_hand, float)
        self.g_const = float(g_const)
        self.held_x = None

    # --- mapping between the full sheet and the reduced variables ---------------------------
    def groups_from_full(self, x: np.ndarray) -> np.ndarray:
        """Group positions: the mean of each group's members (coincident when links are closed)."""
        acc = np.zeros((self.n_groups, 3))
        np.add.at(acc, self.label, x)
        return acc / self.group_size[:, None]

    def set_held(self, x_full: np.ndarray, targets: np.ndarray | None = None) -> None:
        """Held groups keep their places in ``x_full`` (or ``targets`` (len(held) - 1, 3) for the
        held vertices after the apex, e.g. grip targets); the apex sits at the hand origin."""
        groups = self.groups_from_full(x_full)
        if targets is not None and len(self.held_vertices) > 1:
            rest = self.held_vertices[1:]
            acc = np.zeros((self.n_groups, 3))
            np.add.at(acc, self.label[rest], np.asarray(targets, float))
            cnt = np.bincount(self.label[rest], minlength=self.n_groups)
            groups[cnt > 0] = acc[cnt > 0] / cnt[cnt > 0, None]
        groups[self.label[self.apex]] = 0.0  # the hand holds the apex at its origin
        self.held_x = groups

    def reduce(self, x_full: np.ndarray) -> np.ndarray:
        """The variables (free group means, flat) of a full sheet."""
        return self.groups_from_full(x_full)[self.free_groups].ravel()

    def full(self, z: np.ndarray) -> np.ndarray:
        groups = self.held_x.copy()
        groups[self.free_groups] = z.reshape(-1, 3)
        return groups[self.label]

    def energy_and_gradient(self, z: np.ndarray) -> tuple[float, np.ndarray]:
        x = self.full(z)
        e, g = reference_energy_and_gradient(x, self.params)
        m = self.params.mass
        e += -float(m @ (x @ self.g_hand)) + self.g_const
        g = g - m[:, None] * self.g_hand[None, :]
        gg = np.zeros((self.n_groups, 3))
        np.add.at(gg, self.label, g)
        return e, gg[self.free_groups].ravel()

    def null_axes(self) -> np.ndarray:
        """Axes of rotation about the held apex that leave E unchanged (rows, unit)."""
        if len(np.unique(self.label[self.held_vertices])) > 1:
            return np.zeros((0, 3))  # held beyond the apex: no rigid freedom
        if np.linalg.norm(self.g_hand) > 0:
            return (self.g_hand / np.linalg.norm(self.g_hand))[None]  # spin about the vertical
        return np.eye(3)

    def _colouring(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance-2 colouring of the free groups (for a compressed finite-difference Hessian)
        and the (row, column) group pairs that can hold a nonzero Hessian block."""
        if hasattr(self, "_col"):
            return self._col
        index = -np.ones(self.n_groups, int)
        index[self.free_groups] = np.arange(len(self.free_groups))
        n = len(self.free_groups)
        A = np.eye(n, dtype=bool)
        for el in (self.params.hinges, self.params.edges):
            gi = index[self.label[el]]
            for a in range(el.shape[1]):
                for b in range(el.shape[1]):
                    ok = (gi[:, a] >= 0) & (gi[:, b] >= 0)
                    A[gi[ok, a], gi[ok, b]] = True
        A2 = (A.astype(np.int64) @ A.astype(np.int64)) > 0
        colour = -np.ones(n, int)
        for k in range(n):
            taken = set(colour[A2[k] & (colour >= 0)])
            c = 0
            while c in taken:
                c += 1
            colour[k] = c
        rows, cols = np.nonzero(A)
        self._col = (colour, np.stack([rows, cols], axis=1))
        return self._col

    def hessian(self, z: np.ndarray, h: float = 1e-7) -> np.ndarray:
        """Central finite differences of the analytic gradient (N/m), compressed by a distance-2
        colouring: all groups of one colour are perturbed together; symmetrised."""
        colour, pairs = self._colouring()
        n = len(self.free_groups)
        H = np.zeros((3 * n, 3 * n))
        zr = z.reshape(n, 3)
        for c in range(colour.max() + 1):
            sel = colour == c
            pc = pairs[sel[pairs[:, 1]]]
            for d in range(3):
                zp = zr.copy()
                zp[sel, d] += h
                zm = zr.copy()
                zm[sel, d] -= h
                diff = (self.energy_and_gradient(zp.ravel())[1]
                        - self.energy_and_gradient(zm.ravel())[1]).reshape(n, 3) / (2 * h)
                for e in range(3):
                    H[3 * pc[:, 0] + e, 3 * pc[:, 1] + d] = diff[pc[:, 0], e]
        return 0.5 * (H + H.T)


def null_basis(red: ReducedSheet, z: np.ndarray) -> np.ndarray:
    """Orthonormal basis (columns) of the complement of the rigid rotations at z."""
    zr = z.reshape(-1, 3)
    axes = red.null_axes()
    if len(axes) == 0:
        return np.eye(len(z))
    Q = np.stack([np.cross(a, zr).ravel() for a in axes], axis=1)
    Qo, _ = np.linalg.qr(Q)
    # Complement: the last n - k left singular vectors of I - Qo Qo^T.
    U, _, _ = np.linalg.svd(np.eye(len(z)) - Qo @ Qo.T)
    return U[:, : len(z) - Q.shape[1]]


@dataclass
class EquilibriumResult:
    """Outcome of ``minimise``. ``converged``: the largest residual force component on a free
    position is at most ``gtol``; ``strict_minimum``: the reduced Hessian's smallest eigenvalue
    is > 0. Only both together make a static rest shape."""

    x: np.ndarray = field(repr=False)  # (N, 3) hand frame, m
    energy: float  # J
    gmax: float  # N
    gtol: float  # N
    lbfgs_nit: int
    lbfgs_gmax: float  # N, after L-BFGS-B
    lbfgs_message: str
    trust_nit: int
    newton: int
    lam_min: float  # N/m, smallest non-null eigenvalue of the reduced Hessian
    lam_max: float  # N/m
    n_null: int
    polished: bool
    wall_s: float

    @property
    def converged(self) -> bool:
        return bool(np.isfinite(self.gmax) and self.gmax <= self.gtol)

    @property
    def strict_minimum(self) -> bool:
        return bool(np.isfinite(self.lam_min) and self.lam_min > 0)

    def summary(self) -> dict:
        """Every figure but the positions, JSON-friendly."""
        return {
            "energy_J": float(self.energy), "max_force_N": float(self.gmax), "gtol_N": float(self.gtol),
            "lbfgs_iterations": int(self.lbfgs_nit), "lbfgs_max_force_N": float(self.lbfgs_gmax),
            "lbfgs_message": str(self.lbfgs_message), "trust_exact_iterations": int(self.trust_nit),
            "newton_iterations": int(self.newton), "lam_min_N_per_m": float(self.lam_min),
            "lam_max_N_per_m": float(self.lam_max), "null_modes": int(self.n_null),
            "polished": bool(self.polished), "converged": self.converged,
            "strict_minimum": self.strict_minimum, "solve_wall_s": float(self.wall_s),
        }


def minimise(red: ReducedSheet, x_start: np.ndarray, gtol: float, *, lbfgs_maxiter: int = 5000,
             lbfgs_maxcor: int = 50, polish: bool = True, trust_maxiter: int = 400,
             newton_maxiter: int = 30, fd_step: float = 1e-7,
             held_targets: np.ndarray | None = None) -> EquilibriumResult:
    """L-BFGS-B into the basin from ``x_start`` (N, 3, hand frame), then (``polish``) trust-exact
    and Newton steps (FD Hessian, energy line search) on the slice transverse to the rigid
    rotations about the apex; the strict-minimum check at the end either way.

    ``gtol`` (N) is the absolute force tolerance of every stage; ``held_targets`` as in
    ``ReducedSheet.set_held``.
    """
    red.set_held(x_start, held_targets)
    z0 = red.reduce(x_start)
    t0 = time.perf_counter()
    sol = minimize(red.energy_and_gradient, z0, jac=True, method="L-BFGS-B",
                   options={"maxiter": lbfgs_maxiter, "maxfun": 4 * lbfgs_maxiter, "gtol": gtol,
                            "ftol": 0.0, "maxcor": lbfgs_maxcor})
    z1 = sol.x
    B = null_basis(red, z1)

    def fyz(y):
        e, g = red.energy_and_gradient(z1 + B @ y)
        return e, B.T @ g, g

    def fy(y):
        e, gy, _ = fyz(y)
        return e, gy

    def hy(y):
        return B.T @ red.hessian(z1 + B @ y, fd_step) @ B

    y = np.zeros(B.shape[1])
    tr_nit = newton = 0
    if polish:
        # Newton with an energy line search. The merit must be E, not |grad|: a linear step along
        # the soft (rotation-like, bending) modes stretches the stiff springs to second order,
        # which raises |grad| for one step although E falls as the quadratic model predicts.
        # First a trust region (scipy trust-exact), robust far from the minimum, where the
        # Hessian may be indefinite; it stops early near the minimum ("bad approximation"),
        # where the line-searched Newton steps below finish.
        tr = minimize(fy, y, jac=True, hess=hy, method="trust-exact",
                      options={"gtol": gtol, "maxiter": trust_maxiter})
        y, tr_nit = tr.x, int(tr.nit)
        e, gy, gz = fyz(y)
        rounding = 8 * np.finfo(float).eps * abs(e)
        for _ in range(newton_maxiter):
            # Done when the forces are below gtol both on the slice (y) and on the free
            # positions (z, what ``converged`` tests): B is orthonormal, but not in the max norm.
            if max(np.abs(gy).max(), np.abs(gz).max()) < gtol:
                break
            lam, V = np.linalg.eigh(hy(y))
            c = V.T @ gy
            p = -V @ (c / np.maximum(np.abs(lam), 1e-12 * np.abs(lam).max()))  # |lambda|: descent
            t, accepted = 1.0, False
            while t > 1e-8:
                e1, g1, gz1 = fyz(y + t * p)
                if e1 < e - rounding or (e1 <= e + rounding and np.abs(g1).max() < np.abs(gy).max()):
                    accepted = True
                    break
                t *= 0.5
            if not accepted:
                break
            y, e, gy, gz = y + t * p, e1, g1, gz1
            newton += 1
    z = z1 + B @ y
    e, g = red.energy_and_gradient(z)
    lam = np.linalg.eigvalsh(hy(y))
    return EquilibriumResult(
        x=red.full(z), energy=float(e), gmax=float(np.abs(g).max()), gtol=float(gtol),
        lbfgs_nit=int(sol.nit), lbfgs_gmax=float(np.abs(sol.jac).max()), lbfgs_message=str(sol.message),
        trust_nit=tr_nit, newton=newton, lam_min=float(lam.min()), lam_max=float(lam.max()),
        n_null=int(red.null_axes().shape[0]), polished=bool(polish), wall_s=time.perf_counter() - t0,
    )


def energy_split(params: SheetParameters, x: np.ndarray) -> tuple[float, float, float]:
    """Stretch and bending parts of the reference energy (J) and the largest edge strain."""
    e_s = reference_energy_and_gradient(x, replace(params, k_bend=0 * params.k_bend), gradient=False)[0]
    e_b = reference_energy_and_gradient(x, replace(params, k_stretch=0 * params.k_stretch), gradient=False)[0]
    length = np.linalg.norm(x[params.edges[:, 1]] - x[params.edges[:, 0]], axis=1)
    strain = float(np.abs(length / params.rest_length - 1).max())
    return float(e_s), float(e_b), strain
