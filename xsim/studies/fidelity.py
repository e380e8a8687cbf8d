"""``xsim fidelity``: do a backend's cheap fidelity levels rank scoop candidates as its faithful
level does, and how much cheaper are they?

**Candidates.** N points of the unit box of the paper's bounds (``Problem.bounds``, all five
parameters free), drawn by a Latin hypercube (``scipy.stats.qmc.LatinHypercube(d=5,
seed=seed)``, one stratum per candidate along every parameter; seed 0 by default) and mapped to
theta as the optimiser maps its own samples (``Problem.theta_of``). Every candidate is scored at
``faithful`` and at each cheaper level asked for (``xsim.optimize.fidelity``), on the same
container, media and pour seed.

**Per level** (against faithful, over the candidates scored at both):

* ``spearman_rho`` (and its p-value): ``scipy.stats.spearmanr`` of the two loss vectors (ties
  get their average rank; None when either vector is constant, where a rank correlation is not
  defined). Penalised rollouts keep their penalty loss, the loss an optimiser is told;
* ``top3_overlap``: how many of the level's 3 best candidates are among the faithful 3 best
  (each ranked by loss, ties broken by candidate index), 0-3; ``top3_overlap_with_ties``: the
  same where a level's pick counts when its faithful loss is no worse than the faithful third
  best (integer counts tie often); ``faithful_best_in_top3``: the faithful best is among the
  level's 3 best;
* ``cpu_s_per_rollout``: the mean over its rollouts of the worker's process CPU time
  (``Evaluation.detail["cpu_s"]``; the caller's wall time per rollout where a stand-in reports
  none), and ``speedup`` = faithful's mean / the level's. The rolled-hand cache
  (``xsim.scoop.rollout``) serves every rollout of an already rolled bucket in the same
  process: the same candidates in the same order meet it alike at every level, and
  ``roll_cached`` counts the rollouts it served;
* ``pick``: the level with the least CPU time per rollout whose ``spearman_rho`` is at least
  ``RHO_MIN`` = 0.8, or None (said so) when no level reaches it.

**The noise floor** (``NOISE``, on by default for a rollout objective): every candidate scored
once more at ``faithful`` with the next pour seed (``media_seed + 1``), summarised like a level
but never picked. Its rank correlation with faithful is what the pour's own randomness leaves of
the ranking: no cheap level can be expected to rank candidates better than another pour of the
same balls does, and where the floor's rho is below ``RHO_MIN`` the summary says that the
threshold asks more than the faithful level itself repeats.

**State.** The output folder holds ``fidelity-<backend>-<container>-<media>.json``: the manifest
(what is measured), the candidates and every evaluation, written atomically after every batch
of rollouts (``xsim.io.write_json``); ``--resume`` continues it after a kill (nothing finished
is rerun) and may add levels (the summary covers every level the file holds); another manifest,
or a level defined otherwise than in the file, is refused in one line. The Markdown table is
written beside it at the end.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from ..io import atomic_write_text, write_json
from ..optimize.objectives import objective_at
from ..optimize.fidelity import FAITHFUL, cheap_levels, level_updates

__all__ = ["FidelityStudyError", "FORMAT", "RHO_MIN", "NOISE", "sample_candidates", "run_fidelity_study", "summarise",
           "study_markdown", "study_path"]

FORMAT = "xsim-fidelity-study/1"
RHO_MIN = 0.8
NOISE = "faithful-next-pour"  # faithful at media_seed + 1: the noise floor's row


class FidelityStudyError(ValueError):
    """Bad study input or an unusable study file (one line for the user)."""


def study_path(out: Path, backend: str, container: str, media: str, hand: str = "sheet") -> Path:
    return Path(out) / f"fidelity-{backend}-{container}-{media}{'' if hand == 'sheet' else '-' + hand}.json"


def sample_candidates(problem, n: int, seed: int) -> list[list[float]]:
    """``n`` thetas: a Latin hypercube over the unit box of ``problem``'s free parameters."""
    from scipy.stats import qmc

    x = qmc.LatinHypercube(d=len(problem.free), seed=seed).random(n)
    b = problem.bounds()
    return [[float(v) for v in problem.theta_of(xi, b)] for xi in x]


