"""Static equilibrium of the rolled sheet: a direct minimisation of the model's energy, no dynamics.

Question: is the out-of-roundness of the Warp backend's rolled cone (about 2.2 mm at rolls 80
and 100) the abstract sheet model's own rest shape, or a solver that has not reached it?
This script finds the model's static equilibrium without any time stepping and measures it
with the same function every roll result uses (``xsim.metrics.shape_metrics``).

What is minimised (hand frame, SI units):

    E(x) = reference_energy(x, params)                  (xsim.hand_models.energy, stretch + bending)
         - sum_i m_i g . (R x_i + p)                    (gravity potential m g z_world; only with gravity)

* Roll links of the final stage (``hand.schedule.final_pairs``) are zero-length hard
  constraints, as in the Warp solver (``solve_links``: |x_j - x_i| <= gap, gap -> 0): they are
  eliminated, every connected group of linked vertices (union-find via
  ``scipy.sparse.csgraph.connected_components``) shares one position.
* Held vertices are those the backend makes kinematic in this scene: the apex always
  (inverse mass 0, at the hand-frame origin), the grip vertices only in scenes with
  ``hand.grip`` (not the roll scene); they keep their hand-frame places.
* Gravity: scene.effects.gravity, 9.81 m/s^2 along world -z; R, p from ``scene.hand_rotation()``
  and ``scene.hand.position`` (the roll scene hangs the hand apex up, cone axis pointing down).
* Minimiser: scipy L-BFGS-B (jac=True, ftol 0, gtol 1e-10 x the largest force component on the
  ideal cone, the same tolerance for every start), then scipy trust-exact and Newton steps with
  an energy line search, both with a finite-difference Hessian of the analytic gradient
  (central differences, compressed by a distance-2 colouring), on the slice transverse to the
  rigid rotations about the held apex (all three without gravity, the spin about the vertical
  with it: null modes of E). The smallest eigenvalue of that Hessian at the end tells whether
  the point is a strict local minimum.

Starts: (a) the ideal developable cone ``hand.cone.positions(mesh)`` (already in the hand frame:
apex at the origin, axis +z); (b) with ``--from-warp``, the Warp backend's own rolled rest shape
(``roll_to_rest``, CPU, under 10 s per roll on this machine), whose metrics are printed too; (c) with
``--jitter MM``, the ideal cone plus seeded Gaussian noise of that size (a probe for other minima).

    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 60 80 100
    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 80 --no-gravity
    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 60 80 100 --from-warp

Columns: half-angle (deg) and rim diameter (mm) of the fitted cone and rim circle, out-of-round
(mm, max minus min rim radius), the largest residual force component on a free position after
the minimisation (N; for the Warp row: at the Warp positions with each linked group averaged),
the energy (J; elastic + gravity potential sum m g z_world, i.e. measured from world z = 0 with the
apex at 0.3 m; its stretch and bending parts and the largest edge strain follow), the smallest
non-null Hessian eigenvalue (N/m; > 0: a strict local minimum) and the number of null modes.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from scipy.optimize import minimize
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from xsim.hand_models import reference_energy_and_gradient
from xsim.metrics import shape_metrics
from xsim.scene import roll_scene

GRAVITY = 9.81  # m/s^2, the magnitude every backend uses (xsim/backends/warp/model.py)


class Reduced:
    """The sheet with linked groups merged and held vertices fixed; variables are (n_free, 3)."""

    def __init__(self, scene, gravity: bool):
        self.scene = scene
        self.hand = hand = scene.hand_model()
        self.params = hand.params
        n = hand.mesh.n_vertices
        pairs = hand.schedule.final_pairs if scene.effects.roll_links else np.zeros((0, 2), int)
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        self.n_groups, self.label = connected_components(graph, directed=False)
        held = [hand.mesh.apex]
        if scene.hand.grip:
            held += list(hand.mount.grip)
        self.held_vertices = np.asarray(held, int)
        held_groups = np.unique(self.label[self.held_vertices])
        self.is_free_group = np.ones(self.n_groups, bool)
        self.is_free_group[held_groups] = False
        self.free_groups = np.flatnonzero(self.is_free_group)
        self.group_size = np.bincount(self.label, minlength=self.n_groups)
        # Gravity in the hand frame: the potential of vertex i is -m_i g_w . (R x_i + p).
        R = scene.hand_rotation()
        p = np.asarray(scene.hand.position, float)
        g_world = np.array([0.0, 0.0, -GRAVITY]) if (gravity and scene.effects.gravity) else np.zeros(3)
        self.g_hand = R.T @ g_world
        self.g_const = -float(self.params.mass.sum() * (g_world @ p))
        self.held_x = None

    # --- mapping between the full sheet and the reduced variables ---------------------------
    def groups_from_full(self, x: np.ndarray) -> np.ndarray:
        """Group positions: the mean of each group's members (coincident when links are closed)."""
        acc = np.zeros((self.n_groups, 3))
        np.add.at(acc, self.label, x)
        return acc / self.group_size[:, None]

    def set_held(self, x_full: np.ndarray) -> None:
        """Held groups keep these positions (the apex at the hand origin; the grip, if any)."""
        groups = self.groups_from_full(x_full)
        groups[self.label[self.hand.mesh.apex]] = 0.0  # the hand holds the apex at its origin
        self.held_x = groups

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
        elements = [self.params.hinges, self.params.edges]
        A = np.eye(n, dtype=bool)
        for el in elements:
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


