"""``xsim bench``: what accuracy costs in time, per backend.

For each backend and roll angle the bench runs the staged roll (``xsim.roll.roll_to_rest``)
at a set of numerical settings and mesh resolutions and measures:

* the error of the rolled sheet against the backend's own finest setting (half-angle difference
  and symmetric Chamfer distance between the sheets, hand frame) and against the developable
  cone (half-angle error and Chamfer to the ideal cone's vertex positions);
* the error against the shared model's own answer: the rolled sheet of the backend with the
  ``exact`` capability (the ``static`` backend: the static minimum of the reference energy) for
  the same roll, mesh rings, gravity and hold (the mount's grip, the default, or the apex alone:
  ``--hang``), solved once per (roll, rings, gravity, grip) and kept in ``models``. Half-angle, rim, out-of-round and axis-tilt differences and the Chamfer distance
  in the cone frame are ``xsim validate``'s ``error_vs_model``; the bench adds the Chamfer in the
  hand frame and the elastic energy ratio: ``reference_energy`` (stretch + bending, eq. (2); no
  gravity potential) of the cell's final sheet over that of the model's minimum. The minimum is
  of elastic energy plus gravity potential, so the elastic part alone may sit a little below 1;
  a ratio well above 1 is elastic energy the backend has not relaxed (a too-soft solver);
* the wall time and the CPU time (``time.process_time``, all threads of this process) of the
  roll: on a shared machine the CPU time is the robust cost.

The sweep is one axis at a time around the backend's defaults (a full factorial is too long):
mesh rings, then each of ``dt``, ``substeps``, ``iterations`` that the backend's
``default_settings()`` has; ``BenchConfig.grid`` names settings axes to sweep as a full grid
instead (e.g. substeps x iterations), the other axes still one at a time. The backend's
"finest" cell combines the finest value of every axis. A cell that fails (NaN, blow-up,
refused) is a result with its reason, never an omission.

It also measures the cost of optional effects: the same scene with and without self-collision,
container contact, particle (ball-ball) contact and friction, where a backend can do them.

Every finished cell is written to the output JSON at once (atomically), and a rerun with the same
path resumes: cells whose spec matches are not run again. A roll cell written before the model
comparison and the CPU time were measured (no ``cell_version``, or an older one) is stale and is
run again: the sheets of non-finest cells are not kept, so its model comparison cannot be redone
from the JSON.
"""

from __future__ import annotations

import itertools
import json
import math
import platform
import time
import traceback
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..backends.base import REGISTRY, BackendUnavailable, backend_versions, get_backend
from ..hand_models import reference_energy
from ..io import write_json
from ..metrics import chamfer
from ..roll import roll_to_rest
from ..scene import Scene, SceneError, cup_scene, roll_scene
from .validate import error_vs_model

__all__ = [
    "BenchConfig",
    "SWEEP_AXES",
    "EFFECT_CASES",
    "plan_cells",
    "run_bench",
    "summarise",
    "pareto_front",
    "time_to_error",
    "plot_bench",
    "cheapest_within",
    "model_result",
    "model_backend",
    "HALF_ANGLE_TARGET_DEG",
    "MODEL_KEYS",
    "MODEL_TARGETS",
    "CELL_VERSION",
]

SWEEP_AXES = ("rings", "dt", "substeps", "iterations")
HALF_ANGLE_TARGET_DEG = 1.0  # "wall time to reach a half-angle error of at most 1 degree"
SHEET_DECIMALS = 7  # sheets stored to 0.1 um
CELL_VERSION = 2  # of a roll cell's keys: 2 added the model comparison and cpu_s (older ones are rerun)

# cell key -> key of validate's error_vs_model (the cell's value minus the model's)
MODEL_KEYS = {
    "half_angle_err_vs_model_deg": "half_angle_deg",
    "rim_err_vs_model_mm": "rim_diameter_mm",
    "out_of_round_err_vs_model_mm": "out_of_round_mm",
    "axis_tilt_err_vs_model_deg": "axis_tilt_deg",
    "chamfer_aligned_vs_model_mm": "chamfer_aligned_mm",  # each sheet in its own fitted cone's frame
}
# How close to the model a converged solver of it should come (half-angle deg, rim and
# out-of-round mm): the bench's "cheapest cell within the model's reach".
MODEL_TARGETS = {"half_angle_err_vs_model_deg": 0.3, "rim_err_vs_model_mm": 0.3, "out_of_round_err_vs_model_mm": 0.3}


