"""Backend-neutral runs: roll the hand to rest in stages; the cup test.

Every backend runs the same schedule: stage n of the roll schedule for ``scene.stage_s`` of
simulated time each, then ``scene.settle_s`` with the final links. The half-angle is sampled
over the last 0.2 s to measure how fast the shape is still changing: a cone that is still
collapsing must not pass as a result.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from .backends.base import Batch, SerialBatch, Simulation
from .metrics import SheetCrossings, ShapeMetrics, fit_sheet_cone, shape_metrics

__all__ = ["RollResult", "RollProgress", "roll_to_rest", "CupResult", "run_cup", "DRIFT_WINDOW_S", "SETTLED_DEG_PER_S",
           "BLOWUP_DISPLACEMENT_M", "is_stable"]

DRIFT_WINDOW_S = 0.2
SETTLED_DEG_PER_S = 1.0  # |d half-angle / dt| and the axis' turn rate below this over the drift window: settled
BLOWUP_DISPLACEMENT_M = 0.2  # a vertex farther than this from its start: blown up (the scoop's test while the hand
# moves is xsim.scoop.rollout.SHEET_LOST_M, a distance from the container)
SAMPLES_IN_WINDOW = 5


@dataclass
class RollResult:
    backend: str
    half_angle_deg: float
    rim_diameter_mm: float
    depth_mm: float
    out_of_round_mm: float
    apex_offset_mm: float
    cone_rms_mm: float
    wall_s: float
    sim_s: float
    steps: int
    stable: bool
    settled: bool
    half_angle_drift_deg_per_s: float
    axis_tilt_deg: float  # fitted cone axis against the hand axis (how the sheet hangs from its mount)
    axis_turn_deg_per_s: float  # how fast the fitted axis still turns over the drift window
    max_link_gap_mm: float
    diagnostics: dict
    settings: dict
    deviations: list
    sheet: dict = field(repr=False)
    failure: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class RollProgress:
    """Where a staged roll is: roll ``stage`` of ``n_stages`` (the last one while ``settling``),
    ``sim_s`` of ``total_sim_s`` simulated since the roll began, ``wall_s`` of wall-clock time."""

    stage: int
    n_stages: int
    settling: bool
    sim_s: float
    total_sim_s: float
    wall_s: float


def _steps_for(sim: Simulation, seconds: float) -> int:
    return max(1, int(round(seconds / sim.dt)))


def is_stable(diag) -> tuple[bool, str | None]:
    if diag.non_finite:
        return False, "non-finite positions"
    if diag.max_displacement > BLOWUP_DISPLACEMENT_M:
        return False, f"blow-up: a vertex moved {diag.max_displacement:.3f} m from its start"
    bad = [w for w in diag.warnings if w.startswith("instability")]
    if bad:
        return False, bad[0]
    return True, None


def _half_angle_and_axis(sim: Simulation) -> tuple[float, np.ndarray]:
    """Fitted half-angle (deg) and cone axis (hand frame) of the current sheet."""
    x = sim.sheet_in_hand_frame()
    if not np.isfinite(x).all():
        return float("nan"), np.full(3, np.nan)
    fit = fit_sheet_cone(sim.hand, x)
    return float(np.rad2deg(fit.half_angle)), fit.axis


def _turn_rate_deg_per_s(times: list[float], axes: np.ndarray) -> float:
    """Largest angle the axis has turned from its first sample, per second since then."""
    if not np.isfinite(axes).all():
        return float("nan")
    cos = np.clip(axes[1:] @ axes[0], -1.0, 1.0)
    return float(np.max(np.rad2deg(np.arccos(cos)) / (np.asarray(times[1:]) - times[0])))


def _nan_metrics() -> dict:
    return {f.name: float("nan") for f in fields(ShapeMetrics)}


SETTLE_REPORTS = 4  # progress reports in the settle before the drift window


def roll_to_rest(sim: Simulation | Batch, progress: Callable[[RollProgress], None] | None = None
                 ) -> RollResult | list[RollResult]:
    """Run the staged roll and the settle phase; measure the shape at the end.

    One simulation gives one ``RollResult``; a ``Batch`` gives one per world, all stepped
    together: the batch runs max_w(stages_w) stages of ``stage_s``, world w holds its final
    stage once it has reached it (so a world with fewer stages settles longer than it would
    alone), then all settle ``settle_s``. ``wall_s`` of a batch is shared by its worlds.

    ``progress``, if given, is called with a ``RollProgress`` as each stage starts, a few times
    during the settle and once at the end (``sim_s == total_sim_s``); it does not change the run."""
    if isinstance(sim, Simulation):
        return roll_to_rest(SerialBatch([sim]), progress)[0]
    batch = sim
    scene = batch.scenes[0]
    start = time.perf_counter()
    views = [batch.world(w) for w in range(batch.n_worlds)]
    steps_of = [v.hand.schedule.steps for v in views]
    n_stages = max(steps_of)
    stage_steps = max(1, int(round(scene.stage_s / batch.dt)))
    settle = max(1, int(round(scene.settle_s / batch.dt)))
    window = max(1, int(round(DRIFT_WINDOW_S / batch.dt)))
    total = n_stages * stage_steps + settle
    done_steps = 0

    def report(stage: int, settling: bool) -> None:
        if progress is not None:
            progress(RollProgress(stage=stage, n_stages=n_stages, settling=settling, sim_s=done_steps * batch.dt,
                                  total_sim_s=total * batch.dt, wall_s=time.perf_counter() - start))

    failure: list[str | None] = [None] * batch.n_worlds
    for k in range(1, n_stages + 1):
        report(k, False)
        batch.set_roll_stage([min(k, s) for s in steps_of])
        batch.step(stage_steps)
        done_steps += stage_steps
        for w, v in enumerate(views):
            if failure[w] is None and k <= steps_of[w] and not np.isfinite(v.sheet_vertices()).all():
                failure[w] = f"non-finite positions in stage {k}"
    report(n_stages, True)
    before = settle - window  # in a few chunks, so that a long settle reports as it goes
    chunk = max(1, -(-before // SETTLE_REPORTS))
    for i in range(0, before, chunk):
        batch.step(min(chunk, before - i))
        done_steps += min(chunk, before - i)
        report(n_stages, True)
    samples = [[_half_angle_and_axis(v) for v in views]]
    times = [batch.time]
    chunk = max(1, window // (SAMPLES_IN_WINDOW - 1))
    done = 0
    while done < window:
        n = min(chunk, window - done)
        batch.step(n)
        done += n
        done_steps += n
        times.append(batch.time)
        samples.append([_half_angle_and_axis(v) for v in views])
        if done < window:
            report(n_stages, True)
    wall = time.perf_counter() - start
    report(n_stages, True)  # the last: sim_s == total_sim_s
    angles = np.array([[a for a, _ in row] for row in samples])  # (samples, W)
    axes = np.array([[ax for _, ax in row] for row in samples])  # (samples, W, 3)
    out = []
    for w, v in enumerate(views):
        drift = float(np.polyfit(times, angles[:, w], 1)[0]) if np.isfinite(angles[:, w]).all() else float("nan")
        turn = _turn_rate_deg_per_s(times, axes[:, w])
        tilt = float(np.rad2deg(np.arccos(np.clip(axes[-1, w, 2], -1.0, 1.0)))) if np.isfinite(turn) else float("nan")
        diag = v.diagnostics()
        converged = not [m for m in diag.warnings if m.startswith("not converged")]
        stable, why = is_stable(diag)
        fail = failure[w] or why
        x_hand = v.sheet_in_hand_frame()
        m = shape_metrics(v.hand, x_hand).as_dict() if stable and fail is None else _nan_metrics()
        out.append(RollResult(
            backend=v.backend, **m, wall_s=wall, sim_s=v.time, steps=v.steps_taken,
            stable=bool(stable and fail is None),
            settled=bool(stable and converged and np.isfinite(drift) and abs(drift) < SETTLED_DEG_PER_S
                         and np.isfinite(turn) and turn < SETTLED_DEG_PER_S),
            half_angle_drift_deg_per_s=drift, axis_tilt_deg=tilt, axis_turn_deg_per_s=turn,
            max_link_gap_mm=1e3 * diag.max_link_gap,
            diagnostics=diag.as_dict(), settings=dict(v.settings), deviations=[asdict(d) for d in v.deviations],
            sheet={"vertices": x_hand.tolist(), "faces": v.hand.mesh.faces.tolist(), "frame": "hand", "units": "m"},
            failure=fail,
        ))
    return out


@dataclass
class CupResult:
    backend: str
    n_balls: int
    kept: int
    through_sheet: int
    spilled: int
    max_penetration_mm: float
    half_angle_deg: float
    out_of_round_mm: float
    stable: bool
    wall_s: float
    sim_s: float
    settings: dict
    deviations: list

    def as_dict(self) -> dict:
        return asdict(self)


def ball_state(sim: Simulation):
    """Per ball, in the frame of the fitted cone: (h along the axis from the apex, signed
    distance inside the cone surface, radial distance), the cone depth and rim radius (m)."""
    balls = sim.world_to_hand(sim.particles())
    x = sim.sheet_in_hand_frame()
    fit = fit_sheet_cone(sim.hand, x)
    v = balls - fit.apex
    h = v @ fit.axis
    rho = np.linalg.norm(v - np.outer(h, fit.axis), axis=1)
    depth = float(np.max((x - fit.apex) @ fit.axis))
    inside = h * np.sin(fit.half_angle) - rho * np.cos(fit.half_angle)
    return h, inside, rho, depth, depth * float(np.tan(fit.half_angle))


def classify_balls(sim: Simulation, state=None) -> np.ndarray:
    """True for each ball kept in the cone: above the apex, inside the sheet's surface (one ball
    radius of slack), within the rim radius plus one ball radius and below the rim plane plus two
    ball radii (a ball resting on the others in a full cup still counts)."""
    h, inside, rho, depth, rim_r = state or ball_state(sim)
    r_ball = sim.scene.balls.diameter / 2
    return (h > 0) & (h < depth + 2 * r_ball) & (rho < rim_r + r_ball) & (inside > -r_ball)


def run_cup(sim: Simulation, check_s: float = 0.01) -> CupResult:
    """Roll, drop the balls, hold ``scene.hold_s``; count the balls kept in the cone.

    Every ``check_s`` each ball is located against the sheet (``xsim.metrics.SheetCrossings``,
    the rule the scoop counts ``through_sheet`` by): a ball whose side of the sheet flipped
    away from the rim, or whose path between two checks crossed the sheet, passed through it
    (``through_sheet``, whatever it did afterwards); of the rest, those in the cone at the end
    are kept (``classify_balls``) and the others spilled over the rim:
    kept + through_sheet + spilled == n_balls.
    """
    start = time.perf_counter()
    roll = roll_to_rest(sim)
    stable = roll.stable
    max_pen = 0.0
    crossings = SheetCrossings(sim.hand, sim.scene.balls.diameter / 2)
    through = np.zeros(sim.scene.balls.count, bool)
    if stable:
        if sim.scene.hand.grip:
            sim.engage_grip()
        sim.release_particles()
        crossings.update(sim.sheet_in_hand_frame(), sim.world_to_hand(sim.particles()))
        chunk = _steps_for(sim, check_s)
        total = _steps_for(sim, sim.scene.hold_s)
        done = 0
        while done < total:
            n = min(chunk, total - done)
            sim.step(n)
            done += n
            diag = sim.diagnostics()
            max_pen = max(max_pen, diag.max_penetration)
            if is_stable(diag)[1] is not None:
                stable = False
                break
            through = crossings.update(sim.sheet_in_hand_frame(), sim.world_to_hand(sim.particles())).copy()
    kept = classify_balls(sim) & ~through if stable else np.zeros_like(through)
    x = sim.sheet_in_hand_frame()
    m = shape_metrics(sim.hand, x) if stable else None
    return CupResult(
        backend=sim.backend,
        n_balls=sim.scene.balls.count,
        kept=int(kept.sum()),
        through_sheet=int(through.sum()),
        spilled=int((~kept & ~through).sum()),
        max_penetration_mm=1e3 * max_pen,
        half_angle_deg=m.half_angle_deg if m else float("nan"),
        out_of_round_mm=m.out_of_round_mm if m else float("nan"),
        stable=stable,
        wall_s=time.perf_counter() - start,
        sim_s=sim.time,
        settings=dict(sim.settings),
        deviations=[asdict(d) for d in sim.deviations],
    )
