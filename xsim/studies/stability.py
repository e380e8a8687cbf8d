"""``xsim stability``: the hard-case suite, every case on every backend.

Each cell (case x backend) is one of

* ``ok``: stable, every active link gap within ``LINK_GAP_TOL_MM``, no penetration beyond
  ``PENETRATION_TOL_MM`` and no particle through the sheet;
* ``NaN``: non-finite positions;
* ``blow-up``: a vertex farther than ``xsim.roll.BLOWUP_DISPLACEMENT_M`` from its start, or an engine
  instability warning;
* ``constraint violation``: a roll link gap above ``LINK_GAP_TOL_MM`` at the end;
* ``penetration``: a particle through the sheet (``through_sheet`` > 0), or balls / sheet deeper
  than ``PENETRATION_TOL_MM`` into the sheet, the table or the container;
* ``refused``: the backend cannot do an effect the case needs (its own one-line reason);
* ``crash``: the backend raised an exception (a bug, recorded with its message);
* ``timeout``: the cell ran past ``timeout_s`` of wall time (checked between engine calls),

always with its numbers. Failures are results in the table, not omissions.

Penetration is measured by the backend's diagnostics (particles into sheet, container, table)
and, for the sheet itself, at the end of the roll: vertices below the table plane (z = 0) or
inside the material of a container's wall or floor (signed distance to its closed mesh; a
vertex that hangs over the rim, outside the outer wall, is outside it). The tolerances are the roll validation's: link gaps under 1 mm, ball
penetration at most 2 mm.

``through_sheet`` is one count everywhere: particles that passed through the sheet rather than
over its rim, by ``xsim.metrics.SheetCrossings`` (the cup cases check it every 10 ms of the hold,
``xsim.roll.run_cup``; the scoop case every control step, ``xsim.scoop.rollout``). Cases of
kind ``scoop`` run the whole scoop (roll, settle, sweep, lift, hold); their penetration is the
backend's at the end of the hold, and ``kept`` is the scooped count.
"""

from __future__ import annotations

import json
import math
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..backends.base import BackendUnavailable, backend_versions, get_backend
from .bench import provenance
from ..io import write_json
from ..roll import BLOWUP_DISPLACEMENT_M, roll_to_rest, run_cup
from ..scene import Scene, SceneError, cup_scene, roll_scene
from ..scoop.trajectory import DEFAULT_SPEED

__all__ = ["Case", "CASES", "QUICK_CASES", "STATUSES", "LINK_GAP_TOL_MM", "PENETRATION_TOL_MM",
           "run_case", "run_stability", "status_of", "through_sheet"]

LINK_GAP_TOL_MM = 1.0
PENETRATION_TOL_MM = 2.0
CUP_HOLD_S = 1.0  # s of holding the balls in the ball cases (the cup test holds 2 s)
STATUSES = ("ok", "NaN", "blow-up", "constraint violation", "penetration", "refused", "crash", "timeout")


class CellTimeout(BaseException):  # not an Exception: the cell's own handlers must not catch it
    """A cell ran past its wall-time limit."""


def _alarm(signum, frame):
    raise CellTimeout()


@dataclass(frozen=True)
class Case:
    """A hard case: ``build(base_roll_deg, rings, backend) -> Scene``; ``kind`` is the run."""

    name: str
    what: str
    kind: str  # "roll": roll_to_rest; "cup": run_cup; "scoop": xsim.scoop.rollout.run_scoop
    build: Callable[[float, object, str], Scene]
    default_settings: bool = True  # False: the case changes the backend's numerical settings


def _roll(roll: float, rings, **updates) -> Scene:
    s = roll_scene(roll).with_updates(**{"hand.sheet.rings": rings})
    return s.with_updates(**updates) if updates else s


def _cup(roll: float, rings, **updates) -> Scene:
    s = cup_scene(roll).with_updates(**{"hand.sheet.rings": rings, "hold_s": CUP_HOLD_S})
    return s.with_updates(**updates) if updates else s