def _manifest(problem, n: int, seed: int) -> dict:
    return {"format": FORMAT, "backend": problem.backend, "container": problem.container, "media": problem.media,
            "media_seed": problem.media_seed, "n_waypoints": problem.n_waypoints, "objective": problem.objective,
            "n_candidates": n, "sampling": {"method": "latin hypercube (scipy.stats.qmc.LatinHypercube)",
                                            "seed": seed, "space": "unit box of the paper's bounds"},
            "bounds": problem.bounds().to_dict(), **({} if problem.hand == "sheet" else {"hand": problem.hand})}


def _check_resume(path: Path, doc: dict, manifest: dict, levels: dict) -> None:
    theirs = doc.get("manifest", {})
    for key in sorted(set(theirs) | set(manifest)):
        if theirs.get(key) != manifest.get(key):
            raise FidelityStudyError(f"--resume {path}: the file holds another study ({key}: that one has "
                                     f"{theirs.get(key)!r}, this one {manifest.get(key)!r})")
    for name, updates in levels.items():
        if name in doc.get("levels", {}) and doc["levels"][name] != updates:
            raise FidelityStudyError(f"--resume {path}: level {name!r} was defined otherwise in that study "
                                     f"({doc['levels'][name]}); start another --out")


def run_fidelity_study(
    backend: str,
    container: str = "bowl-medium",
    media: str = "10-balls",
    n: int = 30,
    levels: list[str] | None = None,
    seed: int = 0,
    media_seed: int = 0,
    evaluator=None,
    out: str | Path = Path("reports/fidelity"),
    resume: bool = False,
    objective: str = "scoop",
    analytic_delay_s: float = 0.0,
    chunk: int = 1,
    progress: Callable[[int, int, str], None] | None = None,
    noise_floor: bool = True,
    hand: str = "sheet",
) -> dict:
    """Score ``n`` sampled candidates at faithful and at each of ``levels`` (default: every
    cheaper level of ``backend``); the study document (also written to the output folder).
    ``hand``: the hand model scored (the levels were chosen on the sheet; a level's sheet-mesh
    updates leave the rigid spoon as it is, its time step does not)."""
    import json

    from ..optimize.problem import Problem
    from ..optimize.evaluators import SerialEvaluator
    from ..optimize.objectives import raise_uncounted

    if not isinstance(n, int) or n < 4:
        raise FidelityStudyError(f"--n {n}: need at least 4 candidates (a top 3 and a rank correlation)")
    if chunk < 1:
        raise FidelityStudyError(f"chunk {chunk}: need >= 1")
    names = list(dict.fromkeys(levels)) if levels else cheap_levels(backend)
    if not names:
        raise FidelityStudyError(f"backend {backend} defines no level cheaper than faithful")
    if FAITHFUL in names:
        raise FidelityStudyError("--levels faithful: faithful is always measured; name the cheaper levels")
    definitions = {name: level_updates(backend, name) for name in [FAITHFUL, *names]}  # refuses unknown ones
    problem = Problem(backend, container, media, media_seed, objective=objective, analytic_delay_s=analytic_delay_s,
                      hand=hand)
    objectives = {name: objective_at(problem, name) for name in definitions}
    if noise_floor and hasattr(objectives[FAITHFUL], "media_seed"):  # a rollout has a pour; a stand-in none
        definitions[NOISE] = {"media_seed": media_seed + 1}
        objectives[NOISE] = dataclasses.replace(objectives[FAITHFUL], media_seed=media_seed + 1)
    manifest = _manifest(problem, n, seed)
    path = study_path(Path(out), backend, container, media, hand)
    if path.exists():
        if not resume:
            raise FidelityStudyError(f"--out {out}: {path.name} there already holds a study; pass --resume to "
                                     "continue it or choose another --out")
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise FidelityStudyError(f"{path}: unreadable ({type(err).__name__}); the study file is damaged") from None
        if doc.get("manifest", {}).get("format") != FORMAT:
            raise FidelityStudyError(f"--resume {path}: not a study file of xsim fidelity")
        _check_resume(path, doc, manifest, definitions)
    else:
        doc = {"manifest": manifest, "levels": {}, "candidates": sample_candidates(problem, n, seed),
               "evaluations": {}, "timing": {}, "sessions": 0, "wall_s": 0.0, "cpu_s": 0.0}
    doc["levels"].update(definitions)
    doc["sessions"] += 1
    evaluator = evaluator or SerialEvaluator()
    session_start, cpu_start = time.perf_counter(), time.process_time()
    wall_before, cpu_before = float(doc["wall_s"]), float(doc["cpu_s"])

    def save():
        doc["wall_s"] = wall_before + time.perf_counter() - session_start
        doc["cpu_s"] = cpu_before + time.process_time() - cpu_start  # this process only; workers' is per rollout
        doc["summary"] = summarise(doc, [k for k in doc["evaluations"] if k != FAITHFUL])  # earlier sessions' too
        write_json(path, doc)
        atomic_write_text(path.with_suffix(".md"), study_markdown(doc))  # a stopped study shows what it has

    for name in objectives:
        doc["evaluations"].setdefault(name, [None] * n)
        doc["timing"].setdefault(name, [None] * n)
    save()
    cands = doc["candidates"]
    total = n * len(objectives)
    done = sum(e is not None for name in objectives for e in doc["evaluations"][name])
    for start in range(0, n, chunk):
        idx = list(range(start, min(n, start + chunk)))
        for name, obj in objectives.items():
            todo = [i for i in idx if doc["evaluations"][name][i] is None]
            if not todo:
                continue
            t0 = time.perf_counter()
            evs = evaluator.evaluate(obj, [cands[i] for i in todo])
            per = (time.perf_counter() - t0) / len(todo)
            for i, ev in zip(todo, evs):
                if not ev.raised:
                    doc["evaluations"][name][i] = ev.as_dict()
                    doc["timing"][name][i] = per
            done += sum(not ev.raised for ev in evs)
            save()
            raise_uncounted([f"candidate {i + 1} at {name}" for i in todo], evs, "fidelity study")
            if progress:
                progress(done, total, f"candidates {todo[0] + 1}-{todo[-1] + 1} at {name}")
    doc["executor"] = evaluator.describe()
    save()
    return doc