@dataclass
class BenchConfig:
    """What to sweep. Factors multiply the backend's default value; rings are absolute."""

    backends: list[str]
    rolls_deg: list[float] = field(default_factory=lambda: [60.0])
    rings: list[int] = field(default_factory=lambda: [2, 3, 4, 6])
    dt_factors: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0, 4.0])
    substeps_factors: list[float] = field(default_factory=lambda: [0.5, 1.0, 2.0])
    iterations_factors: list[float] = field(default_factory=lambda: [0.25, 0.5, 1.0, 2.0])
    base_rings: int | None = None  # rings of the default cell and the settings sweeps (None: the scene's)
    gravity: bool = True
    grip: bool = True  # held by the mount (the roll scene's default); False: by the apex alone (--hang)
    effects: bool = True  # also measure the cost of optional effects
    effect_rings: int = 3
    effect_hold_s: float = 0.5  # s of ball contact timed in the particle effects
    grid: list[str] = field(default_factory=list)  # settings axes swept as a full grid, not one at a time
    model: bool = True  # compare every roll cell with the shared model's static minimum

    def as_dict(self) -> dict:
        return asdict(self)


# ---- planning ---------------------------------------------------------------------------------
def _default_rings() -> int:
    from ..hand_models.geometry import RESOLUTIONS

    return RESOLUTIONS[roll_scene().hand.sheet.rings]


def _axis_values(defaults: dict, axis: str, factors: list[float]) -> list:
    base = defaults[axis]
    if isinstance(base, bool) or not isinstance(base, (int, float)):
        return []
    if isinstance(base, int):
        vals = sorted({max(1, int(round(base * f))) for f in factors} | {base})
    else:
        vals = sorted({float(base * f) for f in factors} | {float(base)})
    return vals


def _finest(axis: str, values: list):
    """The most accurate value of an axis: the smallest step, the most substeps / iterations."""
    return min(values) if axis == "dt" else max(values)


def plan_cells(config: BenchConfig) -> list[dict]:
    """Every cell of the sweep: id, backend, roll, label, rings and settings overrides."""
    bad = [a for a in config.grid if a not in SWEEP_AXES[1:]]
    if bad:
        raise ValueError(f"grid axis {bad[0]!r}: allowed {', '.join(SWEEP_AXES[1:])}")
    cells = []
    base_rings = config.base_rings or _default_rings()
    for name in config.backends:
        try:
            defaults = get_backend(name).default_settings()
        except BackendUnavailable as err:
            for roll in config.rolls_deg:
                cells.append({"id": f"{name}|roll{roll:g}|default", "backend": name, "roll_deg": roll,
                              "label": "default", "axis": None, "rings": base_rings, "settings": {},
                              "unavailable": str(err)})
            continue
        axes: dict[str, list] = {"rings": sorted(set(config.rings) | {base_rings})}
        factors = {"dt": config.dt_factors, "substeps": config.substeps_factors,
                   "iterations": config.iterations_factors}
        for axis in SWEEP_AXES[1:]:
            if axis in defaults:
                vals = _axis_values(defaults, axis, factors[axis])
                if len(vals) > 1:
                    axes[axis] = vals
        for roll in config.rolls_deg:
            seen = set()

            def add(label, axis, rings, settings):
                key = (rings, json.dumps(settings, sort_keys=True))
                if key in seen:
                    return
                seen.add(key)
                cells.append({"id": f"{name}|roll{roll:g}|{label}", "backend": name, "roll_deg": roll,
                              "label": label, "axis": axis, "rings": rings, "settings": settings,
                              "gravity": config.gravity, "grip": config.grip})

            # only what differs from the defaults, so that a finest cell equal to the default
            # cell is run once
            finest_settings = {a: _finest(a, v) for a, v in axes.items()
                               if a != "rings" and _finest(a, v) != defaults[a]}
            add("finest", "finest", _finest("rings", axes["rings"]), finest_settings)
            add("default", None, base_rings, {})
            for axis, vals in axes.items():
                for v in vals:
                    if axis == "rings":
                        add(f"rings={v}", axis, v, {})
                    elif v != defaults[axis]:
                        add(f"{axis}={v:g}", axis, base_rings, {axis: v})
            grid = [a for a in config.grid if a in axes and a != "rings"]
            if len(grid) > 1:
                # a cell that differs from the defaults on one grid axis only is the one-axis
                # cell above (same spec, same label): run once
                for combo in itertools.product(*(axes[a] for a in grid)):
                    settings = {a: v for a, v in zip(grid, combo) if v != defaults[a]}
                    label = ",".join(f"{a}={v:g}" for a, v in zip(grid, combo))
                    add(label, ",".join(grid), base_rings, settings)
    return cells