def _rice_balls() -> dict:
    try:
        from ..scoop.media import media_spec
    except ImportError:  # xsim.scoop.media not there yet: many small balls of the same total mass
        return {"count": 300, "diameter": 0.006, "mass": 0.050 / 300, "friction": 0.4}
    return media_spec("rice").model_dump()


def _small_balls_drop(roll: float, rings, backend: str) -> Scene:
    # 6 mm balls of the 15 mm balls' density (1.02 g/cm^3: 0.115 g), dropped from 10 cm above the
    # opening: they reach the sheet at ~1.5 m/s, a radius of travel every 2 ms.
    mass = 1.8e-3 * (SMALL_BALL_M / 0.015) ** 3
    return _cup(roll, rings, **{"balls.count": 20, "balls.diameter": SMALL_BALL_M, "balls.mass": mass,
                                "balls.drop_height": 0.10})


SMALL_BALL_M = 0.006
SWEEP_CONTAINER = "bowl-medium"
SWEEP_SPEED_FACTOR = 3.0


def _fast_rice_sweep(roll: float, rings, backend: str) -> Scene:
    # The seed scoop of bowl-medium through rice, at 3x the default trajectory speed; its own
    # roll bucket (the trajectory's), not the suite's base roll.
    from ..scoop.media import scoop_scene
    from ..scoop.trajectory import seed_trajectory

    traj, spec = seed_trajectory(SWEEP_CONTAINER, speed=SWEEP_SPEED_FACTOR * DEFAULT_SPEED)
    scene = scoop_scene(SWEEP_CONTAINER, "rice", spec, roll_deg=traj.roll_bucket_deg)
    return scene.with_updates(**{"hand.sheet.rings": rings})


DEEP_CONTAINER = "square-small"  # 70 mm opening, 38 mm deep: the deepest narrow one


def _deep_container(roll: float, rings, backend: str) -> Scene:
    # Apex up, 30 mm above the rim: rolled to 120 degrees the cone's rim (66.7 mm) sinks into
    # the box and is squeezed by its drafted walls; on the way it passes the rim top.
    from ..containers import get_container

    c = get_container(DEEP_CONTAINER)
    return _roll(120.0, rings, **{"container": DEEP_CONTAINER, "effects.container_contact": True,
                                  "hand.position": (0.0, 0.0, c.height + 0.030)})


def _table_press(roll: float, rings, backend: str) -> Scene:
    # Apex up, 10 mm lower than the cone's depth above the table: the rolling rim is pressed
    # 10 mm into the table (it must stay on it, not pass through). Held by the apex alone: the
    # mount's grip holds the seam down to the ring above the rim on its ideal-cone places, and
    # at roll 60 that ring's seam vertex would be driven 3.1 mm below the table by the hold
    # itself (measured on Warp), a scene no engine can satisfy.
    # MuJoCo at a contact time constant of 2 dt (0.5 ms at its 0.25 ms roll step): at its
    # default 2 ms the soft contact lets the rim 2.2 mm into the table (measured). The default
    # stays 2 ms because the stiffer contact throws grains out of a rice cup (82 of 300 kept
    # against 257): the setting is this case's, not the backend's.
    depth = roll_scene(roll).hand_model().cone.depth
    return _roll(roll, rings, **{"effects.table": True, "hand.grip": False,
                                 "hand.position": (0.0, 0.0, depth - 0.010)},
                 settings={"mujoco": {"contact_solref": [TABLE_PRESS_MUJOCO_TIMECONST_S, 1.0]}})


TABLE_PRESS_MUJOCO_TIMECONST_S = 0.0005


def _dt(value: float, extra: dict | None = None) -> Callable[[float, object, str], Scene]:
    """The roll at time step ``value`` on the backend, with ``extra`` settings of that backend."""
    def build(roll, rings, backend):
        return _roll(roll, rings, settings={backend: {"dt": value, **(extra or {}).get(backend, {})}})
    return build


