"""Static reference backend: the sheet's static equilibrium by direct energy minimisation, no dynamics.

Method (the maths is ``xsim.hand_models.equilibrium``; this module maps a scene onto it). In the
hand frame, SI units, minimise

    E(x) = reference_energy(x, params) - sum_i m_i g . (R x_i + p)

(``xsim.hand_models.reference_energy_and_gradient``: stretch + bending; the gravity potential
m g z_world with g = ``xsim.hand_models.GRAVITY`` along world -z, only with effects.gravity; R, p the
scene's hand pose). The roll stage's links are zero-length hard constraints, eliminated: every
connected group of linked vertices shares one position. Newton's method with the exact sparse
Hessian (modified where indefinite, non-monotone line search), from the start shape; the
smallest non-null eigenvalue of the reduced Hessian checks for a strict local minimum.
``benchmarks/static_equilibrium.py`` calls the same functions.

Held: the apex always, at the hand origin; the grip vertices only in scenes with ``hand.grip``,
at ``Simulation.grip_targets(stage)``. An effect with no bearing on a rest state is accepted as
done: ``sheet_damping`` (it only dissipates motion). sheet_stretch / sheet_bending switched off
drop that term from E.

Refused: particles, contacts of any kind, friction, table, container, hand motion (the
``hand_motion`` effect by ``Backend.check_effects``; a scene with a trajectory at build;
``set_hand_pose`` after build raises ``SceneError``). Balls, contacts and a moving hand have
no static equilibrium of the sheet alone.

Time and stages, shaped so that ``xsim.roll.roll_to_rest`` runs unchanged:

* ``step(n)`` only advances simulated time by n nominal steps of ``dt``; nothing moves.
* ``set_roll_stage(k)`` marks the equilibrium of stage k's links as wanted; ``sheet_vertices()``
  returns it (world frame), solved lazily on the first call and memoised per stage.
* Final stage: minimised from the ideal developable cone ``hand.cone.positions(mesh)``, exactly
  as the benchmark starts, so it reproduces the benchmark's figures.
* Stage 0 returns the flat pre-cone start; an intermediate stage k returns the ideal developable
  cone of its overlap (k grid steps), which closes its links exactly, but is not minimised:
  roll_to_rest asks for vertices after every stage (a finiteness check) and a minimisation
  costs about a second per stage, while the final minimum does not depend on them (it starts
  from the ideal cone, not from the previous stage). ``solve_intermediate = true`` minimises
  every stage from its own ideal cone instead; ``diagnostics().static["kind"]`` says which the
  current stage's shape is ("start", "ideal cone" or "minimum").

Settled means converged. A drift is never seen (the shape does not change with time), so the
result is honest only through what the final stage reports:

* converged (largest residual force on a free position <= gtol) and strict minimum: the
  minimum; stable and settled.
* converged, but the smallest non-null eigenvalue <= 0 (a saddle or a degenerate point, which
  the sheet would leave): the point is returned and ``_engine_warnings`` says "instability:
  ..."; roll_to_rest reports it unstable (failure names it), not settled, shape NaN.
* not converged: ``sheet_vertices()`` is NaN (there is no rest shape to report) and the warning
  reads "not converged: ..."; roll_to_rest then reports "non-finite positions in stage N",
  unstable, not settled, shape NaN; ``diagnostics().warnings`` holds the reason and
  ``last_iterate()`` the minimiser's last point (hand frame).

Solver figures (iterations, residual force, gtol, eigenvalues, energy, solve time, cache) are in
``diagnostics().static`` (the result's ``diagnostics["static"]`` in JSON).

Cache: a final-stage (or any solved) minimum is stored in ``$XDG_CACHE_HOME/xsim/static`` (else
``~/.cache/xsim/static``) as JSON (floats written with repr, so the positions load back bit for
bit; no pickle), written atomically (``xsim.io.atomic_write_bytes``), named by a SHA-256 of the
inputs: method version, scipy and numpy versions, mesh vertices and faces, the sheet parameters
(as the scene's effects leave them), the stage's links, held vertices and their places, the
start, gravity in the hand frame, hand pose, roll and stage, and the solver settings. A cache
hit adds "cached static minimum <path>" to the diagnostics' warnings and ``"cache": {"hit":
true, "path": ...}`` to ``diagnostics().static``. ``XSIM_NO_CACHE=1`` or the setting
``cache = false`` disables reading and writing it.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..hand_models import GRAVITY, Hand, ideal_cone
from ..hand_models.equilibrium import EquilibriumResult, ReducedSheet, minimise
from ..io import atomic_write_bytes
from ..scene import Scene, SceneError
from .base import Backend, Deviation, Diagnostics, Simulation

__all__ = [
    "METHOD_VERSION",
    "StaticBackend",
    "StaticDiagnostics",
    "StaticSimulation",
    "cache_folder",
    "force_scale",
    "reduced_sheet",
    "sheet_parameters",
    "start_positions",
]

METHOD_VERSION = "xsim-static-3"  # part of the cache key: change it when the method changes
_SOLVER_KEYS = ("gtol_rel", "lbfgs_maxiter", "lbfgs_maxcor", "newton_polish", "newton_maxiter",
                "newton_memory")


def _scipy_version() -> str:
    import scipy

    return scipy.__version__


def cache_folder() -> Path | None:
    """``$XDG_CACHE_HOME/xsim/static`` (an absolute XDG_CACHE_HOME), else ``~/.cache/xsim/static``;
    None when ``XSIM_NO_CACHE`` is set to anything but "" or "0"."""
    if os.environ.get("XSIM_NO_CACHE", "") not in ("", "0"):
        return None
    base = os.environ.get("XDG_CACHE_HOME", "")
    root = Path(base) if base and os.path.isabs(base) else Path.home() / ".cache"
    return root / "xsim" / "static"


# ---- the scene -> minimisation problem (shared with benchmarks/static_equilibrium.py) --------------
def sheet_parameters(scene: Scene, hand: Hand):
    """The hand's sheet parameters with the terms the scene switches off set to zero."""
    params = hand.params
    if not scene.effects.sheet_stretch:
        params = replace(params, k_stretch=0 * params.k_stretch)
    if not scene.effects.sheet_bending:
        params = replace(params, k_bend=0 * params.k_bend)
    return params