def _cell_scene(cell: dict, gravity: bool, grip: bool = True) -> Scene:
    scene = roll_scene(cell["roll_deg"], gravity=gravity, grip=grip)
    updates: dict[str, Any] = {"hand.sheet.rings": int(cell["rings"])}
    if cell["settings"]:
        updates["settings"] = {cell["backend"]: dict(cell["settings"])}
    return scene.with_updates(**updates)


def _round_sheet(x: np.ndarray) -> list:
    return np.round(np.asarray(x, float), SHEET_DECIMALS).tolist()


# ---- the shared model's answer ----------------------------------------------------------------
_MODELS: dict[tuple, dict] = {}  # (roll, rings, gravity, grip) -> model_result, for this process


def model_backend() -> str | None:
    """The installed backend with the ``exact`` capability (the shared model's static minimum)."""
    for name in REGISTRY:
        try:
            if get_backend(name).can("exact"):
                return name
        except BackendUnavailable:
            continue
    return None


def model_result(roll_deg: float, rings: int, gravity: bool = True, grip: bool = True) -> dict:
    """The shared model's rolled sheet for (roll, rings, gravity, grip), solved once per process (the
    static backend also keeps its minima in its own disk cache): validate's result keys, the
    sheet at full precision, ``elastic_energy_J`` and ``cpu_s``; ``status`` is "ok" or why not."""
    key = (float(roll_deg), int(rings), bool(gravity), bool(grip))
    if key in _MODELS:
        return _MODELS[key]
    name = model_backend()
    if name is None:
        out = {"status": "unavailable", "reason": "no installed backend has the 'exact' capability"}
    else:
        backend = get_backend(name)
        sim = backend.build(roll_scene(roll_deg, gravity=gravity, grip=grip).with_updates(
            **{"hand.sheet.rings": int(rings)}))
        cpu = time.process_time()
        r = roll_to_rest(sim)
        cpu = time.process_time() - cpu
        out = {**r.as_dict(), "cpu_s": cpu, "status": "ok" if r.stable else "failed",
               "cached": bool((r.diagnostics.get("static") or {}).get("cache", {}).get("hit"))}
        out["elastic_energy_J"] = (reference_energy(np.asarray(r.sheet["vertices"]), sim.hand.params)
                                   if r.stable else float("nan"))
    _MODELS[key] = out
    return out


def _model_summary(model: dict) -> dict:
    """What the bench JSON keeps of a model result (no sheet)."""
    keys = ("backend", "status", "failure", "reason", "half_angle_deg", "rim_diameter_mm", "out_of_round_mm",
            "axis_tilt_deg", "elastic_energy_J", "wall_s", "cpu_s", "cached")
    return {k: model[k] for k in keys if k in model}


def _vs_model(r, x: np.ndarray, hand, params, model: dict) -> dict:
    """The cell's errors against the model: validate's error_vs_model, the hand-frame Chamfer
    and the elastic energy ratio."""
    if model.get("status") != "ok":
        return {k: float("nan") for k in (*MODEL_KEYS, "chamfer_vs_model_mm", "elastic_energy_ratio_vs_model")}
    rd = {k: getattr(r, k) for k in ("half_angle_deg", "rim_diameter_mm", "out_of_round_mm", "axis_tilt_deg")}
    err = error_vs_model({**rd, "sheet": {"vertices": x}}, model, hand)
    out = {cell_key: err[key] for cell_key, key in MODEL_KEYS.items()}
    out["chamfer_vs_model_mm"] = 1e3 * chamfer(x, np.asarray(model["sheet"]["vertices"]))  # hand frame, as they hang
    energy = reference_energy(x, params)
    out["elastic_energy_J"] = energy
    out["elastic_energy_ratio_vs_model"] = energy / model["elastic_energy_J"]
    return out


