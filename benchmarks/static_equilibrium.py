"""Static equilibrium of the rolled sheet: a direct minimisation of the model's energy, no dynamics.

Question: is the out-of-roundness of the Warp backend's rolled cone (about 2.2 mm at rolls 80
and 100) the abstract sheet model's own rest shape, or a solver that has not reached it?
This script finds the model's static equilibrium without any time stepping and measures it
with the same function every roll result uses (``xsim.metrics.shape_metrics``). The method lives
in the package: ``xsim.hand_models.equilibrium`` (the minimiser) and ``xsim.backends.static`` (the
scene -> problem mapping; also the ``static`` backend of ``xsim validate``); this is a thin caller.

What is minimised (hand frame, SI units):

    E(x) = reference_energy(x, params)                  (xsim.hand_models.energy, stretch + bending)
         - sum_i m_i g . (R x_i + p)                    (gravity potential m g z_world; only with gravity)

* Roll links of the final stage (``hand.schedule.final_pairs``) are zero-length hard
  constraints, as in the Warp solver (``solve_links``: |x_j - x_i| <= gap, gap -> 0): they are
  eliminated, every connected group of linked vertices (union-find via
  ``scipy.sparse.csgraph.connected_components``) shares one position.
* Held vertices are those the backend makes kinematic in this scene: the apex always
  (inverse mass 0, at the hand-frame origin), the grip vertices only in scenes with
  ``hand.grip`` (the roll scene's default; ``--grip``); they keep their hand-frame places.
  Without ``--grip`` this script holds the apex alone (the roll scene's ``--hang`` diagnosis).
* Gravity: scene.effects.gravity, ``xsim.hand_models.GRAVITY`` (9.81 m/s^2) along
  world -z; R, p from ``scene.hand_rotation()`` and ``scene.hand.position`` (the roll scene
  hangs the hand apex up, cone axis pointing down).
* Minimiser: Newton's method with the exact sparse Hessian of E (``reference_hessian``; springs
  and hinges, the hinges' second derivative of the dihedral angle included), a sparse LDL^T
  (SuperLU, diagonal pivots; shifted where the Hessian is indefinite) and a non-monotone energy
  line search, to gtol 1e-10 x the largest force component on the ideal cone (the same tolerance
  for every start), on a slice transverse to the rigid rotations about the held apex (all
  three without gravity, the spin about the vertical with it: null modes of E); ``--maxiter N``
  runs N scipy L-BFGS-B iterations first (default none). The smallest eigenvalue of the
  Hessian on the complement of those rotations at the end (sparse shift-invert ARPACK) tells
  whether the point is a strict local minimum.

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

import numpy as np

from xsim.backends.static import force_scale, reduced_sheet
from xsim.hand_models.equilibrium import energy_split, minimise
from xsim.metrics import shape_metrics
from xsim.scene import roll_scene


def warp_rest(scene):
    from xsim.backends.warp import WarpBackend
    from xsim.roll import roll_to_rest

    sim = WarpBackend.build(scene)
    res = roll_to_rest(sim)
    return sim.sheet_in_hand_frame(), res


def split(hand, x) -> str:
    """Stretch and bending parts of the reference energy and the largest edge strain."""
    e_s, e_b, strain = energy_split(hand.params, x)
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
    ap.add_argument("--grip", action="store_true", help="hold ring 1 and the seam as the mount does (default: apex alone)")
    ap.add_argument("--maxiter", type=int, default=0, help="L-BFGS-B iterations before Newton (default none)")
    args = ap.parse_args()
    gravity = not args.no_gravity

    print(f"static equilibrium of the reference energy, gravity {'on' if gravity else 'off'}; "
          "links eliminated (hard), " + ("ring 1 and the seam held on the ideal cone" if args.grip else "apex held at the hand origin"))
    head = (f"{'roll / start':<28} {'half deg':>9} {'rim mm':>9} {'oor mm':>8} {'max|F| N':>10} "
            f"{'E J':>12} {'lam_min':>10} {'null'}")
    for roll in args.rolls:
        scene = roll_scene(roll, gravity=gravity, grip=args.grip)
        if args.rings is not None:
            scene = scene.with_updates(**{"hand.sheet.rings": int(args.rings) if args.rings.isdigit() else args.rings})
        if args.rim_steps is not None:
            scene = scene.with_updates(**{"hand.sheet.rim_steps": args.rim_steps})
        hand = scene.hand_model()
        red = reduced_sheet(scene, hand)
        cone = hand.cone
        print()
        print(f"roll {roll:g} deg: ideal half-angle {np.rad2deg(cone.half_angle):.3f} deg, rim "
              f"{1e3 * cone.rim_diameter:.3f} mm; {hand.mesh.n_vertices} vertices, "
              f"{len(hand.schedule.final_pairs)} links -> {len(red.free_groups)} free positions")
        print(head)
        x_cone = cone.positions(hand.mesh)
        scale = force_scale(red, x_cone)  # gtol of every start is relative to this
        e, _ = red.energy_and_gradient(red.reduce(x_cone))
        print(row("ideal cone (start a)", shape_metrics(hand, x_cone), scale, e,
                  extra=f"({split(hand, x_cone)})"))
        starts = [("min from ideal cone", x_cone)]
        if args.jitter > 0:
            rng = np.random.default_rng(args.seed)
            xj = x_cone + rng.normal(0, 1e-3 * args.jitter, x_cone.shape)
            starts.append((f"min from cone+{args.jitter:g}mm noise", xj))
        if args.from_warp:
            t0 = time.perf_counter()
            xw, res = warp_rest(scene)  # the same sheet (--rings, --rim-steps) as the minimum
            red.set_held(xw)
            e, g = red.energy_and_gradient(red.reduce(xw))
            print(row("warp roll_to_rest", shape_metrics(hand, xw), float(np.abs(g).max()), e,
                      extra=f"({split(hand, xw)}; settled {res.settled}, drift {res.half_angle_drift_deg_per_s:+.3f} deg/s, "
                            f"link gap {res.max_link_gap_mm:.3f} mm, oor in result {res.out_of_round_mm:.3f}, "
                            f"{time.perf_counter() - t0:.0f} s)"))
            starts.append(("min from warp", xw))
        for label, x0 in starts:
            out = minimise(red, x0, 1e-10 * scale, lbfgs_maxiter=args.maxiter)
            pairs = hand.schedule.final_pairs
            gap = np.linalg.norm(out.x[pairs[:, 0]] - out.x[pairs[:, 1]], axis=1).max()
            print(row(label, shape_metrics(hand, out.x), out.gmax, out.energy, out.lam_min, out.n_null,
                      extra=f"({split(hand, out.x)}; L-BFGS {out.lbfgs_nit} it, max|F| {out.lbfgs_gmax:.1e} N; gtol "
                            f"{out.gtol:.1e} N; Newton {out.newton} it ({out.newton_shifted} shifted, "
                            f"{out.newton_message}); eig max {out.lam_max:.1e}; "
                            f"link gap {1e3 * gap:.0e} mm; {out.wall_s:.1f} s)"))


if __name__ == "__main__":
    main()