def null_basis(red: Reduced, z: np.ndarray) -> np.ndarray:
    """Orthonormal basis (columns) of the complement of the rigid rotations at z."""
    zr = z.reshape(-1, 3)
    Q = np.stack([np.cross(a, zr).ravel() for a in red.null_axes()], axis=1) if len(red.null_axes()) \
        else np.zeros((len(z), 0))
    if Q.shape[1] == 0:
        return np.eye(len(z))
    Qo, _ = np.linalg.qr(Q)
    # Complement: the last n - k left singular vectors of I - Qo Qo^T.
    U, _, _ = np.linalg.svd(np.eye(len(z)) - Qo @ Qo.T)
    return U[:, : len(z) - Q.shape[1]]


def minimise(red: Reduced, x_start: np.ndarray, maxiter: int, force_scale: float, rel_gtol: float = 1e-10):
    """L-BFGS-B into the basin, then Newton steps (FD Hessian, energy line search) on the slice
    transverse to the rigid rotations about the apex."""
    red.set_held(x_start)
    z0 = red.groups_from_full(x_start)[red.free_groups].ravel()
    gtol = rel_gtol * force_scale
    t0 = time.perf_counter()
    sol = minimize(red.energy_and_gradient, z0, jac=True, method="L-BFGS-B",
                   options={"maxiter": maxiter, "maxfun": 4 * maxiter, "gtol": gtol, "ftol": 0.0,
                            "maxcor": 50})
    z1 = sol.x
    B = null_basis(red, z1)

    def fy(y):
        e, g = red.energy_and_gradient(z1 + B @ y)
        return e, B.T @ g

    def hy(y):
        return B.T @ red.hessian(z1 + B @ y) @ B

    # Newton with an energy line search. The merit must be E, not |grad|: a linear step along
    # the soft (rotation-like, bending) modes stretches the stiff springs to second order, which
    # raises |grad| for one step although E falls as the quadratic model predicts.
    # First a trust region (scipy trust-exact), robust far from the minimum, where the
    # Hessian may be indefinite; it stops early near the minimum ("bad approximation"), where
    # the line-searched Newton steps below finish.
    tr = minimize(fy, np.zeros(B.shape[1]), jac=True, hess=hy, method="trust-exact",
                  options={"gtol": gtol, "maxiter": 400})
    y = tr.x
    e, gy = fy(y)
    newton = 0
    rounding = 8 * np.finfo(float).eps * abs(e)
    for _ in range(30):
        if np.abs(gy).max() < gtol:
            break
        lam, V = np.linalg.eigh(hy(y))
        c = V.T @ gy
        p = -V @ (c / np.maximum(np.abs(lam), 1e-12 * np.abs(lam).max()))  # |lambda|: descent
        t, accepted = 1.0, False
        while t > 1e-8:
            e1, g1 = fy(y + t * p)
            if e1 < e - rounding or (e1 <= e + rounding and np.abs(g1).max() < np.abs(gy).max()):
                accepted = True
                break
            t *= 0.5
        if not accepted:
            break
        y, e, gy = y + t * p, e1, g1
        newton += 1
    z = z1 + B @ y
    e, g = red.energy_and_gradient(z)
    lam = np.linalg.eigvalsh(hy(y))
    return {
        "x": red.full(z), "energy": e, "gmax": float(np.abs(g).max()),
        "lbfgs_nit": int(sol.nit), "lbfgs_gmax": float(np.abs(sol.jac).max()), "gtol": gtol, "newton": newton, "tr_nit": int(tr.nit),
        "lam_min": float(lam.min()), "n_null": red.null_axes().shape[0], "lam_max": float(lam.max()),
        "wall_s": time.perf_counter() - t0,
    }


def warp_rest(roll: float, gravity: bool):
    from xsim.backends.warp import WarpBackend
    from xsim.rollout import roll_to_rest

    sim = WarpBackend.build(roll_scene(roll, gravity=gravity))
    res = roll_to_rest(sim)
    return sim.sheet_in_hand_frame(), res


def split(hand, x) -> str:
    """Stretch and bending parts of the reference energy and the largest edge strain."""
    prm = hand.params
    e_s = reference_energy_and_gradient(x, replace(prm, k_bend=0 * prm.k_bend), gradient=False)[0]
    e_b = reference_energy_and_gradient(x, replace(prm, k_stretch=0 * prm.k_stretch), gradient=False)[0]
    length = np.linalg.norm(x[prm.edges[:, 1]] - x[prm.edges[:, 0]], axis=1)
    strain = np.abs(length / prm.rest_length - 1).max()
    return f"E_stretch {e_s:.2e} J, E_bend {e_b:.3e} J, max strain {strain:.1e}"