# ---- running ----------------------------------------------------------------------------------
def run_cell(cell: dict, gravity: bool = True, model: bool = True, grip: bool = True) -> dict:
    """Roll one cell to rest and compare it with the shared model (``model``); a failure is
    recorded with its reason."""
    out = {k: cell[k] for k in ("id", "backend", "roll_deg", "label", "axis", "rings", "settings")}
    out.update({k: cell.get(k) for k in ("gravity", "grip")})
    out["cell_version"] = CELL_VERSION
    if "unavailable" in cell:
        return {**out, "status": "refused", "reason": cell["unavailable"], "stable": False}
    try:
        backend = get_backend(cell["backend"])
        scene = _cell_scene(cell, gravity, grip)
        sim = backend.build(scene)
    except (SceneError, BackendUnavailable) as err:
        return {**out, "status": "refused", "reason": str(err), "stable": False}
    except Exception as err:  # a backend bug is a result too
        return {**out, "status": "crash", "reason": f"{type(err).__name__}: {err}", "stable": False,
                "traceback": traceback.format_exc(limit=3)}
    try:
        cpu = time.process_time()
        r = roll_to_rest(sim)
        cpu = time.process_time() - cpu
    except Exception as err:
        return {**out, "status": "crash", "reason": f"{type(err).__name__}: {err}", "stable": False,
                "traceback": traceback.format_exc(limit=3)}
    hand = sim.hand
    ideal = hand.cone.positions(hand.mesh)
    x = np.asarray(r.sheet["vertices"])
    ok = bool(r.stable)
    vs_model = {}
    if model:
        m = model_result(cell["roll_deg"], cell["rings"], gravity, grip)
        vs_model = {"model": _model_summary(m)}
        if ok:
            vs_model.update(_vs_model(r, x, hand, hand.params, m))
    return {
        **out,
        "status": "ok" if ok else "failed",
        "reason": r.failure,
        "stable": ok,
        "settled": bool(r.settled),
        "half_angle_deg": r.half_angle_deg,
        "rim_diameter_mm": r.rim_diameter_mm,
        "out_of_round_mm": r.out_of_round_mm,
        "drift_deg_per_s": r.half_angle_drift_deg_per_s,
        "axis_tilt_deg": r.axis_tilt_deg,
        "axis_turn_deg_per_s": r.axis_turn_deg_per_s,
        "max_link_gap_mm": r.max_link_gap_mm,
        "ideal_half_angle_deg": float(np.rad2deg(hand.cone.half_angle)),
        "half_angle_err_vs_cone_deg": r.half_angle_deg - float(np.rad2deg(hand.cone.half_angle)),
        "chamfer_vs_cone_mm": 1e3 * chamfer(x, ideal) if ok else float("nan"),
        "wall_s": r.wall_s,
        "cpu_s": cpu,
        "sim_s": r.sim_s,
        "steps": r.steps,
        "n_vertices": int(len(x)),
        "settings_used": r.settings,
        "deviations": r.deviations,
        **vs_model,
        "sheet": {"vertices": _round_sheet(x)} if ok else None,
    }


# ---- the cost of optional effects -------------------------------------------------------------
def _roll_base(roll: float, rings: int, c: BenchConfig) -> Scene:
    return roll_scene(roll, gravity=c.gravity, grip=c.grip).with_updates(**{"hand.sheet.rings": rings})


def _cup_base(roll: float, rings: int, hold_s: float, **effects: bool) -> Scene:
    s = cup_scene(roll).with_updates(**{"hand.sheet.rings": rings, "hold_s": hold_s})
    return s.with_updates(**{f"effects.{k}": v for k, v in effects.items()})