def _cpu(ev: dict, caller_wall: float | None) -> float | None:
    c = (ev.get("detail") or {}).get("cpu_s")
    return float(c) if c is not None else caller_wall


def _top3(losses: list[float], idx: list[int]) -> list[int]:
    return [i for _, i in sorted(zip(losses, idx))[:3]]


def summarise(doc: dict, names: list[str]) -> dict:
    """Per level: rank correlation and top-3 agreement with faithful, CPU per rollout, speed-up;
    and the pick (see the module doc)."""
    from scipy.stats import spearmanr

    ev, timing = doc["evaluations"], doc["timing"]

    def cpu_mean(name):
        vals = [_cpu(e, t) for e, t in zip(ev[name], timing[name]) if e is not None]
        vals = [v for v in vals if v is not None]
        return float(np.mean(vals)) if vals else None

    f_cpu = cpu_mean(FAITHFUL)
    per: dict[str, dict] = {FAITHFUL: {"cpu_s_per_rollout": f_cpu, "speedup": 1.0, "n": sum(
        e is not None for e in ev[FAITHFUL]), "penalised": sum(bool(e and e["penalised"]) for e in ev[FAITHFUL]),
        "roll_cached": sum(bool(e and (e.get("detail") or {}).get("roll_cached")) for e in ev[FAITHFUL])}}
    for name in names:
        idx = [i for i, (a, b) in enumerate(zip(ev[FAITHFUL], ev[name])) if a is not None and b is not None]
        lf = [ev[FAITHFUL][i]["loss"] for i in idx]
        ll = [ev[name][i]["loss"] for i in idx]
        rho = p = None
        if len(idx) >= 3 and len(set(lf)) > 1 and len(set(ll)) > 1:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = spearmanr(lf, ll)
            rho, p = float(res.statistic), float(res.pvalue)
            rho = None if not math.isfinite(rho) else rho
        top_f, top_l = _top3(lf, idx), _top3(ll, idx)
        third = sorted(lf)[2] if len(lf) >= 3 else None
        c = cpu_mean(name)
        per[name] = {
            "n": len(idx),
            "spearman_rho": rho,
            "spearman_p": p,
            "top3_faithful": top_f,
            "top3_level": top_l,
            "top3_overlap": len(set(top_f) & set(top_l)),
            "top3_overlap_with_ties": (sum(ev[FAITHFUL][i]["loss"] <= third for i in top_l)
                                       if third is not None else None),
            "faithful_best_in_top3": bool(top_f) and top_f[0] in top_l,
            "cpu_s_per_rollout": c,
            "speedup": (f_cpu / c) if (f_cpu and c) else None,
            "penalised": sum(bool(ev[name][i]["penalised"]) for i in idx),
            "roll_cached": sum(bool((ev[name][i].get("detail") or {}).get("roll_cached")) for i in idx),
            "mean_abs_loss_difference": float(np.mean(np.abs(np.subtract(ll, lf)))) if idx else None,
            "scooped_faithful": [ev[FAITHFUL][i]["scooped"] for i in idx],
            "scooped_level": [ev[name][i]["scooped"] for i in idx],
        }
    ok = [nm for nm in names if nm != NOISE and per[nm]["spearman_rho"] is not None
          and per[nm]["spearman_rho"] >= RHO_MIN and per[nm]["cpu_s_per_rollout"] is not None]
    pick = min(ok, key=lambda nm: per[nm]["cpu_s_per_rollout"]) if ok else None
    note = (f"{pick}: the cheapest level with Spearman rho >= {RHO_MIN:g}" if pick else
            f"none: no level reached Spearman rho >= {RHO_MIN:g} against faithful")
    floor = per.get(NOISE, {}).get("spearman_rho") if NOISE in names else None
    if NOISE in names:
        note += (f"; the noise floor (faithful against faithful at the next pour seed) has rho "
                 f"{'undefined' if floor is None else format(floor, '+.2f')}")
        if floor is None or floor < RHO_MIN:
            note += f", so rho >= {RHO_MIN:g} asks more than the faithful level repeats between two pours"
    return {"levels": per, "rho_min": RHO_MIN, "pick": pick, "noise_floor_rho": floor, "pick_note": note}


