"""``xsim validate``: roll the hand on each backend, compare with the ideal cone, the reference
values and each other. Produces the JSON document other tools read (key names are an API)."""

from __future__ import annotations

import itertools
import platform
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..backends.base import BackendUnavailable, get_backend
from ..metrics import chamfer, cone_aligned
from .reference import load_reference
from .tolerances import COLLAPSED_FRACTION, LABELS, Tolerances
from ..backends import native_output
from ..roll import RollProgress, roll_to_rest
from ..scene import Scene, SceneError

__all__ = ["validate", "ValidateProgress", "RollEta", "COLD_START", "pairwise_gaps", "SHAPE_KEYS", "verdict", "VERDICTS", "FAILS_CHECK"]

VERDICTS = ("ok", "not settled", "outside tolerance", "collapsed", "unstable", "refused")
# What `xsim validate --check` fails on; "not settled" alone is reported, not failed: a cone whose
# shape is within tolerance but whose axis still turns slowly is a usable result.
FAILS_CHECK = ("outside tolerance", "collapsed", "unstable", "refused")

SHAPE_KEYS = ("half_angle_deg", "rim_diameter_mm", "depth_mm")


# What a backend's first run in a process does before its first stage ends, said while it does.
COLD_START = {"warp": "compiling Warp kernels (first run)"}
_ran: set[str] = set()  # backends validate has rolled in this process


class RollEta:
    """Seconds left in a roll, from the rate measured since its first stage ended (the first
    stage also pays for compiling or loading an engine's kernels)."""

    def __init__(self) -> None:
        self._ref: tuple[float, float] | None = None  # (wall_s, sim_s) at the first report past stage 1

    def __call__(self, p: RollProgress) -> float | None:
        if p.sim_s <= 0:
            return None
        if self._ref is None:
            self._ref = (p.wall_s, p.sim_s)
            return None
        wall, sim = p.wall_s - self._ref[0], p.sim_s - self._ref[1]
        if wall <= 0 or sim <= 0:
            return None
        return max(0.0, (p.total_sim_s - p.sim_s) * wall / sim)


@dataclass(frozen=True)
class ValidateProgress:
    """One backend's progress in ``validate``: ``state`` building, rolling, done or refused;
    while rolling, where the roll is, the seconds left (None until measured) and a note (a cold
    start)."""

    backend: str
    index: int  # 1-based, of n_backends
    n_backends: int
    state: str
    roll: RollProgress | None = None
    eta_s: float | None = None
    note: str | None = None

    @property
    def text(self) -> str:
        """The state in words, for a progress line: 'stage 3 of 7, 0.40 of 1.90 s simulated, ETA 12 s'."""
        r = self.roll
        if self.state == "done" and r is not None:
            return f"done in {r.wall_s:.1f} s"
        if self.state != "rolling" or r is None:
            return f"{self.state}: {self.note}" if self.note else self.state
        where = "settling" if r.settling else f"stage {r.stage} of {r.n_stages}"
        if self.note:  # what the first stage is busy with; no rate measured yet
            return f"{where}, {self.note}"
        eta = f", ETA {self.eta_s:.0f} s" if self.eta_s is not None else ""
        return f"{where}, {r.sim_s:.2f} of {r.total_sim_s:.2f} s simulated{eta}"


def _errors(result: dict, target: dict | None) -> dict | None:
    if target is None:
        return None
    return {
        key: (result[key] - target[key]) if target.get(key) is not None else None
        for key in SHAPE_KEYS
    }


def pairwise_gaps(results: dict[str, dict], hand) -> list[dict]:
    """Sim-to-sim gaps between every two backends that produced a shape."""
    out = []
    ok = {k: v for k, v in results.items() if v.get("stable") and "sheet" in v}
    for a, b in itertools.combinations(ok, 2):
        ra, rb = ok[a], ok[b]
        xa = np.asarray(ra["sheet"]["vertices"])
        xb = np.asarray(rb["sheet"]["vertices"])
        out.append(
            {
                "a": a,
                "b": b,
                "half_angle_diff_deg": ra["half_angle_deg"] - rb["half_angle_deg"],
                "rim_diameter_diff_mm": ra["rim_diameter_mm"] - rb["rim_diameter_mm"],
                "depth_diff_mm": ra["depth_mm"] - rb["depth_mm"],
                "chamfer_mm": 1e3 * chamfer(xa, xb),  # in the hand frame, as the sheets hang
                # shape alone: each sheet in its own fitted cone's frame (see metrics.cone_aligned)
                "chamfer_aligned_mm": 1e3 * chamfer(cone_aligned(hand, xa)[0], cone_aligned(hand, xb)[0]),
            }
        )
    return out


