"""Where things start: the balls above the cone or poured into the container, and the grip
ring's place at each roll stage. Pure functions of (scene, hand): every backend calls them, so
all of them drop the same balls from the same places and hold the grip at the same targets."""

from __future__ import annotations

import numpy as np

from .hand_models import Hand, ideal_cone
from .scene import Scene, SceneError

__all__ = ["ball_starts", "ball_starts_many", "container_starts", "grip_targets"]


def grip_targets(scene: Scene, hand: Hand, stage: int) -> np.ndarray:
    """Hand-frame places of the grip ring at ``stage``: on the ideal cone of that stage's
    overlap (the pre-cone at stage 0). The mount rolls the sheet's inner ring with the links, as
    the real hand's frame and rollers do; scenes without ``hand.grip`` hold only the apex and
    leave the whole shape to the sheet."""
    grip = hand.mount.grip
    if stage == 0:
        return hand.start_positions(scene.hand.precone_slope)[grip]
    cone = ideal_cone(stage * hand.schedule.step_rad, hand.mesh.radius)
    return cone.positions(hand.mesh)[grip]


def ball_starts(scene: Scene, hand: Hand, R: np.ndarray | None = None, p: np.ndarray | None = None) -> np.ndarray:
    """(P, 3) world start centres of the scene's balls, the hand at (R, p) (default: the scene's
    pose). Poured into the container if the scene has one (``container_starts``), else layers
    above the cone's opening: a sunflower pattern inside the ideal rim, layers 1.1 diameters
    apart, starting ``drop_height`` above the rim plane, with a seeded jitter of 0.5 mm."""
    R = scene.hand_rotation() if R is None else np.asarray(R, float)
    p = np.asarray(scene.hand.position, float) if p is None else np.asarray(p, float)
    return ball_starts_many([scene], [hand], R[None], p[None])


def ball_starts_many(scenes: list[Scene], hands: list[Hand], R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``ball_starts`` of every scene w with its hand at (R[w], p[w]), one world after another:
    (sum of P_w, 3). Each distinct placement is made once: a pour per container and balls, the
    layers above a cone per balls, hand and rotation (then moved to each world's hand position)."""
    index: dict[tuple, int] = {}
    parts = []
    group = np.empty(len(scenes), np.int64)
    moved = np.zeros(len(scenes), bool)
    for w, (scene, hand) in enumerate(zip(scenes, hands)):
        b = scene.balls
        if b is None:
            key = ("none",)
        elif scene.container is not None:
            key = ("pour", scene.container, b.model_dump_json())
        else:
            key = ("cone", b.model_dump_json(), id(hand), np.asarray(R[w], float).tobytes())
            moved[w] = True
        if key not in index:
            index[key] = len(parts)
            parts.append(np.zeros((0, 3)) if b is None else container_starts(scene) if key[0] == "pour"
                         else _layers(b, hand.cone) @ np.asarray(R[w], float).T)
        group[w] = index[key]
    out = np.concatenate([np.zeros((0, 3))] + [parts[g] for g in group.tolist()])
    per_world = np.array([len(x) for x in parts], np.int64)[group]
    shift = np.repeat(moved, per_world)
    out[shift] += np.repeat(np.asarray(p, float), per_world, axis=0)[shift]
    return out


def _layers(b, cone) -> np.ndarray:
    """(P, 3) hand-frame centres of balls ``b`` in layers above ``cone``'s opening (see ``ball_starts``)."""
    rng = np.random.default_rng(b.seed)
    r_ball = b.diameter / 2
    usable = max(cone.rim_diameter / 2 - 1.2 * r_ball, 0.0)
    per_layer = max(1, int((usable / (1.1 * r_ball)) ** 2 * 0.8))
    out = []
    for i in range(b.count):
        layer, k = divmod(i, per_layer)
        n = min(per_layer, b.count - layer * per_layer)
        rad = usable * np.sqrt((k + 0.5) / n)
        ang = k * np.pi * (3 - np.sqrt(5))
        z = cone.depth + b.drop_height + layer * 1.1 * b.diameter
        out.append((rad * np.cos(ang), rad * np.sin(ang), z))
    return np.asarray(out).reshape(-1, 3) + rng.uniform(-5e-4, 5e-4, size=(b.count, 3))


_POURED: dict[tuple[str, str], np.ndarray] = {}  # (container, balls) -> starts: a batch's worlds share pours


def container_starts(scene: Scene) -> np.ndarray:
    """(P, 3) world start centres of balls poured into the scene's container: a seeded random
    loose packing, in layers 1.05 diameters apart from just above the inner floor, each ball at
    least one radius plus 1 mm inside the wall of its layer. They fall and settle once released
    (the rollout's settling phase). A pure function of the container and the balls (seed
    included), computed once per process for each."""
    key = (str(scene.container), scene.balls.model_dump_json())
    if key not in _POURED:
        if len(_POURED) > 256:
            _POURED.clear()
        _POURED[key] = _pour(scene)
    return _POURED[key].copy()


def _pour(scene: Scene) -> np.ndarray:
    b, c = scene.balls, scene.container_model()
    rng = np.random.default_rng(b.seed)
    r = b.diameter / 2
    out: list[np.ndarray] = []
    z = c.base_thickness + r + 1e-3
    while len(out) < b.count:
        # walls flare outwards: the narrowest section a ball spans is at its bottom
        s = float(np.clip(c.level_frac(z - r), 0.0, 1.0))
        ring = c.inner_ring(s, n=256)[:, :2]
        centre = ring.mean(axis=0)
        # the largest disc about the ring's centre that stays inside the wall
        reach = np.min(np.linalg.norm(ring - centre, axis=1)) - r - 1e-3
        layer: list[np.ndarray] = []
        for _ in range(2000):
            if len(out) + len(layer) >= b.count or reach <= 0:
                break
            p = centre + rng.uniform(-reach, reach, 2)
            if np.linalg.norm(p - centre) > reach:
                continue
            if all(np.linalg.norm(p - q[:2]) >= 2.02 * r for q in layer):
                layer.append(np.array([p[0], p[1], z]))
        if not layer:
            z += 1.05 * b.diameter
            if z > 10 * c.height + 0.5:
                raise SceneError(f"cannot place {b.count} balls of {b.diameter * 1e3:g} mm in {c.name}")
            continue
        out += layer
        z += 1.05 * b.diameter
    return np.asarray(out[: b.count])
