"""Phase 1 of a scoop, the rolled hand with its settled particles, kept: in memory per process (up to
``reserve_roll_cache`` entries) and, where ``$XSIM_ROLL_CACHE`` names a folder, on disk (one file per
roll, named for the scene, the overrides and xsim's own source); rolls made side by side in helper
processes for a batch; and the rigid spoon's phase 1 (``settle_rigid``)."""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections import OrderedDict
from functools import lru_cache
from pathlib import Path

from ..backends.base import Simulation, get_backend
from ..scene import Scene

__all__ = ["reserve_roll_cache", "clear_roll_cache", "cache_key", "rolled_hand", "ROLL_CACHE_ENV", "disk_path",
           "settle_rigid", "roll_side_by_side"]

_ROLL_CACHE: "OrderedDict[str, tuple[Simulation, dict, dict]]" = OrderedDict()
_ROLL_CACHE_SIZE = 32  # an optimiser's population visits a few of the 21 roll buckets


def reserve_roll_cache(entries: int) -> None:
    """Keep at least ``entries`` rolled hands: N optimisations in lock-step visit N times the
    buckets of one, and a roll evicted is a roll redone (a cached Warp hand holds a few MB, a
    MuJoCo one about 18 MB)."""
    global _ROLL_CACHE_SIZE
    _ROLL_CACHE_SIZE = max(_ROLL_CACHE_SIZE, int(entries))


def clear_roll_cache() -> None:
    _ROLL_CACHE.clear()


def cache_key(backend: str, scene: Scene, overrides: dict | None = None) -> str:
    key = backend + "|" + scene.model_copy(update={"trajectory": None}).model_dump_json()
    return key + ("|" + json.dumps(overrides, sort_keys=True) if overrides else "")


def rolled_hand(backend: str, scene: Scene, use_cache: bool, sim: Simulation | None = None,
            overrides: dict | None = None) -> tuple[Simulation, dict, bool, float]:
    """A simulation whose hand is rolled and whose particles have settled (phase 1); ``sim``:
    a fresh simulation of ``scene`` to do it in (else one is built with ``overrides``). Cached
    in memory (``_ROLL_CACHE``) and, where ``$XSIM_ROLL_CACHE`` names a folder, on disk."""
    from ..roll import roll_to_rest

    key = cache_key(backend, scene, overrides)
    if use_cache and key in _ROLL_CACHE:
        sim, state, roll = _ROLL_CACHE[key]
        _ROLL_CACHE.move_to_end(key)
        start = time.perf_counter()
        sim.set_state(state)
        return sim, roll, True, time.perf_counter() - start
    start = time.perf_counter()
    can_snapshot = get_backend(backend).can("snapshot")
    disk = disk_path(key) if use_cache and can_snapshot and sim is None else None
    if disk is not None and disk.exists():
        from ..io import read_state

        doc = read_state(disk)
        if doc.get("key") == key:
            sim = get_backend(backend).build(scene, **(overrides or {}))
            sim.set_state(doc["state"])
            _remember(key, sim, doc["state"], doc["roll"])
            return sim, doc["roll"], True, time.perf_counter() - start
    if sim is None:
        sim = get_backend(backend).build(scene, **(overrides or {}))
    sim.release_particles()
    if scene.hand.model == "spoon":
        roll = settle_rigid(sim)
    else:
        r = roll_to_rest(sim)
        roll = {k: getattr(r, k) for k in ("half_angle_deg", "rim_diameter_mm", "out_of_round_mm", "stable", "failure",
                                           "sim_s")}
        roll["ideal"] = sim.hand.cone.summary()
    if use_cache and can_snapshot:
        state = sim.get_state()
        _remember(key, sim, state, roll)
        if disk is not None:
            from ..io import write_state

            write_state(disk, {"key": key, "state": state, "roll": roll})
    return sim, roll, False, time.perf_counter() - start


def _remember(key: str, sim: Simulation, state: dict, roll: dict) -> None:
    _ROLL_CACHE[key] = (sim, state, roll)
    while len(_ROLL_CACHE) > _ROLL_CACHE_SIZE:
        _ROLL_CACHE.popitem(last=False)


# A folder for rolled hands that outlive the process (one .npz per roll, named for the scene, the
# overrides and xsim's own source: any code change starts afresh); unset: memory only.
ROLL_CACHE_ENV = "XSIM_ROLL_CACHE"


@lru_cache(maxsize=1)
def _code_fingerprint() -> str:
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def disk_path(key: str) -> Path | None:
    folder = os.environ.get(ROLL_CACHE_ENV)
    if not folder:
        return None
    return Path(folder) / f"roll-{hashlib.sha256((_code_fingerprint() + key).encode()).hexdigest()[:32]}.npz"


def settle_rigid(sim: Simulation) -> dict:
    """Phase 1 for a rigid hand (the spoon): nothing rolls; the particles settle for as long as
    the sheet's staged roll at this roll angle and its settle take (``stage_s`` per stage, then
    ``settle_s``), with the hand at its roll pose. Returns the roll record's keys: the spoon's
    rim diameter, no half-angle (None) and no out-of-round (0), ``ideal`` the spoon's summary."""
    from ..roll import is_stable

    scene = sim.scene
    n = max(1, int(round((sim.hand.schedule.steps * scene.stage_s + scene.settle_s) / sim.dt)))
    sim.step(n)
    stable, why = is_stable(sim.diagnostics())
    spoon = scene.spoon_model()
    return {"half_angle_deg": None, "rim_diameter_mm": 1e3 * spoon.rim_diameter, "out_of_round_mm": 0.0,
            "stable": stable, "failure": why, "sim_s": sim.time, "ideal": spoon.summary()}


def _roll_to_disk(args) -> None:
    backend, scene, overrides = args
    rolled_hand(backend, scene, True, overrides=overrides)


def roll_side_by_side(backend: str, scenes: list[Scene], overrides: dict, workers: int) -> set[str]:
    """Phase 1 of the scenes whose roll is in neither cache, in up to ``workers`` spawned
    processes, each writing its roll to the disk cache (only where ``$XSIM_ROLL_CACHE`` is set
    and phase 1 runs on the CPU); returns the keys rolled. One roll, or one worker: none (the
    batch rolls them itself, one after another)."""
    engine = get_backend(backend)
    if workers < 2 or not os.environ.get(ROLL_CACHE_ENV) or not engine.can("snapshot"):
        return set()
    todo = {}
    for sc in scenes:
        key = cache_key(backend, sc, overrides)
        if key not in _ROLL_CACHE and key not in todo and not disk_path(key).exists():
            if str(engine.settings_for(sc, **overrides).get("device", "cpu")) != "cpu":
                return set()  # a card's context per process: not for helpers
            todo[key] = sc
    if len(todo) < 2:
        return set()
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    try:
        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn")) as pool:
            list(pool.map(_roll_to_disk, [(backend, sc, overrides) for sc in todo.values()]))
    except Exception as err:  # noqa: BLE001 - the batch rolls what is missing itself
        import warnings

        warnings.warn(f"rolls in helper processes failed ({type(err).__name__}: {err}); rolling here")
    return {key for key in todo if disk_path(key).exists()}
