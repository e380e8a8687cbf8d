"""``xsim validate``: roll the hand on each backend, compare with the ideal cone, the reference
values and each other. Produces the JSON document other tools read (key names are an API)."""

from __future__ import annotations

import itertools
import platform
from pathlib import Path

import numpy as np

from ..backends.base import BackendUnavailable, get_backend
from ..metrics import chamfer, cone_aligned
from .reference import load_reference
from ..rollout import roll_to_rest
from ..scene import Scene, SceneError

__all__ = ["validate", "pairwise_gaps", "SHAPE_KEYS"]

SHAPE_KEYS = ("half_angle_deg", "rim_diameter_mm", "depth_mm")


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


def _error_vs_model(r: dict, model: dict, hand) -> dict:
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


def validate(
    scene: Scene,
    backends: list[str],
    reference_path: str | Path | None = None,
    progress=None,
) -> dict:
    """Run ``scene`` on each backend; return the validation document.

    A backend that refuses the scene (an effect it cannot do) or is not installed appears with
    ``refused`` and the reason, not as a crash. Where a backend with the ``exact`` capability
    (the shared model's static minimum) ran, every other row gains ``error_vs_model``, and the
    model's row comes first.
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
    for name in backends:
        if progress:
            progress(name)
        try:
            backend = get_backend(name)
            sim = backend.build(scene)
        except (SceneError, BackendUnavailable) as err:
            results[name] = {"refused": str(err), "stable": False}
            continue
        r = roll_to_rest(sim).as_dict()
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
            r["error_vs_model"] = _error_vs_model(r, model, hand)
    # the model's row first
    results = {**{n: results[n] for n in exact}, **{n: r for n, r in results.items() if n not in exact}}

    return {
        "roll_deg": scene.hand.roll_deg,
        "ideal": ideal,
        "reference": reference,
        "backends": results,
        "pairwise": pairwise_gaps(results, hand),
        "scene": scene.model_dump(),
        "host": {"python": platform.python_version(), "machine": platform.machine(), "system": platform.system()},
    }
