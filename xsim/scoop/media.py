"""Granular media the SCU-Hand scoops, as ``BallsSpec`` presets, and the full scooping scene.

The paper names its media but gives no particle sizes; every number below is an ASSUMPTION,
stated once here:

* ``10-balls``, ``20-balls``: rigid balls of 15 mm diameter and 1.8 g (a plastic ball of that
  size: 1.8 g / (pi/6 * 15^3 mm^3) = 1.02 g/cm^3, polypropylene-like), Coulomb friction 0.5
  (plastic on plastic; MuJoCo combines pair friction by the maximum, so 0.5 holds for every pair
  the balls touch).
* ``rice``: about 50 g of rice, coarse-grained: 300 spheres of 6 mm diameter, 50 g / 300 =
  0.1667 g each. That is the grain density of rice (0.1667 g / 113.1 mm^3 = 1.47 g/cm^3, rice
  kernels 1.4-1.5) and, at a random packing fraction of ~0.6, a bulk volume of ~57 cm^3, close
  to the ~62 cm^3 that 50 g of rice (bulk density ~0.8 g/cm^3) fills. So mass, grain density and
  bulk volume match, while the grain count is ~20x smaller than real rice (~2500 grains in 50 g)
  and grains are round: what is lost is the shape (rice flows less freely) and the fine-scale
  spill. Friction 0.4 (rice on plastic, handbook 0.35-0.5). Cheap enough to run: 300 spheres.
* ``rice-150``, ``rice-600``: the same 50 g at the same grain density and friction in half or
  twice as many spheres (7.56 mm, 4.76 mm: the diameter scales as count^(-1/3)), for the
  sensitivity of a rice result to the grain count.
* ``rice-rolling-0.05``, ``rice-rolling-0.2``: ``rice`` whose grains resist rolling (the
  ``rolling_resistance`` effect, coefficient mu_r: a torque mu_r x radius x normal force against
  rolling), the usual stand-in in DEM for a grain that is not round. The two values are assumed,
  not calibrated on rice: they bracket a weak and a strong resistance, for the sensitivity of a
  rice result to grain shape. Backends without the effect refuse these media.

Particles start as a seeded loose pour above the container floor
(``xsim.placement.container_starts``) and settle under gravity while the hand rolls
(``xsim.scoop.rollout``): the settling phase.
"""

from __future__ import annotations

from typing import Any

from ..hand_models import HAND_MODELS
from ..scene import SHEET_EFFECTS, BallsSpec, Scene, SceneError, TrajectorySpec, parse_scene

__all__ = ["MEDIA", "media_spec", "scoop_scene", "SCOOP_EFFECTS", "SPOON_SCOOP_EFFECTS", "SCOOP_SETTINGS",
           "ROLL_CLEARANCE_M"]

MEDIA: dict[str, dict[str, Any]] = {
    "10-balls": {"count": 10, "diameter": 0.015, "mass": 1.8e-3, "friction": 0.5},
    "20-balls": {"count": 20, "diameter": 0.015, "mass": 1.8e-3, "friction": 0.5},
    "rice": {"count": 300, "diameter": 0.006, "mass": 0.050 / 300, "friction": 0.4},
}
MEDIA.update({f"rice-{n}": {**MEDIA["rice"], "count": n, "diameter": 0.006 * (300 / n) ** (1 / 3), "mass": 0.050 / n}
              for n in (150, 600)})  # the same 50 g of rice in other grain counts (same grain density)
MEDIA.update({f"rice-rolling-{mu_r}": {**MEDIA["rice"], "rolling_resistance": mu_r}
              for mu_r in (0.05, 0.2)})  # the 300 grains resisting rolling, as non-round grains do

SCOOP_EFFECTS = (
    "gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links", "hand_motion",
    "container_contact", "particles", "particle_contact", "particle_sheet_contact", "friction", "table",
)
# The rigid spoon's scoop: the same without the sheet's own effects (no stretch, bending, damping
# of the sheet, no roll links); particle_sheet_contact is the particles against the spoon.
SPOON_SCOOP_EFFECTS = tuple(name for name in SCOOP_EFFECTS if name not in SHEET_EFFECTS)

# Numerical settings a scoop runs with unless the caller overrides them, per backend. MuJoCo at
# dt = 1 ms (4x its roll-validation step): measured with the grip on, the rolled cone is as
# close to the developable one as at 0.25 ms (roll 20: 70.9 deg vs 70.8 ideal, rim 94.6 mm vs
# 94.4; roll 60: 56.3 vs 56.4 deg, 83.3 mm), and a rollout fits the 60 s budget. MuJoCo raises
# the 0.5 ms equality time constant to 2 dt = 2 ms and reports that as a deviation.
SCOOP_SETTINGS: dict[str, dict[str, Any]] = {"mujoco": {"dt": 0.001, "iterations": 200}}

# The hand rolls this far above the rim, over the container's centre: a flat 100 mm disc there
# touches neither the container nor the particles settling in it.
ROLL_CLEARANCE_M = 0.10


def media_spec(media: str, seed: int = 0) -> BallsSpec:
    """The ``BallsSpec`` of a named medium with the given settling seed."""
    if media not in MEDIA:
        raise SceneError(f"unknown media {media!r}; allowed: {', '.join(MEDIA)}")
    return BallsSpec(**MEDIA[media], seed=int(seed))


def scoop_scene(
    container: str,
    media: str,
    trajectory: TrajectorySpec | dict | None,
    seed: int = 0,
    roll_deg: float = 60.0,
    settings: dict[str, dict[str, Any]] | None = None,
    hand_model: str = "sheet",
) -> Scene:
    """The full scooping scene: hand (gripped, rolled to ``roll_deg``) over ``container`` holding
    ``media`` poured with ``seed``, and the ``trajectory`` it will follow.

    The hand starts at its roll pose: apex ``ROLL_CLEARANCE_M`` above the rim over the container
    centre, opening up. ``settings`` overrides ``SCOOP_SETTINGS`` per backend (key by key).
    ``hand_model``: ``sheet`` (the SCU-Hand) or ``spoon`` (the rigid spoon of the cone's size at
    ``roll_deg``, with ``SPOON_SCOOP_EFFECTS`` and no grip: nothing to grip).
    """
    from ..containers import CONTAINERS

    if container not in CONTAINERS:
        raise SceneError(f"unknown container {container!r}; allowed: {', '.join(CONTAINERS)}")
    if hand_model not in HAND_MODELS:
        raise SceneError(f"unknown hand model {hand_model!r}; allowed: {', '.join(HAND_MODELS)}")
    spoon = hand_model == "spoon"
    balls = media_spec(media, seed)
    c = CONTAINERS[container]
    merged = {k: dict(v) for k, v in SCOOP_SETTINGS.items()}
    for backend, values in (settings or {}).items():
        merged.setdefault(backend, {}).update(values)
    if isinstance(trajectory, TrajectorySpec):
        trajectory = trajectory.model_dump()
    return parse_scene(
        {
            "name": f"scoop-{container}-{media}",
            "hand": {"roll_deg": float(roll_deg), "axis": (0.0, 0.0, 1.0),
                     "position": (0.0, 0.0, c.height + ROLL_CLEARANCE_M), "grip": not spoon,
                     "model": hand_model},
            "effects": {**{name: name in (SPOON_SCOOP_EFFECTS if spoon else SCOOP_EFFECTS) for name in SCOOP_EFFECTS},
                        "rolling_resistance": balls.rolling_resistance > 0},
            "balls": balls.model_dump(),
            "container": container,
            "trajectory": trajectory,
            "settings": merged,
        }
    )
