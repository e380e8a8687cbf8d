"""xsim's own sheet solver in Warp: exactly the abstract model, on CPU or CUDA, many worlds at once.

Solver choice: XPBD (Macklin, Mueller and Chentanez 2016) with small substeps (Macklin et al.
2019), Gauss-Seidel over a greedy graph colouring of the springs and of the dihedral hinges.

Why this method:

* Stiffness. Real polypropylene has E t ~ 3e5 N/m; the default mesh's springs reach
  k_s ~ 4e6 N/m on vertices of ~1e-6 kg, so an explicit step would need ~0.5 us. XPBD treats a
  spring of stiffness k as a constraint of compliance 1/k: stable at any step, and at
  h = 0.1 ms the springs behave as the near-inextensible constraints they are, while the soft
  hinges (k_b ~ 1e-4 to 1e-2 N m) reduce to explicit forces with exactly the reference energy's
  gradient. The energy is eq. (2) of the paper, term by term (``elastic_energy_and_gradient``
  runs the solver's own element functions and is tested against the NumPy reference).
* Gauss-Seidel by colours, not atomics. Applying all constraints at once with atomic adds
  diverged with stiff bending plus contacts (backend-facts); Jacobi averaging is stable but
  converges several times slower on the stiff spring network. Colouring keeps Gauss-Seidel's
  convergence and still runs each colour fully in parallel (8 spring colours and 16 hinge
  colours on the default mesh; the apex is held by the hand, so its 72-edge fan needs no colours
  of its own). Contacts, whose graph changes every substep, are the one place that uses atomics,
  with the Jacobi average.
* Why not VBD: vertex block descent would also run the exact energy, but with k_s m^-1 h^2 ~ 1e7
  its per-vertex Newton steps are dominated by the springs and propagate strain one vertex per
  sweep; XPBD's constraint (dual) form stays well conditioned in that limit.
* Damping is the reference's stiffness-proportional Rayleigh damping, which in XPBD is the factor
  gamma = damping_s / h per constraint (a stated deviation: the damping uses the Gauss-Newton
  part of K).

Precision: positions, velocities and all solver arithmetic are float64 by default (setting
``precision``). In float32 the positions are world coordinates of ~0.3 m (ulp 3e-8 m) and
XPBD's velocity is a difference of positions, so at h = 25 us gravity's change per substep fell
below float32 resolution (released balls never fell) and at h = 100 us velocities resolved
only to ~3e-4 m/s. float64 costs ~10-20 % on this CPU (measured in benchmarks/bench_warp.py);
``precision = "float32"`` stays available for GPU throughput.

Angular momentum: an XPBD position update conserves angular momentum only to first order (it
adds dlam sum_i grad_i C x v_i). Held by its apex alone, the hanging cone's spin about its axis
is a free mode, and the stiff hinges' error drove it at ~0.2-0.5 rad/s (more with more
substeps or iterations). Every hinge and spring update now cancels its own error with a rigid
rotation of its free vertices about their centre of mass (``conserve_angular_momentum``); the
spin stays below 0.002 rad/s (tests/backends/test_warp.py). Only free vertices count and turn, and only
in hinges with at most one held vertex: a point hold (the apex) takes no torque about axes
through it, while a hinge with two held vertices (an edge on the grip) is held against turning.
(An earlier version corrected every hinge and counted held vertices: it inverted a
one-free-vertex "inertia" of rounding noise, which blew up every float64 run with a gripped
sheet within one step, the ball scenes' former "float64 contact bug", and turned pairs of free
vertices against the springs, which blew up Warp scoops of bowl-big: measured, 0 -> 9 of 10
scooped and stable after the fix.)

Held by the mount (the roll scene's default) the cone settles at every bucket 20-120; held by
the apex alone (``--hang``) at rolls 20 / 40 / 60 its axis still turns 10.5 / 4.8 / 1.9 deg/s
about the vertical at the end of the settle, at the model's tilt within 0.7 deg (measured), so
those results say ``settled = false``.

Roll links are zero-length hard constraints switched per stage; a newly switched link may close
its gap at ``link_close_speed`` (so a 4 mm grid step closes in ~20 ms, not in one substep).
Mount vertices (apex; the grip after ``engage_grip``) are kinematic and follow the hand frame.
Contacts exist only for the scene's effects: ball-sheet (closest point on every face of the
world), ball-ball (each ball's neighbours within a step's reach, listed from its world's balls in index
order once a step and again wherever a ball went farther: every pair's contacts, and a batched
world sums as a separate run), the table plane z = ``table_height``,
and balls and sheet vertices against the scene's container (a closed ``wp.Mesh``, ``mesh_query_point_sign_normal``),
all with Coulomb friction. ``get_state`` / ``set_state`` snapshot and resume a simulation exactly.
"""

import contextlib as _contextlib
import os as _os

from ..native_output import captured as _captured

# Warp's banner and per-module load lines are noise in xsim's output; XSIM_WARP_VERBOSE=1 keeps them.
# Warp initialises here, not at the first build: its C-level warnings (no CUDA driver) are printed
# then, and are kept in the result documents (``native_output.messages()``), off the terminal.
_VERBOSE = bool(_os.environ.get("XSIM_WARP_VERBOSE"))
try:
    with _contextlib.nullcontext() if _VERBOSE else _captured("warp"):
        import warp as _wp

        if not _VERBOSE:
            _wp.config.log_level = _wp.LOG_WARNING
        _wp.init()
except ImportError:  # backend.py says so in the registry's terms
    _wp = None

from .backend import WarpBackend, WarpBatchSimulation, WarpSimulation  # noqa: E402
from .solver import elastic_energy_and_gradient  # noqa: E402

__all__ = ["WarpBackend", "WarpSimulation", "WarpBatchSimulation",
           "elastic_energy_and_gradient"]
