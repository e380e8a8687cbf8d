"""``xsim select``: which backend to use for a task, and why.

Reads result documents (``xsim validate``, ``xsim bench``, ``xsim stability``) and scores every
backend on three things, each in [0, 1]:

* accuracy: the worst normalised shape error over the validate runs at the task's roll (all rolls
  given when none is named), e = max(|half-angle error| / tol_deg, |rim error| / tol_mm,
  out-of-round / tol_oor_mm), against the developable cone and against the reference file;
  score 1 / (1 + e); 0 for a run that was not stable or did not settle;
* speed: the fastest backend's time per rollout divided by this backend's (1 for the fastest);
* stability: the share of the hard-case suite's cells that are ``ok`` (refused cells, effects the
  backend cannot do, are left out of the share and listed).

score = (w_acc * accuracy + w_speed * speed + w_stab * stability) / (w_acc + w_speed + w_stab).
A backend that cannot do an effect the task needs is not eligible; one outside the stated
tolerances ranks below every one within them (unless ``require_tolerance`` is off). Without a
stability document the stability term is left out (its weight counts as 0) and the reasons say so.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

from .tolerances import Tolerances

__all__ = ["Tolerances", "TASK_EFFECTS", "select_backend", "classify_document"]

TASK_EFFECTS: dict[str, tuple[str, ...]] = {
    "roll": ("gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links"),
    "cup": ("gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links", "particles",
            "particle_contact", "particle_sheet_contact", "friction"),
    "scoop": ("gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links", "hand_motion",
              "container_contact", "particles", "particle_contact", "particle_sheet_contact", "friction", "table"),
}


def classify_document(doc: dict) -> str:
    """``validate``, ``bench``, ``stability``, ``scoop`` or ``other``, from the document's keys."""
    if doc.get("kind") in ("bench", "stability", "select"):
        return doc["kind"]
    if "pairwise" in doc and "backends" in doc and "roll_deg" in doc:
        return "validate"
    if doc.get("kind") in ("scoop", "transfer") or "scooped" in doc or "transfer" in str(doc.get("kind", "")):
        return "scoop"
    return "other"


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass
class _Entry:
    backend: str
    eligible: bool = True
    within_tolerance: bool = True
    accuracy: float | None = None
    speed: float | None = None
    stability: float | None = None
    wall_s: float | None = None
    worst_error: float | None = None
    reasons: list[str] = field(default_factory=list)
    numbers: dict = field(default_factory=dict)


def _capabilities(name: str):
    from ..backends.base import REGISTRY, BackendUnavailable, get_backend

    if name not in REGISTRY:
        return None
    try:
        return get_backend(name).CAPABILITIES
    except BackendUnavailable:
        return None