# effect -> (phase timed, builder(roll, rings, config, on) -> Scene)
EFFECT_CASES: dict[str, tuple[str, Callable[[float, int, BenchConfig, bool], Scene]]] = {
    "sheet_self_collision": ("roll", lambda roll, rings, c, on: _roll_base(roll, rings, c).with_updates(
        **{"effects.sheet_self_collision": on})),
    # the bowl stands under the hanging hand without touching it: the cost of having it in the
    # scene (broad phase, contact pairs), not of pressing into it
    "container_contact": ("roll", lambda roll, rings, c, on: _roll_base(roll, rings, c).with_updates(
        **({"effects.container_contact": True, "container": "bowl-big"} if on else {}))),
    "particle_contact": ("hold", lambda roll, rings, c, on: _cup_base(roll, rings, c.effect_hold_s,
                                                                     particle_contact=on)),
    "friction": ("hold", lambda roll, rings, c, on: _cup_base(roll, rings, c.effect_hold_s, friction=on)),
}


def _timed_run(backend: str, scene: Scene, phase: str) -> dict:
    """Roll (and, for ``hold``, drop the balls and hold); wall seconds per simulated second of
    the timed phase."""
    try:
        sim = get_backend(backend).build(scene)
    except (SceneError, BackendUnavailable) as err:
        return {"status": "refused", "reason": str(err)}
    except Exception as err:
        return {"status": "crash", "reason": f"{type(err).__name__}: {err}"}
    try:
        r = roll_to_rest(sim)
        if phase == "roll":
            return {"status": "ok" if r.stable else "failed", "reason": r.failure, "wall_s": r.wall_s,
                    "sim_s": r.sim_s, "wall_per_sim_s": r.wall_s / r.sim_s, "half_angle_deg": r.half_angle_deg}
        if not r.stable:
            return {"status": "failed", "reason": r.failure}
        if scene.hand.grip:
            sim.engage_grip()
        sim.release_particles()
        n = max(1, int(round(scene.hold_s / sim.dt)))
        t0 = time.perf_counter()
        sim.step(n)
        wall = time.perf_counter() - t0
        d = sim.diagnostics()
        bad = d.non_finite or d.max_displacement > 0.2
        return {"status": "failed" if bad else "ok", "reason": "non-finite or blow-up in hold" if bad else None,
                "wall_s": wall, "sim_s": n * sim.dt, "wall_per_sim_s": wall / (n * sim.dt),
                "max_penetration_mm": 1e3 * d.max_penetration}
    except Exception as err:
        return {"status": "crash", "reason": f"{type(err).__name__}: {err}"}


def run_effect_cell(backend: str, effect: str, roll: float, config: BenchConfig) -> dict:
    phase, builder = EFFECT_CASES[effect]
    out = {"id": f"{backend}|roll{roll:g}|effect:{effect}", "backend": backend, "roll_deg": roll,
           "effect": effect, "phase": phase, "rings": config.effect_rings, "gravity": config.gravity,
           "grip": config.grip}
    try:
        scene_on = builder(roll, config.effect_rings, config, True)
        scene_off = builder(roll, config.effect_rings, config, False)
    except SceneError as err:
        return {**out, "status": "refused", "reason": str(err)}
    try:
        get_backend(backend).check_effects(scene_on)
    except (SceneError, BackendUnavailable) as err:
        return {**out, "status": "refused", "reason": str(err)}
    off = _timed_run(backend, scene_off, phase)
    on = _timed_run(backend, scene_on, phase)
    status = "ok" if off["status"] == on["status"] == "ok" else (on["status"] if on["status"] != "ok" else off["status"])
    ratio = on["wall_per_sim_s"] / off["wall_per_sim_s"] if "wall_per_sim_s" in on and "wall_per_sim_s" in off else float("nan")
    return {**out, "status": status, "reason": on.get("reason") or off.get("reason"), "without": off, "with": on,
            "cost_ratio": ratio}


# ---- the whole bench --------------------------------------------------------------------------
def _load_previous(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        return {}
    if doc.get("kind") != "bench":
        return {}
    return {**doc.get("cells", {}), **doc.get("effects", {})}


def _same_spec(old: dict, cell: dict) -> bool:
    return all(old.get(k) == cell.get(k) for k in ("backend", "roll_deg", "rings", "settings", "effect", "gravity",
                                                  "grip"))


def provenance() -> dict:
    """The host and the xsim source a result came from (git commit, and whether the tree had
    uncommitted changes: backends can change between runs)."""
    import subprocess

    from .reference import REPO_ROOT as root

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip() or None
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--", "xsim"], cwd=root, capture_output=True,
                                    text=True, timeout=10).stdout.strip())
    except (OSError, subprocess.SubprocessError):
        commit, dirty = None, None
    return {"python": platform.python_version(), "machine": platform.machine(), "system": platform.system(),
            "xsim_commit": commit, "xsim_tree_dirty": dirty}