# At 4 ms (16x its roll step) MuJoCo's implicit solve of the flex stiffness (M + K, iterative,
# capped by the solver's iterations) ran out at the roll's 100 iterations: MuJoCo warned of an
# ill-conditioned flex stiffness and the cone blew up. At 200 (its scoop setting) it is ok
# (measured on the default sheet: 56.32 deg, as at 0.25 ms).
DT_4MS_MUJOCO = {"iterations": 200}


CASES: dict[str, Case] = {c.name: c for c in [
    Case("roll_20", "roll 20 deg (the least overlap)", "roll", lambda r, g, b: _roll(20.0, g)),
    Case("roll_120", "roll 120 deg (the most overlap)", "roll", lambda r, g, b: _roll(120.0, g)),
    Case("soft_0.5GPa", "E = 0.5 GPa", "roll",
         lambda r, g, b: _roll(r, g, **{"hand.material.youngs_modulus": 0.5e9})),
    Case("stiff_5GPa", "E = 5 GPa", "roll", lambda r, g, b: _roll(r, g, **{"hand.material.youngs_modulus": 5e9})),
    Case("dt_2ms", "time step 2 ms", "roll", _dt(0.002), default_settings=False),
    Case("dt_4ms", "time step 4 ms (MuJoCo: 200 solver iterations)", "roll", _dt(0.004, {"mujoco": DT_4MS_MUJOCO}),
         default_settings=False),
    Case("fast_roll", "fast roll: 10 ms per stage (10x faster)", "roll",
         lambda r, g, b: _roll(r, g, stage_s=0.01)),
    Case("zero_damping", "no damping (damping_s 0, mass_damping_per_s 0)", "roll",
         lambda r, g, b: _roll(r, g, **{"hand.material.damping_s": 0.0, "hand.material.mass_damping_per_s": 0.0})),
    Case("high_damping", "stiffness-proportional damping 0.05 s (25x the default)", "roll",
         lambda r, g, b: _roll(r, g, **{"hand.material.damping_s": 0.05})),
    Case("self_collision", "roll 120 with sheet self-collision", "roll",
         lambda r, g, b: _roll(120.0, g, **{"effects.sheet_self_collision": True})),
    Case("table_press", "the rolling rim pressed 10 mm into the table (MuJoCo: contact time constant 0.5 ms)",
         "roll", _table_press, default_settings=False),
    Case("deep_container", f"rolled to 120 deg into the deep narrow {DEEP_CONTAINER} box", "roll", _deep_container),
    Case("balls_10", "cup: 10 balls of 15 mm, 1.8 g", "cup", lambda r, g, b: _cup(r, g)),
    Case("balls_20", "cup: 20 balls of 15 mm, 1.8 g", "cup", lambda r, g, b: _cup(r, g, **{"balls.count": 20})),
    Case("heavy_balls", "cup: 10 balls of 15 mm, 18 g (10x)", "cup",
         lambda r, g, b: _cup(r, g, **{"balls.mass": 0.018})),
    Case("rice", "cup: rice (300 grains of 6 mm, 50 g)", "cup", lambda r, g, b: _cup(r, g, balls=_rice_balls())),
    Case("small_balls_drop", "cup: 20 balls of 6 mm, 0.115 g, dropped from 10 cm", "cup", _small_balls_drop),
    Case("fast_rice_sweep", f"scoop: the seed sweep through rice in {SWEEP_CONTAINER} at {SWEEP_SPEED_FACTOR:g}x the "
         f"speed ({SWEEP_SPEED_FACTOR * DEFAULT_SPEED:.2f} m/s)", "scoop", _fast_rice_sweep),
]}

# The subset the test suite runs on every backend: default numerical settings, cheap.
QUICK_CASES = ("roll_20", "zero_damping", "stiff_5GPa")


