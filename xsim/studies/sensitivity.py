"""``xsim sensitivity``: what moves the scooped count, one parameter at a time, per engine.

**What is varied.** Only what an engine reads from the scene (``PARAMETERS``; each with its
test values in SI, the scene's own value as the base, and the source or reason of the range):

* ``friction``: ``balls.friction``, the one Coulomb coefficient of every contact. The scene maps
  a single coefficient (``Scene.friction_coefficient``): MuJoCo gives it to every geom and
  combines a pair by the maximum, Warp gives it to every particle. Ball-sheet, ball-ball and
  ball-container friction are therefore one parameter here; neither engine is told them apart.
* ``ball_mass``, ``ball_diameter`` (at the same mass, so the density changes with it): ``balls.*``.
  For rice the grain size is varied instead as ``grain_count`` (the media ``rice-600`` and
  ``rice-150``: the same 50 g in smaller or larger grains; ``xsim.scoop.media``).
* ``sheet_thickness``, ``sheet_modulus``: ``hand.sheet.thickness``, ``hand.material.youngs_modulus``
  (both engines build the sheet's stretch and bending stiffness from them; a change re-rolls).
* ``speed``: ``trajectory.speed``, the hand's speed along the path.
* ``contact_timeconst``, ``contact_dampratio`` (MuJoCo only): ``settings.mujoco.contact_solref``,
  the contacts' softness (time constant) and their damping ratio, i.e. restitution (1: no
  bounce; a ratio zeta gives a restitution of about exp(-pi zeta / sqrt(1 - zeta^2))). Warp's
  contacts are position constraints (XPBD, inelastic): it reads no contact stiffness and no
  restitution, so these two are not varied there (``ENGINE_READS``).

**Design.** For each trajectory (the container's seed, and an optimum given as theta), each
pour (media seeds 0 .. pours-1), the base scene and every (parameter, value) variant: one
faithful scoop. Per (trajectory, parameter, value): the mean scooped (balls, or grams of rice)
over the pours, and its change from the base's mean. The ranking is by the largest change over
the parameter's values and the trajectories; the base's standard deviation over the pours is
the noise a change must beat (the table says which do).

**Executors.** ``serial``: ``run_scoop`` one rollout after another. ``batch`` (a backend with
``batch`` and ``snapshot``: Warp): ``run_scoop_batch`` over every pending rollout as one batch of
worlds (``batch_size`` at a time), each world its own variant and pour; ``device`` names the
Warp device of the batch. Every variant that changes the scene below the trajectory (all but
``speed``) and every pour has its own phase 1 (roll and settle, one world each): on a card those
one-world rolls, not the batch's lock-step, are most of the time. ``roll_device="cpu"`` runs them
on the CPU, and ``workers`` > 1 with ``$XSIM_ROLL_CACHE`` set runs that many side by side in
helper processes (``xsim.scoop.roll_cache.roll_side_by_side``).

**State.** ``OUT/rollouts-B.json`` holds every finished rollout of backend B, written atomically
after each rollout (serial) or batch; ``resume`` skips them, so a killed study continues, and a
later call with more pours or values runs only the new rollouts. ``OUT/sensitivity-B.json``,
``sensitivity-B.md`` (with the command that made it) and ``tornado-B.png`` are written at the end.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..io import atomic_write_bytes, atomic_write_text, write_json

__all__ = ["Parameter", "PARAMETERS", "ENGINE_READS", "SensitivityError", "parameters_for", "plan_rollouts",
           "run_sensitivity", "summarise", "sensitivity_markdown", "tornado_png"]


class SensitivityError(ValueError):
    """A bad request (one line for the user)."""


@dataclass(frozen=True)
class Parameter:
    name: str
    key: str  # the scene key (dotted) the value replaces; "media" swaps the medium
    unit: str  # of the values as stored (SI)
    values: tuple  # test values, SI (the base is the scene's own)
    source: str  # why this range
    media: str = "balls"  # "balls" or "rice": the media family it applies to
    scale: float = 1.0  # shown value = stored x scale (mm, g, GPa: the table's units)
    shown_unit: str = ""


PARAMETERS: tuple[Parameter, ...] = (
    Parameter("friction", "balls.friction", "", (0.3, 0.8),
              "no value in the paper; xsim's 0.5 is assumed (plastic on plastic). Dry polymer-on-polymer "
              "sliding coefficients in handbook tables lie near 0.2-0.5 (PP on PP about 0.3); 0.8 stands for a "
              "grippy (rubbery or scuffed) surface"),
    Parameter("ball_mass", "balls.mass", "kg", (1.0e-3, 2.6e-3),
              "no value in the paper; a solid 15 mm ball weighs 1.6 g in PP (0.90 g/cm^3) and 2.5 g in POM "
              "(1.41 g/cm^3); a hollow or foamed ball less", scale=1e3, shown_unit="g"),
    Parameter("ball_diameter", "balls.diameter", "m", (0.012, 0.018),
              "no value in the paper; 15 mm +- 20 % (at the same mass)", scale=1e3, shown_unit="mm"),
    Parameter("sheet_thickness", "hand.sheet.thickness", "m", (0.18e-3, 0.22e-3),
              "the paper's 0.2 mm sheet +- 10 % (an assumed thickness tolerance of extruded sheet; bending "
              "stiffness goes as t^3: x0.73 to x1.33)", scale=1e3, shown_unit="mm"),
    Parameter("sheet_modulus", "hand.material.youngs_modulus", "Pa", (1.1e9, 2.0e9),
              "polypropylene: copolymer grades about 1.1 GPa, homopolymer 1.4-1.5 GPa (xsim's 1.5), oriented "
              "sheet 2 GPa and more", scale=1e-9, shown_unit="GPa"),
    Parameter("speed", "trajectory.speed", "m/s", (0.05, 0.20),
              "no speed in the paper; xsim's 0.1 m/s along the path (an assumption) halved and doubled"),
    Parameter("contact_timeconst", "settings.mujoco.contact_solref.0", "s", (0.004, 0.008),
              "MuJoCo's contact softness: xsim's 2 ms is the stiffest the scoop's 1 ms step allows (MuJoCo "
              "raises a time constant below 2 dt); 2x and 4x softer", scale=1e3, shown_unit="ms"),
    Parameter("contact_dampratio", "settings.mujoco.contact_solref.1", "", (0.5, 0.2),
              "MuJoCo's contact damping ratio, i.e. restitution: xsim's 1.0 does not bounce; 0.5 and 0.2 give "
              "a restitution of about 0.16 and 0.53 (a plastic ball on a hard plastic floor: about 0.5-0.8; "
              "on a thin sheet less)"),
    Parameter("friction", "balls.friction", "", (0.35, 0.5),
              "rice on plastic, handbook 0.35-0.5 (xsim's 0.4)", media="rice"),
    Parameter("grain_count", "media", "grains", ("rice-600", "rice-150"),
              "the same 50 g in twice or half as many spheres (4.76 mm or 7.56 mm grains; xsim's 300 of 6 mm): "
              "the grain size", media="rice"),
)

# Rice shares the sheet's, the speed's and MuJoCo's contact parameters with the balls.
PARAMETERS = PARAMETERS + tuple(
    Parameter(p.name, p.key, p.unit, p.values, p.source, "rice", p.scale, p.shown_unit)
    for p in PARAMETERS if p.media == "balls" and p.name in ("sheet_thickness", "sheet_modulus", "speed",
                                                              "contact_timeconst", "contact_dampratio"))

# What each engine reads of them; a name missing from an engine's set is not varied there, for the reason given.
_ALL = {"friction", "ball_mass", "ball_diameter", "sheet_thickness", "sheet_modulus", "speed", "grain_count"}
ENGINE_READS: dict[str, dict] = {
    "mujoco": {"reads": _ALL | {"contact_timeconst", "contact_dampratio"}, "ignores": {}},
    "warp": {"reads": _ALL, "ignores": {
        "contact_timeconst": "Warp's contacts are XPBD position constraints: no contact stiffness to set",
        "contact_dampratio": "Warp's contacts are inelastic position constraints: no restitution to set"}},
}

TRAJECTORIES = ("seed", "optimum")


def _family(media: str) -> str:
    return "rice" if media.startswith("rice") else "balls"


def parameters_for(backend: str, media: str, names: list[str] | None = None) -> list[Parameter]:
    """The parameters varied on ``backend`` for ``media`` (all it reads, or the ``names`` among them)."""
    if backend not in ENGINE_READS:
        raise SensitivityError(f"backend {backend!r}: the sensitivity study states what it reads for "
                               f"{', '.join(ENGINE_READS)} only")
    reads = ENGINE_READS[backend]["reads"]
    family = _family(media)
    if family == "rice" and media != "rice":
        raise SensitivityError(f"media {media!r}: the rice study varies the grain count itself; use media rice")
    mine = [p for p in PARAMETERS if p.media == family and p.name in reads]
    if names:
        known = {p.name for p in mine}
        ignored = ENGINE_READS[backend]["ignores"]
        for n in names:
            if n in ignored:
                raise SensitivityError(f"parameter {n!r}: {backend} does not read it ({ignored[n]})")
            if n not in known:
                raise SensitivityError(f"parameter {n!r} for {media} on {backend}: allowed "
                                       f"{', '.join(p.name for p in mine)}")
        mine = [p for p in mine if p.name in names]
    return mine


def _value_label(p: Parameter, v) -> str:
    return str(v) if isinstance(v, str) else f"{v * p.scale:.4g}"


def _lookup(scene, key: str):
    """The scene's value at a dotted key; a ``settings.B.name`` the scene leaves out is backend B's default."""
    parts = key.split(".")
    if parts[0] == "settings":
        from ..backends.base import get_backend

        own = scene.settings.get(parts[1], {})
        node = own[parts[2]] if parts[2] in own else get_backend(parts[1]).default_settings()[parts[2]]
        rest = parts[3:]
    else:
        node, rest = scene.model_dump(), parts
    for part in rest:
        node = node[int(part)] if isinstance(node, list) else node[part]
    return node


def _base_value(p: Parameter, scene, media: str):
    return media if p.key == "media" else _lookup(scene, p.key)


def _variant(scene, p: Parameter, value, make_scene: Callable[[str], object]):
    """The scene with ``p`` at ``value``."""
    if p.key == "media":
        return make_scene(value)
    head, _, last = p.key.rpartition(".")
    if last.isdigit():  # one entry of a list setting (contact_solref's time constant or damping ratio)
        lst = list(_lookup(scene, head))
        lst[int(last)] = float(value)
        return scene.with_updates(**{head: lst})
    return scene.with_updates(**{p.key: value})


def plan_rollouts(backend: str, container: str, media: str, trajectories: dict[str, list[float] | None],
                  pours: int, parameters: list[Parameter], settings: dict | None = None) -> list[dict]:
    """Every rollout of the study: ``{"key", "trajectory", "parameter", "value", "pour", "scene"}``;
    the base rollouts have parameter ``base``."""
    from ..scoop.media import scoop_scene
    from ..scoop.trajectory import seed_trajectory

    plan = []
    for tname, theta in trajectories.items():
        traj, spec = seed_trajectory(container, theta)
        for pour in range(pours):
            def make(m, pour=pour, spec=spec, traj=traj):
                return scoop_scene(container, m, spec, seed=pour, roll_deg=traj.roll_bucket_deg, settings=settings)

            base = make(media)
            plan.append({"key": f"{tname}|base|{pour}", "trajectory": tname, "parameter": "base", "value": None,
                         "pour": pour, "scene": base})
            for p in parameters:
                for v in p.values:
                    plan.append({"key": f"{tname}|{p.name}={_value_label(p, v)}|{pour}", "trajectory": tname,
                                 "parameter": p.name, "value": v, "pour": pour, "scene": _variant(base, p, v, make)})
    return plan


def _record(result, media_of_scene: str) -> dict:
    return {"scooped": int(result.scooped), "scooped_g": float(result.scooped_g), "overflow": int(result.overflow),
            "remaining": int(result.remaining), "through_sheet": int(result.through_sheet),
            "collision": int(result.collision), "unreached": int(result.unreached), "loss": float(result.loss),
            "verdict": result.verdict, "failure": result.failure, "wall_s": float(result.wall_s),
            "cpu_s": float(result.cpu_s), "roll_bucket_deg": float(result.roll_bucket_deg), "media": media_of_scene}


def run_sensitivity(backend: str, container: str = "bowl-medium", media: str = "10-balls",
                    trajectories: dict[str, list[float] | None] | None = None, pours: int = 3,
                    parameters: list[str] | None = None, executor: str = "serial", batch_size: int = 0,
                    device: str | None = None, out: str | Path | None = None, resume: bool = False,
                    command: str = "", progress: Callable[[str], None] | None = None, run: bool = True,
                    roll_device: str | None = None, workers: int = 1) -> dict:
    """The study (module doc); returns the document written to ``OUT/sensitivity-B.json``.
    ``run=False``: run nothing, write the table from the rollouts finished so far. ``roll_device``:
    where a batch's phase 1 runs (Warp's ``roll_device`` setting); ``workers``: ``run_scoop_batch``'s
    ``observe_workers`` (the batch's rolls side by side, where ``$XSIM_ROLL_CACHE`` is set)."""
    from ..backends.base import get_backend
    from ..scoop.rollout import run_scoop, run_scoop_batch

    if pours < 1:
        raise SensitivityError(f"pours={pours}: at least 1")
    if executor not in ("serial", "batch"):
        raise SensitivityError(f"executor {executor!r}: allowed serial, batch")
    engine = get_backend(backend)
    if executor == "batch" and not (engine.can("batch") and engine.can("snapshot")):
        raise SensitivityError(f"executor batch: {backend} has no batch of worlds (use serial)")
    if device is not None and not engine.can("cuda"):
        raise SensitivityError(f"device {device!r}: {backend} has no compute device setting (no cuda)")
    if roll_device is not None and device is None:
        raise SensitivityError(f"roll device {roll_device!r}: needs a device (where the batch runs)")
    if workers < 1 or (workers > 1 and executor != "batch"):
        raise SensitivityError(f"workers={workers}: at least 1, and more only with the batch executor")
    trajectories = dict(trajectories or {"seed": None})
    params = parameters_for(backend, media, parameters)
    settings = ({backend: {"device": device, **({"roll_device": roll_device} if roll_device else {})}}
                if device is not None else None)
    plan = plan_rollouts(backend, container, media, trajectories, pours, params, settings)
    out = Path(out) if out is not None else None
    state_path = out / f"rollouts-{backend}.json" if out is not None else None
    done: dict = {}
    if state_path is not None and state_path.exists():
        if not resume and run:
            raise SensitivityError(f"{state_path} exists: pass --resume to continue it, or another --out")
        done = json.loads(state_path.read_text(encoding="utf-8"))
    todo = [r for r in plan if r["key"] not in done] if run else []
    start = time.perf_counter()

    def save():
        if state_path is not None:
            write_json(state_path, done)

    def media_of(r):
        return r["scene"].name.split(f"scoop-{container}-", 1)[-1]

    if executor == "serial":
        for i, r in enumerate(todo):
            if progress:
                progress(f"[{i + 1}/{len(todo)}] {r['key']}")
            res = run_scoop(backend, r["scene"], media=media_of(r))
            done[r["key"]] = _record(res, media_of(r))
            save()
    else:
        size = batch_size if batch_size > 0 else max(len(todo), 1)
        for k in range(0, len(todo), size):
            chunk = todo[k:k + size]
            if progress:
                progress(f"batch {k // size + 1}: rollouts {k + 1}-{k + len(chunk)} of {len(todo)} as one batch of "
                         f"{len(chunk)} worlds")
            results = run_scoop_batch(backend, [r["scene"] for r in chunk], observe_workers=workers)
            for r, res in zip(chunk, results):
                done[r["key"]] = _record(res, media_of(r))
            save()
    doc = summarise(backend, container, media, trajectories, pours, params, done, command)
    doc["wall_s_this_call"] = time.perf_counter() - start
    doc["rollouts_this_call"] = len(todo)
    doc["executor"] = executor
    doc["rollouts_left"] = sum(1 for r in plan if r["key"] not in done)
    if out is not None:
        write_json(out / f"sensitivity-{backend}.json", doc)
        atomic_write_text(out / f"sensitivity-{backend}.md", sensitivity_markdown(doc))
        atomic_write_bytes(out / f"tornado-{backend}.png", tornado_png(doc))
    return doc


def _metric(media: str) -> tuple[str, str]:
    return ("scooped_g", "g") if _family(media) == "rice" else ("scooped", "balls")


def summarise(backend: str, container: str, media: str, trajectories: dict, pours: int, params: list[Parameter],
              done: dict, command: str = "") -> dict:
    """The ranked table from the finished rollouts ``done`` (key -> record)."""
    field, unit = _metric(media)
    from ..scoop.media import scoop_scene
    from ..scoop.trajectory import seed_trajectory

    probe = scoop_scene(container, media, seed_trajectory(container)[1])

    def values(tname, label):
        recs = [done.get(f"{tname}|{label}|{s}") for s in range(pours)]
        return [float(r[field]) for r in recs if r is not None], [r for r in recs if r is not None]

    base = {}
    for tname in trajectories:
        vals, recs = values(tname, "base")
        base[tname] = {"values": vals, "mean": float(np.mean(vals)) if vals else None,
                       "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else None,
                       "flagged": sum(1 for r in recs if r["failure"] or r["through_sheet"])}
    rows = []
    for p in params:
        row = {"parameter": p.name, "key": p.key, "unit": p.shown_unit or p.unit, "source": p.source,
               "base": _value_label(p, _base_value(p, probe, media)), "cells": [], "effect": None}
        for tname in trajectories:
            for v in p.values:
                label = _value_label(p, v)
                vals, recs = values(tname, f"{p.name}={label}")
                b = base[tname]["mean"]
                mean = float(np.mean(vals)) if vals else None
                row["cells"].append({"trajectory": tname, "value": label, "values": vals, "mean": mean,
                                     "delta": (mean - b) if (mean is not None and b is not None) else None,
                                     "n": len(vals),
                                     "flagged": sum(1 for r in recs if r["failure"] or r["through_sheet"])})
        deltas = [abs(c["delta"]) for c in row["cells"] if c["delta"] is not None]
        row["effect"] = max(deltas) if deltas else None
        rows.append(row)
    rows.sort(key=lambda r: -1.0 if r["effect"] is None else r["effect"], reverse=True)
    noise = [b["std"] for b in base.values() if b["std"] is not None]
    expected = len(trajectories) * pours * (1 + sum(len(p.values) for p in params))
    return {"kind": "sensitivity", "backend": backend, "container": container, "media": media, "metric": field,
            "unit": unit, "pours": pours, "trajectories": {k: (None if v is None else list(map(float, v)))
                                                          for k, v in trajectories.items()},
            "base": base, "rows": rows, "noise_std": max(noise) if noise else None,
            "ignored": ENGINE_READS[backend]["ignores"], "rollouts_done": sum(1 for k in done if k.split("|")[0]
                                                                             in trajectories),
            "rollouts_planned": expected, "command": command}


def _f(v, spec=".2f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def sensitivity_markdown(doc: dict) -> str:
    t = list(doc["trajectories"])
    lines = [f"# Scoop sensitivity on {doc['backend']}: {doc['container']}, {doc['media']}", "",
             f"One parameter at a time, {doc['pours']} pours each (media seeds 0-{doc['pours'] - 1}); the figure is "
             f"the mean {doc['metric']} ({doc['unit']}) over the pours, and its change from the base scene's mean. "
             f"Trajectories: {', '.join(t)}. Rollouts: {doc['rollouts_done']} of {doc['rollouts_planned']} planned"
             + (f" ({doc['rollouts_left']} left: `--resume` runs them)." if doc.get("rollouts_left") else "."),
             "", f"Made by: `{doc['command']}`" if doc.get("command") else "", "",
             "Base (every parameter at the scene's value): " + "; ".join(
                 f"{k} {_f(b['mean'])} +- {_f(b['std'])} ({', '.join(f'{v:g}' for v in b['values'])})"
                 for k, b in doc["base"].items()), ""]
    noise = doc.get("noise_std")
    lines += [f"Noise: the base's largest standard deviation over the pours is {_f(noise)} {doc['unit']}; a change "
              "smaller than that is marked ~ (not told apart from the pour's randomness).", "",
              "| rank | parameter | base | value: change of the mean (" + doc["unit"] + ") per trajectory | largest change |",
              "|---|---|---|---|---|"]
    for i, r in enumerate(doc["rows"], 1):
        cells = "; ".join(
            f"{c['trajectory']} {c['value']}: " + ("not run" if c["delta"] is None else
                                                   f"{c['delta']:+.2f}{' ~' if noise is not None and abs(c['delta']) <= noise else ''}"
                                                   f"{' (' + str(c['flagged']) + ' flagged)' if c['flagged'] else ''}"
                                                   f"{'' if c['n'] == doc['pours'] else ' (' + str(c['n']) + ' pours)'}")
            for c in r["cells"])
        unit = f" {r['unit']}" if r["unit"] else ""
        lines.append(f"| {i} | {r['parameter']} (`{r['key']}`) | {r['base']}{unit} | {cells} | {_f(r['effect'])} |")
    lines += ["", "Ranges (SI in the code; shown in the units above):", ""]
    lines += [f"- {r['parameter']}: {r['source']}." for r in doc["rows"]]
    if doc["ignored"]:
        lines += ["", f"Not varied on {doc['backend']} (the engine does not read them):", ""]
        lines += [f"- {k}: {why}." for k, why in doc["ignored"].items()]
    lines += ["", "Friction is one coefficient for every contact (ball-sheet, ball-ball, ball-container, "
              "sheet-container): the scene maps one, and the engines read one."]
    return "\n".join(x for x in lines if x is not None) + "\n"


def tornado_png(doc: dict) -> bytes:
    from ..io import figure_png

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ts = list(doc["trajectories"])
    fig, axes = plt.subplots(1, len(ts), figsize=(5.5 * len(ts), 0.45 * len(doc["rows"]) + 1.8), squeeze=False)
    for ax, tname in zip(axes[0], ts):
        rows = []
        for r in doc["rows"]:
            cells = [c for c in r["cells"] if c["trajectory"] == tname and c["delta"] is not None]
            if cells:
                rows.append((r["parameter"], cells))
        rows.sort(key=lambda rc: max(abs(c["delta"]) for c in rc[1]))
        for y, (name, cells) in enumerate(rows):
            for c in sorted(cells, key=lambda c: -abs(c["delta"])):  # the larger bar first: the smaller stays seen
                ax.barh(y, c["delta"], color="tab:blue" if c is cells[0] else "tab:orange", alpha=0.8, height=0.6)
                ax.text(c["delta"], y, f" {c['value']}", va="center", fontsize=6,
                        ha="left" if c["delta"] >= 0 else "right")
        ax.set_yticks(range(len(rows)), [n for n, _ in rows], fontsize=8)
        ax.axvline(0, color="k", lw=0.8)
        noise = doc.get("noise_std")
        if noise:
            ax.axvspan(-noise, noise, color="0.85", zorder=0, label="base std over pours")
            ax.legend(fontsize=7, loc="lower right")
        b = doc["base"][tname]
        ax.set_title(f"{tname}: base {_f(b['mean'])} {doc['unit']}", fontsize=9)
        ax.set_xlabel(f"change of mean {doc['metric']} ({doc['unit']}); blue: first value, orange: second")
    fig.suptitle(f"{doc['backend']}, {doc['container']}, {doc['media']}: one at a time, {doc['pours']} pours",
                 fontsize=9)
    fig.tight_layout()
    return figure_png(fig)