def error_vs_model(r: dict, model: dict, hand) -> dict:
    """A backend's result against the shared model's own answer (the ``exact`` backend)."""
    xa = np.asarray(r["sheet"]["vertices"])
    xm = np.asarray(model["sheet"]["vertices"])
    return {
        "backend": model["backend"],
        "half_angle_deg": r["half_angle_deg"] - model["half_angle_deg"],
        "rim_diameter_mm": r["rim_diameter_mm"] - model["rim_diameter_mm"],
        "out_of_round_mm": r["out_of_round_mm"] - model["out_of_round_mm"],
        "axis_tilt_deg": r["axis_tilt_deg"] - model["axis_tilt_deg"],
        # shape alone: each sheet in its own fitted cone's frame
        "chamfer_aligned_mm": 1e3 * chamfer(cone_aligned(hand, xa)[0], cone_aligned(hand, xm)[0]),
    }


def verdict(r: dict, ideal: dict, target: dict, tolerances: Tolerances) -> dict:
    """One backend's verdict: ``kind`` (one of ``VERDICTS``), the text the table prints, why, and
    whether ``--check`` fails on it.

    ``target`` holds the values the shape is judged against (``against`` names them; a key it
    lacks is not judged); a collapse is judged against the developable cone ``ideal``.
    """
    why: list[str] = []
    outside: list[str] = []
    errors: dict[str, float] = {}
    if "refused" in r:
        kind, why = "refused", [r["refused"]]
    elif not r.get("stable"):
        kind, why = "unstable", [r.get("failure") or "not stable"]
    else:
        lost = [f"{LABELS.get(k, k)} {r[k]:.1f} {unit} is below {COLLAPSED_FRACTION:g} of the developable cone's "
                f"{ideal[k]:.1f}" for k, unit in (("half_angle_deg", "deg"), ("depth_mm", "mm"))
                if not r[k] >= COLLAPSED_FRACTION * ideal[k]]
        for key, tol in tolerances.as_dict().items():
            if target.get(key) is None:
                continue
            err = errors[key] = r[key] - target[key]
            if not abs(err) <= tol:
                outside.append(key)
                unit = "deg" if key.endswith("_deg") else "mm"
                why.append(f"{LABELS[key]} {err:+.2f} {unit} against {target['against']} (tolerance {tol:g} {unit})")
        if lost:
            kind, why = "collapsed", lost + why
        elif outside:
            kind = "outside tolerance"
        elif not r.get("settled"):
            kind = "not settled"
            why = [f"half-angle drift {r['half_angle_drift_deg_per_s']:+.2f} deg/s, axis turn "
                   f"{r['axis_turn_deg_per_s']:.1f} deg/s over the last 0.2 s (settled: both below 1 deg/s)"]
        else:
            kind = "ok"
    text = f"outside tolerance: {', '.join(LABELS[k] for k in outside)}" if kind == "outside tolerance" else kind
    return {"kind": kind, "text": text, "why": why, "against": target.get("against"), "errors": errors,
            "outside": outside, "fails_check": kind in FAILS_CHECK}


def _targets(ideal: dict, entry, model: dict | None) -> tuple[dict, dict]:
    """What rows are judged against: (every row but the model's: the model's own row when it ran;
    the model's row and the rest: the reference file's values where it gives them, else the
    developable cone, whose out-of-round is 0 mm)."""
    base = {"against": "the developable cone", "half_angle_deg": ideal["half_angle_deg"],
            "rim_diameter_mm": ideal["rim_diameter_mm"], "out_of_round_mm": 0.0}
    given = {k: getattr(entry, k) for k in LABELS if entry is not None and getattr(entry, k) is not None}
    if given and entry.source != ideal["source"]:
        base.update(given, against="the reference")
    if model is None:
        return base, base
    return {"against": model["backend"], **{k: model[k] for k in LABELS}}, base