def select_backend(docs: list[dict], task: str = "roll", needs: tuple[str, ...] = (), roll_deg: float | None = None,
                   accuracy_weight: float = 1.0, speed_weight: float = 0.5, stability_weight: float = 0.5,
                   tolerances: Tolerances = Tolerances(), require_tolerance: bool = True,
                   max_wall_s: float | None = None, capabilities: dict[str, set[str]] | None = None) -> dict:
    """Rank the backends in ``docs`` for the task; return the machine-readable recommendation.

    ``capabilities`` (backend -> effects) replaces the installed backends' ``CAPABILITIES``."""
    if task not in TASK_EFFECTS:
        raise ValueError(f"unknown task '{task}'; allowed: {', '.join(TASK_EFFECTS)}")
    for w, n in ((accuracy_weight, "accuracy"), (speed_weight, "speed"), (stability_weight, "stability")):
        if not (_finite(w) and w >= 0):
            raise ValueError(f"--{n}-weight {w}: must be a number >= 0")
    if accuracy_weight + speed_weight + stability_weight <= 0:
        raise ValueError("the weights sum to 0: give at least one a positive value")
    kinds = [classify_document(d) for d in docs]
    validates = [d for d, k in zip(docs, kinds) if k == "validate"]
    if roll_deg is not None:
        validates = [d for d in validates if abs(d["roll_deg"] - roll_deg) < 1e-6]
    if not validates:
        have = sorted({d['roll_deg'] for d, k in zip(docs, kinds) if k == 'validate'})
        raise ValueError("no validate result" + (f" at roll {roll_deg:g} deg (have: {have})" if roll_deg is not None
                                                  else "") + ": run `xsim validate --json PATH` first")
    stabilities = [d for d, k in zip(docs, kinds) if k == "stability"]
    scoops = [d for d, k in zip(docs, kinds) if k == "scoop" and "backend" in d and "scooped" in d]
    benches = [d for d, k in zip(docs, kinds) if k == "bench"]
    need = tuple(dict.fromkeys(TASK_EFFECTS[task] + tuple(needs)))

    names = list(dict.fromkeys(n for d in validates for n in d["backends"]))
    entries = {n: _Entry(n) for n in names}
    for name, e in entries.items():
        caps = capabilities.get(name) if capabilities is not None else _capabilities(name)
        if caps is not None:
            missing = [x for x in need if x not in caps]
            if missing:
                e.eligible = False
                e.reasons.append(f"cannot do {', '.join(missing)}")
        # accuracy and cost over the validate runs
        worst, walls, rows = 0.0, [], []
        for d in validates:
            r = d["backends"].get(name)
            if r is None:
                continue
            if "refused" in r:
                e.eligible = False
                e.reasons.append(f"refused at roll {d['roll_deg']:g}: {r['refused']}")
                continue
            walls.append(r["wall_s"])
            if not r.get("stable") or not r.get("settled"):
                worst = math.inf
                e.reasons.append(f"roll {d['roll_deg']:g}: " + ("unstable" if not r.get("stable") else
                                 f"not settled (drift {r.get('half_angle_drift_deg_per_s', float('nan')):+.2f} deg/s)"))
                continue
            errs = {}
            for target in ("error_vs_ideal", "error_vs_reference"):
                t = r.get(target) or {}
                if _finite(t.get("half_angle_deg")):
                    errs[f"{target}.half_angle_deg"] = abs(t["half_angle_deg"]) / tolerances.half_angle_deg
                if _finite(t.get("rim_diameter_mm")):
                    errs[f"{target}.rim_diameter_mm"] = abs(t["rim_diameter_mm"]) / tolerances.rim_diameter_mm
            if _finite(r.get("out_of_round_mm")):
                errs["out_of_round_mm"] = abs(r["out_of_round_mm"]) / tolerances.out_of_round_mm
            if errs:
                worst = max(worst, max(errs.values()))
            rows.append({"roll_deg": d["roll_deg"], "half_angle_err_deg": (r.get("error_vs_ideal") or {}).get("half_angle_deg"),
                         "rim_err_mm": (r.get("error_vs_ideal") or {}).get("rim_diameter_mm"),
                         "out_of_round_mm": r.get("out_of_round_mm"), "wall_s": r["wall_s"]})
        e.numbers["validate"] = rows
        e.worst_error = worst
        e.accuracy = 0.0 if not math.isfinite(worst) else 1.0 / (1.0 + worst)
        e.within_tolerance = math.isfinite(worst) and worst <= 1.0 and bool(rows)
        if rows and math.isfinite(worst):
            e.reasons.append(("within" if e.within_tolerance else "outside") +
                             f" tolerance (worst error {worst:.2f} x tol)")
        e.wall_s = max(walls) if walls else None
        if max_wall_s is not None and e.wall_s is not None and e.wall_s > max_wall_s:
            e.eligible = False
            e.reasons.append(f"{e.wall_s:.1f} s per rollout > budget {max_wall_s:g} s")
        # stability
        ok = tot = refused = 0
        failed = []
        for s in stabilities:
            for cell in s["cells"].values():
                if cell["backend"] != name:
                    continue
                if cell["status"] == "refused":
                    refused += 1
                    continue
                tot += 1
                if cell["status"] == "ok":
                    ok += 1
                else:
                    failed.append(f"{cell['case']}: {cell['status']}")
        if tot:
            e.stability = ok / tot
            e.reasons.append(f"stability {ok}/{tot} ok" + (f", {refused} refused" if refused else "")
                             + (f" (failed: {', '.join(failed[:4])}{'...' if len(failed) > 4 else ''})" if failed else ""))
        e.numbers["stability"] = {"ok": ok, "total": tot, "refused": refused, "failed": failed}
        for sc in scoops:  # the task's own scoops (e.g. on the user's container): reported beside the ranking
            if sc["backend"] != name:
                continue
            where = _container_label(sc)
            e.reasons.append(f"scoop on {where}: {sc['scooped']}/{sc.get('n_particles', '?')} scooped, "
                             f"{sc.get('verdict', '?')}, {sc.get('wall_s', float('nan')):.0f} s")
            e.numbers.setdefault("scoops", []).append(
                {k: sc.get(k) for k in ("container", "media", "scooped", "overflow", "remaining", "through_sheet",
                                        "verdict", "wall_s")} | {"container_source": sc.get("container_source")})
        for b in benches:
            t = (b.get("summary", {}).get("time_to_1deg", {}).get(name) or {})
            for roll, v in t.items():
                if roll_deg is not None and abs(float(roll) - roll_deg) > 1e-6:
                    continue
                if v.get("vs_cone"):
                    e.reasons.append(f"bench: within 1 deg of the cone in {v['vs_cone']['wall_s']:.1f} s at roll {roll}"
                                     f" ({v['vs_cone']['label']})")
                else:
                    e.reasons.append(f"bench: never within 1 deg of the cone at roll {roll}")
                e.numbers.setdefault("bench_time_to_1deg", {})[roll] = v

    walls = [e.wall_s for e in entries.values() if e.wall_s]
    fastest = min(walls) if walls else None
    for e in entries.values():
        e.speed = (fastest / e.wall_s) if (fastest and e.wall_s) else 0.0
    stab_w = stability_weight if stabilities else 0.0
    total_w = accuracy_weight + speed_weight + stab_w
    if total_w <= 0:
        raise ValueError("the weights that apply sum to 0 (no stability document was given)")
    ranking = []
    for e in entries.values():
        score = (accuracy_weight * (e.accuracy or 0.0) + speed_weight * (e.speed or 0.0)
                 + stab_w * (e.stability if e.stability is not None else 0.0)) / total_w
        ranking.append({**asdict(e), "score": score})

    def key(r):
        return (r["eligible"], r["within_tolerance"] or not require_tolerance, r["score"])

    ranking.sort(key=key, reverse=True)
    choice = ranking[0]["backend"] if ranking and ranking[0]["eligible"] else None
    notes = []
    if choice and require_tolerance and not ranking[0]["within_tolerance"]:
        notes.append("no eligible backend is within the stated tolerances: the choice is the best of the rest")
    if not stabilities:
        notes.append("no stability document given: the stability weight was not used")
    return {
        "kind": "select",
        "choice": choice,
        "task": {"task": task, "needs": list(need), "roll_deg": roll_deg, "max_wall_s": max_wall_s},
        "weights": {"accuracy": accuracy_weight, "speed": speed_weight, "stability": stab_w},
        "tolerances": asdict(tolerances),
        "require_tolerance": require_tolerance,
        "ranking": ranking,
        "notes": notes,
        "containers": list({_container_label(d): d.get("container_source") or {"name": d.get("container")}
                            for d in scoops}.values()),
    }


def _container_label(doc: dict) -> str:
    """A scoop result's container in a few words: a built-in's name, a user container's file name."""
    source = doc.get("container_source") or {}
    if source.get("file"):
        return f"{source['file'].rsplit('/', 1)[-1]} ({source.get('type', 'user')}, sha256 {source.get('sha256', '')[:8]})"
    return str(doc.get("container"))