# ---- measuring --------------------------------------------------------------------------------
def _sheet_penetration(sim, scene: Scene) -> float:
    """m: deepest sheet vertex below the table plane or inside the container's material (its
    wall or floor: the signed distance into the container's closed mesh). A vertex beyond the
    outer wall, where the sheet hangs over the rim outside, is not inside it."""
    import trimesh

    x = sim.sheet_vertices()
    if not np.isfinite(x).all():
        return float("nan")
    deepest = 0.0
    if scene.effects.table:
        deepest = max(deepest, float(-x[:, 2].min()))
    c = scene.container_model()
    if c is not None:
        inside = trimesh.proximity.signed_distance(c.mesh(), x)  # > 0 inside the material
        deepest = max(deepest, float(np.max(inside, initial=0.0)))
    return deepest


def status_of(cell: dict) -> str:
    """The cell's verdict from its numbers (precedence: NaN, blow-up, links, penetration)."""
    if cell.get("non_finite"):
        return "NaN"
    if not cell.get("stable", False):
        return "blow-up"
    if cell.get("max_link_gap_mm", 0.0) > LINK_GAP_TOL_MM:
        return "constraint violation"
    pen = max(cell.get("max_penetration_mm", 0.0), cell.get("sheet_penetration_mm", 0.0))
    if pen > PENETRATION_TOL_MM or through_sheet(cell) > 0:
        return "penetration"
    return "ok"


def through_sheet(cell: dict) -> int:
    """The cell's particles through the sheet (a document from before the count was named
    ``through_sheet`` called it ``passed_through``)."""
    return int(cell.get("through_sheet", cell.get("passed_through", 0)) or 0)


def _nan_safe(v):
    return float(v) if v is not None else float("nan")