def run_bench(config: BenchConfig, out: str | Path, resume: bool = True, progress=None,
              rerun_backends: tuple[str, ...] = ()) -> dict:
    """Run every planned cell (skipping finished ones when resuming, except those of
    ``rerun_backends``); write ``out`` after each."""
    out = Path(out)
    previous = _load_previous(out) if resume else {}
    doc = {
        "kind": "bench",
        "config": config.as_dict(),
        "versions": backend_versions(config.backends),
        "host": provenance(),
        "cells": {},
        "effects": {},
        "resumed": 0,
    }
    plan = plan_cells(config)
    jobs: list[tuple[str, dict]] = [("cell", c) for c in plan]
    if config.effects:
        for name in config.backends:
            for effect in EFFECT_CASES:
                jobs.append(("effect", {"id": f"{name}|roll{config.rolls_deg[0]:g}|effect:{effect}",
                                        "backend": name, "roll_deg": config.rolls_deg[0], "effect": effect,
                                        "rings": config.effect_rings, "settings": {},
                                        "gravity": config.gravity, "grip": config.grip}))
    for i, (kind, cell) in enumerate(jobs):
        key = "cells" if kind == "cell" else "effects"
        old = previous.get(cell["id"])
        stale = kind == "cell" and old is not None and (
            old.get("cell_version") != CELL_VERSION or (config.model and "model" not in old
                                                        and old.get("status") in ("ok", "failed")))
        if (old is not None and not stale and _same_spec(old, cell) and old.get("status") != "crash"
                and cell["backend"] not in rerun_backends):
            doc[key][cell["id"]] = old
            doc["resumed"] += 1
            continue
        if progress:
            progress(i + 1, len(jobs), cell["id"])
        if kind == "cell":
            result = run_cell(cell, config.gravity, model=config.model, grip=config.grip)
        else:
            result = run_effect_cell(cell["backend"], cell["effect"], cell["roll_deg"], config)
            result["settings"] = {}
        doc[key][cell["id"]] = result
        doc["summary"] = summarise(doc)
        write_json(out, doc)
    doc["summary"] = summarise(doc)
    write_json(out, doc)
    return doc