def validate(
    scene: Scene,
    backends: list[str],
    reference_path: str | Path | None = None,
    progress: Callable[[ValidateProgress], None] | None = None,
) -> dict:
    """Run ``scene`` on each backend; return the validation document.

    A backend that refuses the scene (an effect it cannot do) or is not installed appears with
    ``refused`` and the reason, not as a crash. Where a backend with the ``exact`` capability
    (the shared model's static minimum) ran, every other row gains ``error_vs_model``, and the
    model's row comes first. ``progress``, if given, hears of each backend as it is built, as
    its roll goes (``ValidateProgress``) and when it is done. What engines printed from C as they
    loaded is in ``engine_messages``.
    """
    hand = scene.hand_model()
    ideal = hand.cone.summary()
    refs, ref_path = load_reference(reference_path)
    entry = refs.at(scene.hand.roll_deg)
    reference = {"file": str(ref_path), **(entry.model_dump() if entry else {})}
    if entry is None:
        reference["note"] = f"no reference entry at roll {scene.hand.roll_deg:g} deg"
    # the shipped values are the developable cone itself: error_vs_reference then repeats error_vs_ideal
    reference["derived_from_cone"] = entry is not None and entry.source == ideal["source"]

    results: dict[str, dict] = {}
    exact = []
    for i, name in enumerate(backends, 1):
        cold = None if name in _ran else COLD_START.get(name)

        def tell(state: str, roll: RollProgress | None = None, eta_s: float | None = None,
                 note: str | None = None, name=name, i=i) -> None:
            if progress is not None:
                progress(ValidateProgress(name, i, len(backends), state, roll, eta_s, note))

        tell("building", note=cold)
        try:
            backend = get_backend(name)
            sim = backend.build(scene)
        except (SceneError, BackendUnavailable) as err:
            results[name] = {"refused": str(err), "stable": False}
            tell("refused")
            continue
        eta, last = RollEta(), []

        def on_roll(p: RollProgress, tell=tell, eta=eta, cold=cold, last=last) -> None:
            last[:] = [p]
            tell("rolling", p, eta(p), cold if p.sim_s <= 0 else None)

        r = roll_to_rest(sim, on_roll if progress is not None else None).as_dict()
        _ran.add(name)
        tell("done", last[0] if last else None)
        r["version"] = backend.version()
        if backend.can("exact"):
            exact.append(name)
        r["error_vs_ideal"] = _errors(r, ideal)
        r["error_vs_reference"] = _errors(r, entry.model_dump() if entry else None)
        r["roll_quantisation_deg"] = hand.schedule.quantisation_deg
        results[name] = r
    model = next((results[n] for n in exact if results[n]["stable"]), None)
    for name, r in results.items():
        if model is not None and r.get("stable") and r is not model:
            r["error_vs_model"] = error_vs_model(r, model, hand)
    tolerances = Tolerances().with_overrides(refs.tolerances.model_dump() if refs.tolerances else None)
    vs_model, vs_rest = _targets(ideal, entry, model)
    for name, r in results.items():
        r["verdict"] = verdict(r, ideal, vs_rest if r is model else vs_model, tolerances)
    # the model's row first
    results = {**{n: results[n] for n in exact}, **{n: r for n, r in results.items() if n not in exact}}

    return {
        "roll_deg": scene.hand.roll_deg,
        "ideal": ideal,
        "reference": reference,
        "backends": results,
        "pairwise": pairwise_gaps(results, hand),
        "tolerances": {**tolerances.as_dict(), "from": "the reference file" if refs.tolerances else "xsim's defaults"},
        "check_passed": not any(r["verdict"]["fails_check"] for r in results.values()),
        "engine_messages": {n: m for n, m in native_output.messages().items() if n in results},
        "scene": scene.model_dump(),
        "host": {"python": platform.python_version(), "machine": platform.machine(), "system": platform.system()},
    }