def run_case(case: Case, backend: str, roll_deg: float = 60.0, rings="default", timeout_s: float | None = None,
             rim_steps: int | None = None) -> dict:
    """Run one cell and classify it; stop it after ``timeout_s`` of wall time (main thread only).
    ``rim_steps`` (vertices per ring) coarsens the sheet further than ``rings`` alone."""
    import signal
    import threading

    if not timeout_s or threading.current_thread() is not threading.main_thread():
        return _run_case(case, backend, roll_deg, rings, rim_steps)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, float(timeout_s))
    try:
        return _run_case(case, backend, roll_deg, rings, rim_steps)
    except CellTimeout:
        return {"case": case.name, "backend": backend, "what": case.what, "kind": case.kind,
                "default_settings": case.default_settings, "roll_deg_base": roll_deg, "rings": rings,
                "status": "timeout", "wall_s": float(timeout_s),
                "reason": f"did not finish within {timeout_s:g} s of wall time"}
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _run_case(case: Case, backend: str, roll_deg: float = 60.0, rings="default", rim_steps: int | None = None) -> dict:
    out = {"case": case.name, "backend": backend, "what": case.what, "kind": case.kind,
           "default_settings": case.default_settings, "roll_deg_base": roll_deg, "rings": rings}
    if rim_steps is not None:
        out["rim_steps"] = rim_steps
    try:
        b = get_backend(backend)
        scene = case.build(roll_deg, rings, backend)
        if rim_steps is not None:
            scene = scene.with_updates(**{"hand.sheet.rim_steps": rim_steps})
        sim = b.build(scene)
    except (SceneError, BackendUnavailable) as err:
        return {**out, "status": "refused", "reason": str(err)}
    except Exception as err:
        return {**out, "status": "crash", "reason": f"{type(err).__name__}: {err}",
                "traceback": traceback.format_exc(limit=3)}
    out["roll_deg"] = scene.hand.roll_deg
    out["settings"] = dict(sim.settings)
    ideal = float(np.rad2deg(sim.hand.cone.half_angle))
    try:
        if case.kind == "cup":
            c = run_cup(sim)
            diag = sim.diagnostics()
            out.update(half_angle_deg=c.half_angle_deg, out_of_round_mm=c.out_of_round_mm, wall_s=c.wall_s,
                       sim_s=c.sim_s, kept=c.kept, n_balls=c.n_balls, through_sheet=c.through_sheet,
                       spilled=c.spilled, max_penetration_mm=c.max_penetration_mm, stable=c.stable,
                       settled=None, drift_deg_per_s=None)
        elif case.kind == "scoop":
            from ..scoop.rollout import run_scoop

            s = run_scoop(backend, scene, sim=sim)
            diag = sim.diagnostics()
            roll = s.detail["roll"]
            out.update(half_angle_deg=roll["half_angle_deg"], out_of_round_mm=roll["out_of_round_mm"],
                       wall_s=s.wall_s, cpu_s=s.cpu_s, sim_s=s.sim_s, kept=s.scooped, n_balls=s.n_particles,
                       through_sheet=s.through_sheet, spilled=s.overflow, remaining=s.remaining,
                       collision=s.collision, unreached=s.unreached, loss=s.loss,
                       max_penetration_mm=s.detail["max_penetration_mm"], stable=s.stable, failure=s.failure,
                       settled=None, drift_deg_per_s=None)
        else:
            r = roll_to_rest(sim)
            diag = sim.diagnostics()
            out.update(half_angle_deg=r.half_angle_deg, rim_diameter_mm=r.rim_diameter_mm,
                       out_of_round_mm=r.out_of_round_mm, wall_s=r.wall_s, sim_s=r.sim_s, stable=r.stable,
                       settled=r.settled, drift_deg_per_s=r.half_angle_drift_deg_per_s,
                       max_penetration_mm=1e3 * diag.max_penetration, failure=r.failure)
    except Exception as err:
        return {**out, "status": "crash", "reason": f"{type(err).__name__}: {err}",
                "traceback": traceback.format_exc(limit=3)}
    out["ideal_half_angle_deg"] = ideal
    out["half_angle_err_deg"] = _nan_safe(out.get("half_angle_deg")) - ideal
    out["non_finite"] = bool(diag.non_finite)
    out["max_link_gap_mm"] = 1e3 * diag.max_link_gap if math.isfinite(diag.max_link_gap) else float("inf")
    out["max_displacement_m"] = diag.max_displacement
    out["warnings"] = list(diag.warnings)
    out["sheet_penetration_mm"] = 1e3 * _sheet_penetration(sim, scene)
    if not math.isfinite(out["sheet_penetration_mm"]):
        out["sheet_penetration_mm"] = 0.0
    out["status"] = status_of(out)
    out["reason"] = _reason(out)
    return out


def _reason(cell: dict) -> str | None:
    s = cell["status"]
    if s == "ok":
        return None
    if s == "NaN":
        return "non-finite positions"
    if s == "blow-up":
        if cell.get("failure"):
            return cell["failure"]
        bad = [w for w in cell.get("warnings", []) if w.startswith("instability")]
        if cell.get("kind") == "cup":
            return ("unstable while holding the balls (xsim.roll.run_cup: non-finite, a vertex beyond "
                    f"{BLOWUP_DISPLACEMENT_M} m or an engine instability warning); at the end: max vertex displacement "
                    f"{cell['max_displacement_m']:.3f} m" + (f", {bad[0]}" if bad else ""))
        return bad[0] if bad else f"max vertex displacement {cell['max_displacement_m']:.3f} m (limit {BLOWUP_DISPLACEMENT_M} m)"
    if s == "constraint violation":
        return f"link gap {cell['max_link_gap_mm']:.2f} mm > {LINK_GAP_TOL_MM} mm"
    if s == "penetration":
        return (f"penetration {max(cell.get('max_penetration_mm', 0), cell.get('sheet_penetration_mm', 0)):.2f} mm"
                f" (limit {PENETRATION_TOL_MM} mm), {through_sheet(cell)} particle(s) through the sheet")
    return None


