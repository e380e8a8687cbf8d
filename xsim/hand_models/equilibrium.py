"""Static equilibrium of the abstract sheet: direct minimisation of its energy, no dynamics.

Backend-free maths of the shared model (hand frame, SI units). What is minimised:

    E(x) = reference_energy(x, params)          (``energy.py``: stretch + bending, eq. (2))
         - sum_i m_i g_hand . x_i + const        (gravity potential; g_hand = 0 without gravity)

* Links (the roll stage's pairs) are zero-length hard constraints: every connected group of
  linked vertices (union-find via ``scipy.sparse.csgraph.connected_components``) shares one
  position, so the links are eliminated rather than penalised.
* Held groups (the apex always, at the hand origin; the grip, if the caller holds it) keep the
  positions given to ``ReducedSheet.set_held``; the free groups are the variables, (n_free, 3).
* Hessian (``ReducedSheet.hessian``): the exact one, ``energy.reference_hessian``'s element
  blocks reduced to the variables as P^T H P (P: the 0/1 map from the variables to the full
  sheet, so the reduction only sums entries; the pattern is built once), scipy.sparse CSR.
  ``ReducedSheet.fd_hessian`` is the earlier finite-difference one (central differences of the
  analytic gradient, compressed by a distance-2 colouring), kept as a check.
* Minimiser (``minimise``): optionally scipy L-BFGS-B first (off by default), then Newton's
  method with that Hessian (sparse LDL^T, shifted where indefinite; a non-monotone energy line
  search) on a slice transverse to the rigid rotations about a held apex that leave E
  unchanged (all three without gravity, the spin about the vertical with it): ``gauge_basis``
  fixes one coordinate of a far vertex per rotation, which keeps the slice Hessian sparse.
* Strict-minimum check (``hessian_spectrum``): the smallest eigenvalue of the Hessian on the
  orthogonal complement of those rotations at the end point (> 0: a strict local minimum), by
  sparse shift-invert ARPACK; the largest too.

Callers pass gravity in the hand frame (``g_hand``); its magnitude is ``xsim.hand_models.GRAVITY``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from scipy.optimize import minimize
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import (
    ArpackError,
    ArpackNoConvergence,
    LinearOperator,
    eigsh,
    splu,
)

from .energy import (
    _scatter,
    element_dofs,
    hessian_blocks,
    reference_energy_and_gradient,
)
from .material import SheetParameters

__all__ = ["EquilibriumResult", "ReducedSheet", "energy_split", "gauge_basis", "hessian_spectrum", "minimise",
           "null_basis", "rotation_modes"]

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
        return _scatter(self.n_groups, self.label, np.asarray(x, float)) / self.group_size[:, None]

    def set_held(self, x_full: np.ndarray, targets: np.ndarray | None = None) -> None:
        """Held groups keep their places in ``x_full`` (or ``targets`` (len(held) - 1, 3) for the
        held vertices after the apex, e.g. grip targets); the apex sits at the hand origin."""
        groups = self.groups_from_full(x_full)
        if targets is not None and len(self.held_vertices) > 1:
            rest = self.held_vertices[1:]
            acc = _scatter(self.n_groups, self.label[rest], np.asarray(targets, float))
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
        return e, _scatter(self.n_groups, self.label, g)[self.free_groups].ravel()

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

    def _pattern(self):
        """Sparsity pattern of the reduced Hessian P^T H P (P: reduced -> full coordinates, a 0/1
        map, so the product only sums entries): per element-block entry, its slot in the CSR
        data (or -1 where a row or column is held); built once."""
        if hasattr(self, "_pat"):
            return self._pat
        index = -np.ones(self.n_groups, int)
        index[self.free_groups] = np.arange(len(self.free_groups))
        vdof = index[self.label]  # free index of each vertex, -1 held
        full_to_red = np.where(vdof[:, None] >= 0, 3 * vdof[:, None] + np.arange(3), -1).ravel()
        rows, cols = [], []
        for dofs in element_dofs(self.params):
            m = dofs.shape[1]
            rd = full_to_red[dofs]
            rows.append(np.repeat(rd, m, axis=1).ravel())
            cols.append(np.tile(rd, (1, m)).ravel())
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        n = 3 * len(self.free_groups)
        keep = (rows >= 0) & (cols >= 0)
        key = rows[keep] * n + cols[keep]
        uniq, slot = np.unique(key, return_inverse=True)
        r, c = uniq // n, uniq % n
        indptr = np.searchsorted(r, np.arange(n + 1))
        self._pat = (np.flatnonzero(keep), slot, c, indptr, n)
        return self._pat

    def hessian(self, z: np.ndarray) -> sp.csr_matrix:
        """The exact Hessian of ``energy_and_gradient`` in the reduced variables, P^T H P with H
        the analytic ``reference_hessian`` (gravity is linear: no term), sparse CSR (N/m)."""
        keep, slot, cols, indptr, n = self._pattern()
        Ks, Kh = hessian_blocks(self.full(z), self.params)
        vals = np.concatenate([Ks.ravel(), Kh.ravel()])[keep]
        data = np.bincount(slot, weights=vals, minlength=len(cols))
        return sp.csr_matrix((data, cols, indptr), shape=(n, n))

    def fd_hessian(self, z: np.ndarray, h: float = 1e-7) -> np.ndarray:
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
    """Orthonormal basis (columns, dense) of the complement of the rigid rotations at z."""
    Q = rotation_modes(red, z)
    if Q.shape[1] == 0:
        return np.eye(len(z))
    Qc, _ = np.linalg.qr(Q, mode="complete")
    return Qc[:, Q.shape[1]:]


def rotation_modes(red: ReducedSheet, z: np.ndarray) -> np.ndarray:
    """Orthonormal columns spanning the rigid rotations about the held apex at z (n, k)."""
    zr = z.reshape(-1, 3)
    axes = red.null_axes()
    if len(axes) == 0:
        return np.zeros((len(z), 0))
    Q = np.stack([np.cross(a, zr).ravel() for a in axes], axis=1)
    return np.linalg.qr(Q)[0]


def gauge_basis(red: ReducedSheet, z: np.ndarray) -> sp.csr_matrix:
    """Sparse orthonormal basis T (n, n - k) of a slice through z transverse to the k rigid
    rotations: one vertex's component along its rotation direction is fixed per null axis.

    With one axis a (gravity): the free group farthest from a loses its component along
    a x z_v. With three (no gravity): the farthest group from the apex keeps only its radial
    component, and the group farthest from that line loses its component along the last
    rotation. T is the identity elsewhere, so T^T H T stays sparse.
    """
    n = len(z)
    zr = z.reshape(-1, 3)
    axes = red.null_axes()
    fixed: dict[int, list[np.ndarray]] = {}
    if len(axes) == 1:
        a = axes[0]
        arm = np.cross(a, zr)
        v = int(np.argmax(np.einsum("ij,ij->i", arm, arm)))
        fixed[v] = [arm[v] / np.linalg.norm(arm[v])]
    elif len(axes) == 3:
        v1 = int(np.argmax(np.einsum("ij,ij->i", zr, zr)))
        r = zr[v1] / np.linalg.norm(zr[v1])
        arm = np.cross(r, zr)
        arm[v1] = 0.0
        v2 = int(np.argmax(np.einsum("ij,ij->i", arm, arm)))
        t = np.linalg.qr(np.column_stack([r, np.eye(3)]))[0][:, 1:3]  # the plane normal to r
        fixed[v1] = [t[:, 0], t[:, 1]]
        fixed[v2] = [arm[v2] / np.linalg.norm(arm[v2])]
    elif len(axes) != 0:
        raise ValueError(f"{len(axes)} null axes: expected 0, 1 or 3")
    rows, cols, vals = [], [], []
    col = 0
    for v in range(n // 3):
        if v in fixed:
            C = np.column_stack(fixed[v])
            keep = np.linalg.qr(np.column_stack([C, np.eye(3)]))[0][:, C.shape[1]:3]  # normal to C
            for j in range(keep.shape[1]):
                rows += [3 * v, 3 * v + 1, 3 * v + 2]
                cols += [col] * 3
                vals += list(keep[:, j])
                col += 1
        else:
            rows += [3 * v, 3 * v + 1, 3 * v + 2]
            cols += [col, col + 1, col + 2]
            vals += [1.0, 1.0, 1.0]
            col += 3
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, col))


def _ldl_positive(A: sp.spmatrix):
    """Sparse LU with symmetric pivoting only (SuperLU, diagonal pivots): for a symmetric A it is
    an LDL^T, so A is positive definite iff every pivot is > 0 (Sylvester's law of inertia).
    Returns the factor if so, else None."""
    try:
        lu = splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
    except RuntimeError:  # an exactly zero pivot
        return None
    if not np.array_equal(lu.perm_r, lu.perm_c) or not np.all(lu.U.diagonal() > 0):
        return None
    return lu


def hessian_spectrum(red: ReducedSheet, z: np.ndarray, H: sp.spmatrix | None = None) -> tuple[float, float]:
    """Smallest and largest eigenvalue (N/m) of the reduced Hessian on the complement of the
    rigid rotations at z, i.e. of B^T H B with B = ``null_basis`` (without forming B).

    The smallest: ARPACK (``eigsh``) in shift-invert mode about 0 on the projected operator, the
    inverse applied through the sparse saddle-point system [[H, Q], [Q^T, 0]] (Q: the rotation
    modes); used only where that slice Hessian is positive definite (a sparse LDL^T says so), so
    0 is no eigenvalue and the nearest one is the smallest. Otherwise (a saddle or a degenerate
    point, or ARPACK fails) the dense B^T H B is decomposed outright.
    """
    H = red.hessian(z) if H is None else H
    n = H.shape[0]
    Q = rotation_modes(red, z)
    k = Q.shape[1]
    c = 2.0 * abs(H).sum(axis=1).max()  # above every eigenvalue of H (Gershgorin)

    def project(v):
        return v - Q @ (Q.T @ v)

    def php(v):
        return project(H @ project(np.ravel(v)))

    def op(v):  # P H P, with the rotation directions moved up to c, out of the way of sigma = 0
        v = np.ravel(v)
        return php(v) + c * (Q @ (Q.T @ v))

    A = LinearOperator((n, n), matvec=op, dtype=float)
    try:
        lam_max = float(eigsh(LinearOperator((n, n), matvec=php, dtype=float), k=1, which="LA",
                              return_eigenvectors=False, tol=1e-8)[0])
        T = gauge_basis(red, z)
        if _ldl_positive(T.T @ H @ T) is None:
            raise ArithmeticError("not positive definite on the slice")
        K = sp.bmat([[H, sp.csr_matrix(Q)], [sp.csr_matrix(Q.T), None]], format="csc") if k else sp.csc_matrix(H)
        lu = splu(K)

        def inv(v):
            v = np.ravel(v)
            x = lu.solve(np.concatenate([project(v), np.zeros(k)]))[:n]
            return project(x) + Q @ (Q.T @ v) / c

        Ainv = LinearOperator((n, n), matvec=inv, dtype=float)
        lam = eigsh(A, k=min(3, n - 1), sigma=0.0, which="LM", OPinv=Ainv, return_eigenvectors=False)
        lam = lam[lam < 0.5 * c]  # not the rotation directions' c
        return float(lam.min()), lam_max
    except (ArithmeticError, ArpackError, ArpackNoConvergence, RuntimeError, ValueError):
        B = null_basis(red, z)
        lam = np.linalg.eigvalsh(B.T @ (H @ B))
        return float(lam.min()), float(lam.max())


@dataclass
class EquilibriumResult:
    """Outcome of ``minimise``. ``converged``: the largest residual force component on a free
    position is at most ``gtol``; ``strict_minimum``: the reduced Hessian's smallest eigenvalue
    on the complement of the rigid rotations is > 0. Only both together make a static rest shape."""

    x: np.ndarray = field(repr=False)  # (N, 3) hand frame, m
    energy: float  # J
    gmax: float  # N
    gtol: float  # N
    lbfgs_nit: int
    lbfgs_gmax: float  # N, after L-BFGS-B (at the start when it is skipped)
    lbfgs_message: str
    newton: int  # Newton iterations
    newton_shifted: int  # of which the Hessian needed a shift (indefinite there)
    lam_min: float  # N/m, smallest non-null eigenvalue of the reduced Hessian
    lam_max: float  # N/m
    n_null: int
    polished: bool
    wall_s: float
    newton_message: str = ""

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
            "lbfgs_message": str(self.lbfgs_message), "newton_iterations": int(self.newton),
            "newton_shifted_iterations": int(self.newton_shifted), "newton_message": str(self.newton_message),
            "lam_min_N_per_m": float(self.lam_min), "lam_max_N_per_m": float(self.lam_max),
            "null_modes": int(self.n_null), "polished": bool(self.polished), "converged": self.converged,
            "strict_minimum": self.strict_minimum, "solve_wall_s": float(self.wall_s),
        }


def minimise(red: ReducedSheet, x_start: np.ndarray, gtol: float, *, lbfgs_maxiter: int = 0,
             lbfgs_maxcor: int = 50, polish: bool = True, newton_maxiter: int = 300,
             newton_memory: int = 10, held_targets: np.ndarray | None = None) -> EquilibriumResult:
    """Newton's method with the exact sparse Hessian from ``x_start`` (N, 3, hand frame), on a
    slice transverse to the rigid rotations about the apex (``gauge_basis``); optionally
    ``lbfgs_maxiter`` L-BFGS-B iterations first (0: none); the strict-minimum check at the end.

    Each Newton step solves (T^T H T + tau I) p = -g with a sparse LDL^T (``_ldl_positive``),
    tau = 0 where the slice Hessian is positive definite, else the smallest tried shift that
    makes it so (modified Newton: a descent direction also where H is indefinite). The step
    length is found by a non-monotone backtracking line search (Grippo, Lampariello and Lucidi
    1986) on the energy: sufficient decrease relative to the largest energy of the last
    ``newton_memory`` iterates. A monotone search needs ~100 steps here, because a linear step
    along the soft bending modes stretches the stiff springs to second order and is cut back,
    although the next Newton step removes that stretch; with the memory, ~20-40.

    ``gtol`` (N): done when the largest force component on a free position is <= gtol (what
    ``converged`` tests); ``held_targets`` as in ``ReducedSheet.set_held``.
    """
    red.set_held(x_start, held_targets)
    z = red.reduce(x_start)
    t0 = time.perf_counter()
    e, g = red.energy_and_gradient(z)
    lbfgs_nit, lbfgs_gmax, lbfgs_message = 0, float(np.abs(g).max()), "skipped"
    if lbfgs_maxiter > 0:
        sol = minimize(red.energy_and_gradient, z, jac=True, method="L-BFGS-B",
                       options={"maxiter": lbfgs_maxiter, "maxfun": 4 * lbfgs_maxiter, "gtol": gtol,
                                "ftol": 0.0, "maxcor": lbfgs_maxcor})
        z, lbfgs_nit, lbfgs_message = sol.x, int(sol.nit), str(sol.message)
        e, g = red.energy_and_gradient(z)
        lbfgs_gmax = float(np.abs(g).max())
    newton = shifted = 0
    message = "not run"
    if polish:
        z, newton, shifted, message = _newton(red, z, gtol, newton_maxiter, newton_memory)
        e, g = red.energy_and_gradient(z)
    lam_min, lam_max = hessian_spectrum(red, z)
    return EquilibriumResult(
        x=red.full(z), energy=float(e), gmax=float(np.abs(g).max()), gtol=float(gtol),
        lbfgs_nit=lbfgs_nit, lbfgs_gmax=lbfgs_gmax, lbfgs_message=lbfgs_message,
        newton=newton, newton_shifted=shifted, lam_min=lam_min, lam_max=lam_max,
        n_null=int(red.null_axes().shape[0]), polished=bool(polish), wall_s=time.perf_counter() - t0,
        newton_message=message,
    )


def _newton(red: ReducedSheet, z0: np.ndarray, gtol: float, maxiter: int, memory: int):
    """Modified Newton with a non-monotone line search on the slice z = z0 + T w (see
    ``minimise``). Returns the last z, iterations, shifted iterations and why it stopped."""
    T = gauge_basis(red, z0)
    Tt = T.T.tocsr()
    eye = sp.identity(T.shape[1], format="csr")
    z = z0
    e, gz = red.energy_and_gradient(z)
    gw = Tt @ gz
    history = [e]
    tau = 0.0
    shifted = 0
    for it in range(maxiter):
        # Done when the forces are below gtol both on the slice (w) and on the free positions
        # (z, what ``converged`` tests); they agree at a critical point (E is rotation invariant).
        if max(np.abs(gw).max(), np.abs(gz).max()) <= gtol:
            return z, it, shifted, "converged"
        H = Tt @ red.hessian(z) @ T
        scale = float(np.abs(H.diagonal()).max())
        lu = _ldl_positive(H)
        if lu is None:  # indefinite: the smallest shift of a geometric series that makes it definite
            shifted += 1
            tau = max(tau / 4, 1e-9 * scale)
            while (lu := _ldl_positive(H + tau * eye)) is None:
                tau *= 4
                if not tau < 1e12 * scale:  # NaN in H, or no shift helps
                    return z, it, shifted, "no positive definite shift of the Hessian"
        else:
            tau = 0.0
        p = -lu.solve(gw)
        slope = float(gw @ p)
        ref = max(history[-memory:])
        rounding = 8 * np.finfo(float).eps * abs(e)
        t = 1.0
        while True:
            z1 = z + T @ (t * p)
            e1, gz1 = red.energy_and_gradient(z1)
            gw1 = Tt @ gz1
            if e1 <= ref + 1e-4 * t * slope - rounding:
                break
            # At the rounding floor of E: accept a step that still lowers the force.
            if e1 <= e + rounding and np.abs(gw1).max() < np.abs(gw).max():
                break
            t *= 0.5
            if t < 1e-10:
                return z, it, shifted, "line search failed"
        z, e, gz, gw = z1, e1, gz1, gw1
        history.append(e)
    if max(np.abs(gw).max(), np.abs(gz).max()) <= gtol:
        return z, maxiter, shifted, "converged"
    return z, maxiter, shifted, "maximum iterations"


def energy_split(params: SheetParameters, x: np.ndarray) -> tuple[float, float, float]:
    """Stretch and bending parts of the reference energy (J) and the largest edge strain."""
    e_s = reference_energy_and_gradient(x, replace(params, k_bend=0 * params.k_bend), gradient=False)[0]
    e_b = reference_energy_and_gradient(x, replace(params, k_stretch=0 * params.k_stretch), gradient=False)[0]
    length = np.linalg.norm(x[params.edges[:, 1]] - x[params.edges[:, 0]], axis=1)
    strain = float(np.abs(length / params.rest_length - 1).max())
    return float(e_s), float(e_b), strain