def reduced_sheet(scene: Scene, hand: Hand | None = None, stage: int | None = None,
                  params=None) -> ReducedSheet:
    """Stage ``stage``'s links (default: the final stage's; none without roll_links) merged, the
    apex (and, with ``hand.grip``, the grip) held, gravity of the scene's hand pose."""
    hand = hand or scene.hand_model()
    params = params if params is not None else sheet_parameters(scene, hand)
    stage = hand.schedule.steps if stage is None else stage
    if scene.effects.roll_links and stage > 0:
        pairs = hand.schedule.stages[stage - 1]
    else:
        pairs = np.zeros((0, 2), int)
    held = [hand.mesh.apex] + (list(hand.mount.grip) if scene.hand.grip else [])
    R = scene.hand_rotation()
    p = np.asarray(scene.hand.position, float)
    g_world = np.array([0.0, 0.0, -GRAVITY]) if scene.effects.gravity else np.zeros(3)
    return ReducedSheet(params, pairs, np.asarray(held, int), R.T @ g_world,
                        -float(params.mass.sum() * (g_world @ p)))


def start_positions(hand: Hand, stage: int) -> np.ndarray:
    """Ideal developable cone (hand frame) the minimiser starts from: the hand's own cone at the
    final stage (the benchmark's start), the cone of the stage's overlap before it."""
    if stage >= hand.schedule.steps:
        return hand.cone.positions(hand.mesh)
    return ideal_cone(stage * hand.schedule.step_rad, hand.mesh.radius).positions(hand.mesh)


def force_scale(red: ReducedSheet, x: np.ndarray, targets: np.ndarray | None = None) -> float:
    """Largest force component on a free position at ``x`` (N): gtol is relative to it at the start."""
    red.set_held(x, targets)
    return float(np.abs(red.energy_and_gradient(red.reduce(x))[1]).max())


# ---- backend --------------------------------------------------------------------------------------
class StaticBackend(Backend):
    name = "static"
    CAPABILITIES = frozenset({"gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links", "exact"})

    @classmethod
    def version(cls) -> str:
        return f"scipy {_scipy_version()}"

    @classmethod
    def default_settings(cls) -> dict[str, Any]:
        return {
            "dt": 0.01,  # s, nominal: step() only counts time (the minimum does not move)
            "gtol_rel": 1e-10,  # force tolerance, relative to the largest force on the start cone
            "lbfgs_maxiter": 0,  # L-BFGS-B iterations before Newton (0: none, Newton from the start)
            "lbfgs_maxcor": 50,
            "newton_polish": True,  # Newton with the exact sparse Hessian (after L-BFGS-B, if any)
            "newton_maxiter": 300,
            "newton_memory": 10,  # iterates the non-monotone line search looks back on (1: monotone)
            "solve_intermediate": False,  # minimise every stage, not only the final one
            "cache": True,
        }

    @classmethod
    def _build(cls, scene: Scene, settings: dict) -> StaticSimulation:
        if scene.trajectory is not None:
            raise SceneError("backend 'static' cannot simulate effect hand_motion: the scene has a "
                             "trajectory and a static minimum has no moving hand")
        for key in ("dt", "gtol_rel"):
            if not settings[key] > 0:
                raise SceneError(f"static setting {key}={settings[key]!r}: must be > 0")
        for key in ("lbfgs_maxcor", "newton_memory"):
            if settings[key] < 1:
                raise SceneError(f"static setting {key}={settings[key]!r}: must be >= 1")
        for key in ("lbfgs_maxiter", "newton_maxiter"):
            if settings[key] < 0:
                raise SceneError(f"static setting {key}={settings[key]!r}: must be >= 0")
        return StaticSimulation(scene, settings)