def run_stability(backends: list[str], cases: list[str] | None = None, roll_deg: float = 60.0, rings="default",
                  out: str | Path | None = None, resume: bool = True, progress=None,
                  rerun_backends: tuple[str, ...] = (), timeout_s: float | None = None) -> dict:
    """Every case on every backend; written to ``out`` after each cell, resumed from it.

    A file that already holds cells keeps those this run does not touch (another backend or
    case, measured earlier): a run of one case adds to the suite's file, it does not replace it;
    a cell to be rerun stays until its new measurement replaces it (a killed rerun loses nothing).
    ``cases`` and ``versions`` cover every cell the file holds, with this run's definitions."""
    names = list(cases or CASES)
    for n in names:
        if n not in CASES:
            raise SceneError(f"unknown stability case '{n}'; allowed: {', '.join(CASES)}")
    old: dict = {}
    if out is not None and resume and Path(out).is_file():
        try:
            old = json.loads(Path(out).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            old = {}
        if old.get("kind") != "stability":
            old = {}
    previous = old.get("cells", {})
    every_case = {c.get("case") for c in previous.values()} | set(names)
    doc = {
        "kind": "stability",
        "config": {"backends": list(dict.fromkeys([*old.get("config", {}).get("backends", []), *backends])),
                   "cases": [n for n in CASES if n in every_case], "roll_deg": roll_deg, "rings": rings,
                   "cell_timeout_s": timeout_s},
        "tolerances": {"link_gap_mm": LINK_GAP_TOL_MM, "penetration_mm": PENETRATION_TOL_MM,
                       "blowup_m": BLOWUP_DISPLACEMENT_M, "cup_hold_s": CUP_HOLD_S},
        "cases": {n: {"what": CASES[n].what, "kind": CASES[n].kind,
                      "default_settings": CASES[n].default_settings} for n in CASES if n in every_case},
        "versions": {**old.get("versions", {}), **backend_versions(backends)},
        "host": provenance(),
        "cells": dict(previous),  # a cell to be rerun is replaced when its new one is in, not before
    }
    total = len(names) * len(backends)
    i = 0
    for n in names:
        for b in backends:
            i += 1
            key = f"{n}|{b}"
            old = previous.get(key)
            if (old and old.get("roll_deg_base") == roll_deg and old.get("rings") == rings
                    and old["status"] != "crash" and b not in rerun_backends):
                doc["cells"][key] = old
                continue
            if progress:
                progress(i, total, key)
            doc["cells"][key] = run_case(CASES[n], b, roll_deg, rings, timeout_s)
            if out is not None:
                write_json(out, doc)
    if out is not None:
        write_json(out, doc)
    return doc


def cell_text(cell: dict) -> str:
    """Short text for a table cell: status and its key numbers."""
    s = cell["status"]
    if s in ("refused", "crash"):
        return s
    bits = [s]
    ha = cell.get("half_angle_deg")
    if ha is not None and isinstance(ha, float) and math.isfinite(ha):
        bits.append(f"{ha:.1f} deg ({cell['half_angle_err_deg']:+.1f})")
    if cell.get("max_link_gap_mm") is not None and math.isfinite(cell["max_link_gap_mm"]):
        bits.append(f"gap {cell['max_link_gap_mm']:.2f} mm")
    pen = max(cell.get("max_penetration_mm") or 0.0, cell.get("sheet_penetration_mm") or 0.0)
    if pen > 0:
        bits.append(f"pen {pen:.1f} mm")
    if cell.get("n_balls"):
        bits.append(f"kept {cell['kept']}/{cell['n_balls']}")
    if through_sheet(cell):
        bits.append(f"through {through_sheet(cell)}")
    if cell.get("settled") is False:
        bits.append("unsettled")
    if cell.get("wall_s") is not None:
        bits.append(f"{cell['wall_s']:.0f} s")
    return ", ".join(bits)