def _f(v, spec):
    return "-" if v is None else format(v, spec)


def _partial_lines(doc: dict) -> list[str]:
    n = doc["manifest"]["n_candidates"]
    have = min(sum(e is not None for e in evs) for evs in doc["evaluations"].values())
    if have >= n:
        return []
    return [f"**Partial:** {have} of {n} candidates at every level so far (a --resume continues it); every "
            "figure below is over the candidates done.", ""]


def study_markdown(doc: dict) -> str:
    m, s = doc["manifest"], doc["summary"]
    lines = [f"# Fidelity study: {m['container']}, {m['media']}, {m['backend']}, hand {m.get('hand', 'sheet')}", "",
             f"{m['n_candidates']} candidates ({m['sampling']['method']}, seed {m['sampling']['seed']}, over the "
             f"{m['sampling']['space']}); pour seed {m['media_seed']}; objective {m['objective']}. Study wall "
             f"{doc['wall_s']:.0f} s over {doc['sessions']} session(s).", "",
             *_partial_lines(doc),
             "| level | updates | n | Spearman rho (p) | top-3 overlap | with ties | faithful best in top 3 | "
             "CPU s / rollout | speed-up | penalised | roll cached |",
             "|---" * 11 + "|"]
    for name, r in s["levels"].items():
        upd = ", ".join(f"{k}={v}" for k, v in doc["levels"][name].items()) or "(defaults)"
        if name == NOISE:
            upd = f"faithful, pour seed {doc['levels'][name]['media_seed']} (noise floor, never picked)"
        if name == FAITHFUL:
            lines.append(f"| {name} | {upd} | {r['n']} | - | - | - | - | {_f(r['cpu_s_per_rollout'], '.1f')} | 1 | "
                         f"{r['penalised']} | {r['roll_cached']} |")
            continue
        rho = "undefined (constant losses)" if r["spearman_rho"] is None else \
            f"{r['spearman_rho']:+.2f} ({_f(r['spearman_p'], '.2g')})"
        lines.append(f"| {name} | {upd} | {r['n']} | {rho} | {r['top3_overlap']}/3 | "
                     f"{_f(r['top3_overlap_with_ties'], 'd')}/3 | {'yes' if r['faithful_best_in_top3'] else 'no'} | "
                     f"{_f(r['cpu_s_per_rollout'], '.1f')} | {_f(r['speedup'], '.2f')} | {r['penalised']} | "
                     f"{r['roll_cached']} |")
    lines += ["", f"Pick: {s['pick_note']}.", "", "Losses per candidate:", "",
              "| candidate | " + " | ".join(s["levels"]) + " |", "|---" * (len(s["levels"]) + 1) + "|"]
    for i in range(m["n_candidates"]):
        cells = []
        for name in s["levels"]:
            e = doc["evaluations"][name][i]
            cells.append("-" if e is None else f"{e['loss']:+.3f} ({e['scooped']}/{e['n_particles']})"
                         + (" pen." if e["penalised"] else ""))
        lines.append(f"| {i} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