@dataclass
class StaticDiagnostics(Diagnostics):
    static: dict = field(default_factory=dict)  # the current stage's solver figures


@dataclass
class _StageShape:
    kind: str  # "start", "ideal cone" or "minimum"
    x: np.ndarray  # (N, 3) hand frame, what the minimiser ended at (or the stand-in)
    report: np.ndarray  # what sheet_vertices shows (NaN when not converged)
    info: dict
    warnings: list[str]


class StaticSimulation(Simulation):
    backend = "static"

    def __init__(self, scene: Scene, settings: dict):
        super().__init__(scene, settings)
        mat = self.hand.material
        if scene.effects.sheet_damping and (mat.damping_s > 0 or mat.mass_damping_per_s > 0):
            self.deviations.append(Deviation(
                "damping_s, mass_damping_per_s", f"{mat.damping_s:g} s, {mat.mass_damping_per_s:g} 1/s", "not used",
                "a rest state has no velocity: damping changes how a sheet comes to rest, not where"))
        self._pose = (self._hand_R.copy(), self._hand_p.copy())
        self._params = sheet_parameters(scene, self.hand)
        self._grip = None  # hand-frame grip targets, set per stage in scenes with hand.grip
        self._shapes: dict[tuple, _StageShape] = {}

    # ---- protocol ----------------------------------------------------------------------------
    def _step(self, n: int) -> None:
        pass  # nominal time only: the static minimum does not move

    def _activate_links(self, stage: int) -> None:
        pass  # the wanted stage is self.stage (set by set_roll_stage); solved when asked for

    def _set_grip_targets(self, targets: np.ndarray) -> None:
        self._grip = np.asarray(targets, float).copy()

    def _move_hand(self, R: np.ndarray, p: np.ndarray) -> None:
        self._hand_R, self._hand_p = self._pose[0].copy(), self._pose[1].copy()
        raise SceneError("backend 'static' cannot simulate effect hand_motion: the hand stays at the "
                         "scene's pose")

    def sheet_vertices(self) -> np.ndarray:
        return self.hand_to_world(self._shape(self.stage).report)

    def contact_objects(self) -> dict[str, int]:
        return {"balls": 0, "table": 0, "container": 0, "self_collision": 0}  # no contact at all

    def last_iterate(self) -> np.ndarray:
        """Hand-frame positions the minimiser ended at for the current stage (also when not converged)."""
        return self._shape(self.stage).x.copy()

    def _engine_warnings(self) -> list[str]:
        return list(self._shape(self.stage).warnings)

    def diagnostics(self) -> StaticDiagnostics:
        d = super().diagnostics()
        return StaticDiagnostics(**asdict(d), static=json.loads(json.dumps(self._shape(self.stage).info)))

    # ---- the shapes ----------------------------------------------------------------------------
    def _held_targets(self, stage: int) -> np.ndarray | None:
        if not self.scene.hand.grip:
            return None
        return self._grip if self._grip is not None else self.grip_targets(stage)

    def _shape(self, stage: int) -> _StageShape:
        targets = self._held_targets(stage)
        memo = (stage, None if targets is None else targets.tobytes())
        if memo not in self._shapes:
            self._shapes[memo] = self._make_shape(stage, targets)
        return self._shapes[memo]

    def _make_shape(self, stage: int, targets: np.ndarray | None) -> _StageShape:
        hand = self.hand
        final = stage == hand.schedule.steps
        if stage == 0:
            x = hand.start_positions(self.scene.hand.precone_slope)
            return _StageShape("start", x, x, {"kind": "start", "stage": 0}, [])
        if not final and not self.settings["solve_intermediate"]:
            x = start_positions(hand, stage)
            return _StageShape("ideal cone", x, x, {"kind": "ideal cone", "stage": stage,
                                                    "note": "not minimised (only the final stage is)"}, [])
        return self._solve(stage, targets)

    def _solve(self, stage: int, targets: np.ndarray | None) -> _StageShape:
        s = self.settings
        red = reduced_sheet(self.scene, self.hand, stage, self._params)
        x0 = start_positions(self.hand, stage)
        gtol = s["gtol_rel"] * force_scale(red, x0, targets)
        key = self._cache_key(stage, red, x0, gtol)
        folder = cache_folder() if s["cache"] else None
        path = folder / f"{key}.json" if folder is not None else None
        if path is not None:
            cache: dict = {"hit": False, "path": str(path), "key": key}
        else:
            cache = {"hit": False, "path": None, "disabled": "XSIM_NO_CACHE" if s["cache"] else "cache=false"}
        loaded = self._read_cache(path, key) if path is not None else None
        warnings: list[str] = []
        if loaded is not None:
            x, summary = loaded
            cache["hit"] = True
            warnings.append(f"cached static minimum {path}")
        else:
            res: EquilibriumResult = minimise(
                red, x0, gtol, lbfgs_maxiter=s["lbfgs_maxiter"], lbfgs_maxcor=s["lbfgs_maxcor"],
                polish=s["newton_polish"], newton_maxiter=s["newton_maxiter"],
                newton_memory=s["newton_memory"], held_targets=targets)
            x, summary = res.x, res.summary()
            if path is not None:
                try:
                    self._write_cache(path, key, stage, x, summary)
                except OSError as err:
                    cache["write_error"] = str(err)
                    warnings.append(f"could not write the static cache {path}: {err}")
        info = {"kind": "minimum", "stage": stage, **summary, "cache": cache}
        report = x
        if not summary["converged"]:
            report = np.full_like(x, np.nan)
            warnings.insert(0, f"not converged: static minimum of stage {stage}: largest residual force "
                               f"{summary['max_force_N']:.2e} N > gtol {summary['gtol_N']:.2e} N after "
                               f"{summary['lbfgs_iterations']} L-BFGS-B and {summary['newton_iterations']} "
                               f"Newton iterations (Newton: {summary['newton_message']})")
        elif not summary["strict_minimum"]:
            warnings.insert(0, f"instability: the static equilibrium of stage {stage} is not a strict "
                               f"minimum (smallest non-null Hessian eigenvalue {summary['lam_min_N_per_m']:.3g} N/m)")
        return _StageShape("minimum", x, report, info, warnings)

    # ---- cache ---------------------------------------------------------------------------------
    def _cache_key(self, stage: int, red: ReducedSheet, x0: np.ndarray, gtol: float) -> str:
        h = hashlib.sha256()

        def put(name: str, value) -> None:
            a = np.ascontiguousarray(value)
            h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
            h.update(a.tobytes())

        h.update(f"{METHOD_VERSION}|scipy {_scipy_version()}|numpy {np.__version__}|".encode())
        mesh, prm = self.hand.mesh, self._params
        put("mesh.vertices", mesh.vertices.astype(np.float64))
        put("mesh.faces", mesh.faces.astype(np.int64))
        for name in ("edges", "hinges"):
            put(name, getattr(prm, name).astype(np.int64))
        for name in ("rest_length", "k_stretch", "rest_angle", "k_bend", "mass"):
            put(name, getattr(prm, name).astype(np.float64))
        put("pairs", red.pairs.astype(np.int64))
        put("held", red.held_vertices.astype(np.int64))
        put("held_x", red.held_x[~red.is_free_group].astype(np.float64))
        put("x0", np.asarray(x0, np.float64))
        put("g_hand", red.g_hand)
        put("g_const", np.float64(red.g_const))
        put("hand_R", self._pose[0])
        put("hand_p", self._pose[1])
        put("roll_rad", np.float64(self.hand.roll_rad))
        put("stage", np.int64(stage))
        put("gtol", np.float64(gtol))
        h.update(json.dumps({k: self.settings[k] for k in _SOLVER_KEYS}, sort_keys=True).encode())
        return h.hexdigest()

    def _read_cache(self, path: Path, key: str):
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            x = np.asarray(doc["x"], dtype=np.float64)
            summary = dict(doc["result"])
        except (OSError, ValueError, KeyError, TypeError):
            return None  # absent or unreadable: solve again (and overwrite)
        if doc.get("key") != key or x.shape != (self.hand.mesh.n_vertices, 3) or not np.isfinite(x).all():
            return None
        return x, summary

    def _write_cache(self, path: Path, key: str, stage: int, x: np.ndarray, summary: dict) -> None:
        doc = {
            "format": METHOD_VERSION, "key": key, "roll_deg": float(np.rad2deg(self.hand.roll_rad)),
            "stage": stage, "gravity": bool(self.scene.effects.gravity), "frame": "hand", "units": "m",
            "written": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "result": summary,
            "x": [[float(v) for v in row] for row in x],
        }
        atomic_write_bytes(path, (json.dumps(doc) + "\n").encode("utf-8"))