# ---- analysis ---------------------------------------------------------------------------------
def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def _add_errors_vs_finest(cells: dict) -> None:
    """Fill each ok cell's error against its backend's finest cell at the same roll, then drop
    every sheet but the finest ones (they are what the JSON would otherwise be made of)."""
    finest = {(c["backend"], c["roll_deg"]): c for c in cells.values() if c["label"] == "finest"}
    for c in cells.values():
        f = finest.get((c["backend"], c["roll_deg"]))
        if c.get("status") != "ok" or f is None or f.get("status") != "ok":
            c["half_angle_err_vs_finest_deg"] = float("nan")
            c["chamfer_vs_finest_mm"] = float("nan")
            continue
        c["half_angle_err_vs_finest_deg"] = c["half_angle_deg"] - f["half_angle_deg"]
        if c.get("sheet") and f.get("sheet"):
            c["chamfer_vs_finest_mm"] = 1e3 * chamfer(np.asarray(c["sheet"]["vertices"]),
                                                      np.asarray(f["sheet"]["vertices"]))
            if c is not f:
                c["sheet"] = None
        elif c is not f and not _finite(c.get("chamfer_vs_finest_mm")):
            c["chamfer_vs_finest_mm"] = float("nan")


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points (cost, error) that no other point beats on both (lower is better)."""
    idx = [i for i, (c, e) in enumerate(points) if _finite(c) and _finite(e)]
    front = []
    for i in idx:
        ci, ei = points[i]
        dominated = any(
            (points[j][0] <= ci and points[j][1] <= ei) and (points[j][0] < ci or points[j][1] < ei)
            for j in idx if j != i
        )
        if not dominated:
            front.append(i)
    return sorted(front, key=lambda i: points[i][0])


def cheapest_within(cells: list[dict], targets: dict[str, float], cost: str = "cpu_s",
                    settled: bool = True) -> dict | None:
    """The cheapest stable cell (and settled, with ``settled``) whose |value| of every key of
    ``targets`` is at most its target: its label, ``wall_s``, ``cpu_s`` and errors; None if no cell is."""
    good = [c for c in cells if c.get("status") == "ok" and (c.get("settled") or not settled) and _finite(c.get(cost))
            and all(_finite(c.get(k)) and abs(c[k]) <= t for k, t in targets.items())]
    if not good:
        return None
    best = min(good, key=lambda c: c[cost])
    return {"label": best["label"], "wall_s": best.get("wall_s"), "cpu_s": best.get("cpu_s"),
            "errors": {k: best[k] for k in targets}}


def time_to_error(cells: list[dict], key: str = "half_angle_err_vs_cone_deg",
                  target: float = HALF_ANGLE_TARGET_DEG, cost: str = "wall_s") -> dict | None:
    """The cheapest (by ``cost``: ``wall_s`` or ``cpu_s``) stable, settled cell whose |error| ``key``
    is at most ``target``: its wall and CPU time, label and error."""
    best = cheapest_within(cells, {key: target}, cost=cost)
    if best is None:
        return None
    return {"wall_s": best["wall_s"], "cpu_s": best["cpu_s"], "label": best["label"], "error": best["errors"][key]}


def summarise(doc: dict) -> dict:
    """Per roll: Pareto front over all backends; per backend and roll: time to 1 degree."""
    cells = doc["cells"]
    _add_errors_vs_finest(cells)
    out: dict[str, Any] = {"by_roll": {}, "time_to_1deg": {}}
    rolls = sorted({c["roll_deg"] for c in cells.values()})
    for roll in rolls:
        rc = [c for c in cells.values() if c["roll_deg"] == roll]
        pts = [(c.get("wall_s", float("nan")) if c.get("status") == "ok" else float("nan"),
                abs(c.get("half_angle_err_vs_cone_deg", float("nan")))) for c in rc]
        front = [rc[i]["id"] for i in pareto_front(pts)]
        out["by_roll"][f"{roll:g}"] = {"pareto_vs_cone": front}
        for name in sorted({c["backend"] for c in rc}):
            mine = [c for c in rc if c["backend"] == name]
            out["time_to_1deg"].setdefault(name, {})[f"{roll:g}"] = {
                "vs_cone": time_to_error(mine, "half_angle_err_vs_cone_deg"),
                # the finest cell itself is excluded: its error against itself is 0 by definition
                "vs_finest": time_to_error([c for c in mine if c["label"] != "finest"], "half_angle_err_vs_finest_deg"),
                "vs_model": time_to_error(mine, "half_angle_err_vs_model_deg"),
            }
            # every key of MODEL_TARGETS at once, by CPU time; also among unsettled cells (a cone
            # still turning slowly about the vertical can have the model's shape)
            out.setdefault("within_model_targets", {}).setdefault(name, {})[f"{roll:g}"] = {
                "targets": MODEL_TARGETS,
                "settled": cheapest_within(mine, MODEL_TARGETS),
                "any": cheapest_within(mine, MODEL_TARGETS, settled=False),
            }
    return out


# ---- plots ------------------------------------------------------------------------------------
BACKEND_COLOURS = {"mujoco": "#1f77b4", "pybullet": "#d62728", "warp": "#2ca02c"}


def backend_colour(name: str) -> str:
    return BACKEND_COLOURS.get(name, "#7f7f7f")


def _panel(ax, cells: list[dict], key: str, cost: str, marker: str = "o", label_points: bool = True,
           pareto: bool = True, suffix: str = "") -> list[float]:
    """One speed-accuracy scatter: |cell[key]| against cell[cost], per backend; returns the errors."""
    pts = []
    for c in cells:
        err = abs(c.get(key, float("nan"))) if c.get("status") == "ok" else float("nan")
        if key == "half_angle_err_vs_finest_deg" and c["label"] == "finest":
            err = float("nan")  # zero by definition
        pts.append((c.get(cost, float("nan")) if c.get("status") == "ok" else float("nan"), err))
    finite_err = [e for _, e in pts if _finite(e)]
    top = max(finite_err + [1.0]) * 1.5
    for name in sorted({c["backend"] for c in cells}):
        mine = [(p, c) for p, c in zip(pts, cells) if c["backend"] == name and _finite(p[0]) and _finite(p[1])]
        ax.scatter([p[0] for p, _ in mine], [max(p[1], 1e-3) for p, _ in mine], color=backend_colour(name),
                   label=name + suffix, s=36, zorder=3, marker=marker)
        bad = [c for p, c in zip(pts, cells) if c["backend"] == name and c.get("status") != "ok"]
        if bad:
            costs = [c.get(cost, 1.0) or 1.0 for c in bad]
            ax.scatter(costs, [top] * len(bad), color=backend_colour(name), marker="x", s=50, zorder=3)
        if label_points:
            for p, c in mine:
                ax.annotate(c["label"], (p[0], max(p[1], 1e-3)), fontsize=6, xytext=(3, 2), textcoords="offset points")
    front = pareto_front(pts) if pareto else []
    if front:
        ax.step([pts[i][0] for i in front], [max(pts[i][1], 1e-3) for i in front], where="post",
                color="k", lw=1.2, ls="--", label="Pareto front", zorder=2)
        ax.scatter([pts[i][0] for i in front], [max(pts[i][1], 1e-3) for i in front], facecolors="none",
                   edgecolors="k", s=110, zorder=4)
    return finite_err


def plot_bench(doc: dict, roll: float, path: str | Path | None = None):
    """Speed-accuracy plot at ``roll``: |half-angle error| against wall time, vs the developable
    cone and vs each backend's own finest setting, Pareto front marked; and, where the cells carry
    it, the error against the shared model (half-angle deg, out-of-round mm) against CPU time.
    Returns the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    cells = [c for c in doc["cells"].values() if c["roll_deg"] == roll]
    with_model = any(_finite(c.get("half_angle_err_vs_model_deg")) for c in cells)
    fig, axes = plt.subplots(1, 3 if with_model else 2, figsize=(16.5 if with_model else 11, 4.2),
                             constrained_layout=True)
    for ax, key, title in ((axes[0], "half_angle_err_vs_cone_deg", "vs the developable cone"),
                           (axes[1], "half_angle_err_vs_finest_deg", "vs the backend's finest setting")):
        _panel(ax, cells, key, "wall_s")
        ax.axhline(HALF_ANGLE_TARGET_DEG, color="0.5", lw=0.8, ls=":")
        ax.set_xlabel("wall time of the roll (s)")
        ax.set_ylabel("|half-angle error| (deg)")
        ax.set_title(f"roll {roll:g} deg: {title}", fontsize=10)
    if with_model:
        ax = axes[2]
        # no Pareto front here: the model's targets are three errors at once, not the half-angle alone
        _panel(ax, cells, "half_angle_err_vs_model_deg", "cpu_s", pareto=False, suffix=": half-angle (deg)")
        _panel(ax, cells, "out_of_round_err_vs_model_mm", "cpu_s", marker="^", label_points=False, pareto=False,
               suffix=": out-of-round (mm)")
        for name in sorted({c["backend"] for c in cells}):
            best = cheapest_within([c for c in cells if c["backend"] == name], MODEL_TARGETS, settled=False)
            if best is not None:
                ax.axvline(best["cpu_s"], color=backend_colour(name), lw=1.0, ls="--",
                           label=f"{name}: cheapest within the targets ({best['label']})")
        ax.axhline(MODEL_TARGETS["half_angle_err_vs_model_deg"], color="0.5", lw=0.8, ls=":")
        ax.set_xlabel("CPU time of the roll (s)")
        ax.set_ylabel("|error| against the model (deg; mm)")
        ax.set_title(f"roll {roll:g} deg: vs the shared model's static minimum", fontsize=10)
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.text(0.01, 0.01, "x at the top: failed / unstable cells; dotted: the target", fontsize=7, color="0.3")
    if path is not None:
        fig.savefig(path, dpi=90)
        plt.close(fig)
    return fig