def row(label, m, gmax, energy, lam_min=None, n_null=None, extra=""):
    lam = f"{lam_min:10.3g}" if lam_min is not None else f"{'':>10}"
    nn = f"{n_null:4d}" if n_null is not None else f"{'':>4}"
    return (f"{label:<28} {m.half_angle_deg:9.3f} {m.rim_diameter_mm:9.3f} {m.out_of_round_mm:8.3f} "
            f"{gmax:10.2e} {energy:12.6e} {lam} {nn}  {extra}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rolls", type=float, nargs="+", default=[60.0, 80.0, 100.0])
    ap.add_argument("--no-gravity", action="store_true", help="minimise the elastic energy alone")
    ap.add_argument("--from-warp", action="store_true", help="also start from the Warp backend's rest shape")
    ap.add_argument("--jitter", type=float, default=0.0, help="also start from the ideal cone + noise (mm)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rings", default=None, help="sheet rings: an integer, coarse, default or fine")
    ap.add_argument("--rim-steps", type=int, default=None, help="vertices around the rim (default 72)")
    ap.add_argument("--maxiter", type=int, default=5000, help="L-BFGS-B iterations before the Newton polish")
    args = ap.parse_args()
    gravity = not args.no_gravity

    print(f"static equilibrium of the reference energy, gravity {'on' if gravity else 'off'}; "
          "links eliminated (hard), apex held at the hand origin")
    head = (f"{'roll / start':<28} {'half deg':>9} {'rim mm':>9} {'oor mm':>8} {'max|F| N':>10} "
            f"{'E J':>12} {'lam_min':>10} {'null'}")
    for roll in args.rolls:
        scene = roll_scene(roll, gravity=gravity)
        if args.rings is not None:
            scene = scene.with_updates(**{"hand.sheet.rings": int(args.rings) if args.rings.isdigit() else args.rings})
        if args.rim_steps is not None:
            scene = scene.with_updates(**{"hand.sheet.rim_steps": args.rim_steps})
        red = Reduced(scene, gravity)
        hand = red.hand
        cone = hand.cone
        print()
        print(f"roll {roll:g} deg: ideal half-angle {np.rad2deg(cone.half_angle):.3f} deg, rim "
              f"{1e3 * cone.rim_diameter:.3f} mm; {hand.mesh.n_vertices} vertices, "
              f"{len(hand.schedule.final_pairs)} links -> {len(red.free_groups)} free positions")
        print(head)
        x_cone = cone.positions(hand.mesh)
        red.set_held(x_cone)
        e, g = red.energy_and_gradient(red.groups_from_full(x_cone)[red.free_groups].ravel())
        force_scale = float(np.abs(g).max())  # gtol of every start is relative to this
        print(row("ideal cone (start a)", shape_metrics(hand, x_cone), float(np.abs(g).max()), e,
                  extra=f"({split(hand, x_cone)})"))
        starts = [("min from ideal cone", x_cone)]
        if args.jitter > 0:
            rng = np.random.default_rng(args.seed)
            xj = x_cone + rng.normal(0, 1e-3 * args.jitter, x_cone.shape)
            starts.append((f"min from cone+{args.jitter:g}mm noise", xj))
        if args.from_warp:
            t0 = time.perf_counter()
            xw, res = warp_rest(roll, gravity)
            red.set_held(xw)
            e, g = red.energy_and_gradient(red.groups_from_full(xw)[red.free_groups].ravel())
            print(row("warp roll_to_rest", shape_metrics(hand, xw), float(np.abs(g).max()), e,
                      extra=f"({split(hand, xw)}; settled {res.settled}, drift {res.half_angle_drift_deg_per_s:+.3f} deg/s, "
                            f"link gap {res.max_link_gap_mm:.3f} mm, oor in result {res.out_of_round_mm:.3f}, "
                            f"{time.perf_counter() - t0:.0f} s)"))
            starts.append(("min from warp", xw))
        for label, x0 in starts:
            out = minimise(red, x0, args.maxiter, force_scale)
            gap = np.linalg.norm(out["x"][hand.schedule.final_pairs[:, 0]] - out["x"][hand.schedule.final_pairs[:, 1]],
                                 axis=1).max()
            print(row(label, shape_metrics(hand, out["x"]), out["gmax"], out["energy"], out["lam_min"], out["n_null"],
                      extra=f"({split(hand, out['x'])}; L-BFGS {out['lbfgs_nit']} it, max|F| {out['lbfgs_gmax']:.1e} N; gtol "
                            f"{out['gtol']:.1e} N; trust-exact {out['tr_nit']} + Newton {out['newton']} it; eig max {out['lam_max']:.1e}; "
                            f"link gap {1e3 * gap:.0e} mm; {out['wall_s']:.0f} s)"))


if __name__ == "__main__":
    main()
