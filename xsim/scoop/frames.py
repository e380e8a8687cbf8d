"""Side views of one scoop, for a person to see what happened: the container's cross-section, the
hand (the sheet's vertices, or the spoon's, and the rigid mount's points) and the particles at a
few moments of the motion, projected on the vertical plane of travel.

``FrameRecorder`` is an observer for ``xsim.scoop.rollout.run_scoop`` (``observer=``): it keeps
the state every ``every_s`` seconds of the motion and at its last control step.
``frames_png`` draws a recorder's frames as a grid of panels (matplotlib, PNG bytes); ``xsim scoop
--frames FILE.png`` writes them, each panel titled with its phase and each particle coloured by
its counted outcome, faint until the moment its fate was decided (``xsim.scoop.fates``). The plane of travel is the vertical plane through the
container's axis along the travel direction (``xsim.scoop.pose.heading``); the view looks
along its normal, so what is drawn is the component in that plane (a particle beside the path
appears over it).
Millimetres on the axes.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Frame", "FrameRecorder", "inner_profile", "frames_png"]


@dataclass(frozen=True)
class Frame:
    t: float  # s of the motion
    hand: np.ndarray  # (N, 3) the sheet's (or spoon's) vertices, world
    mount: np.ndarray  # (M, 3) the rigid mount's points, world
    particles: np.ndarray  # (P, 3) particle centres, world


@dataclass
class FrameRecorder:
    """Keeps the state at t = 0, every ``every_s`` of the motion, and at its end."""

    every_s: float = 0.4
    frames: list[Frame] = field(default_factory=list)
    scene: object = None  # the simulated scene (read from the simulation at the first call)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.every_s) and self.every_s > 0):
            raise ValueError(f"frame interval {self.every_s!r} s: expected a positive number of seconds")

    def __call__(self, t: float, sim, last: bool = False) -> None:
        if self.scene is None:
            self.scene = sim.scene
        due = not self.frames or t - self.frames[-1].t >= self.every_s - 1e-9
        if due or (last and self.frames[-1].t != t):
            self.frames.append(Frame(float(t), np.array(sim.sheet_vertices(), float),
                                     np.array(sim.mount_points(), float), np.array(sim.particles(), float)))


def inner_profile(container, e: np.ndarray, n: int = 64) -> np.ndarray:
    """(2n, 2) the container's inner wall and floor in the vertical plane through its axis along
    ``e``: (distance along e, z), rim to rim, m."""
    phi = float(np.arctan2(e[1], e[0]))
    s = np.linspace(0.0, 1.0, n)
    ahead = container.inner_surface_point(s, np.full(n, phi))
    behind = container.inner_surface_point(s[::-1], np.full(n, phi + np.pi))
    pts = np.concatenate([behind, ahead])
    return np.c_[pts[:, :2] @ e[:2], pts[:, 2]]


OUTCOME_COLOURS = {"scooped": "tab:green", "overflow": "tab:red", "remaining": "tab:orange",
                   "through_sheet": "tab:purple"}


def frames_png(recorder: FrameRecorder, title: str, columns: int = 4, fates: list[dict] | None = None,
               phase_ends_s: dict | None = None) -> bytes:
    """A recorder's frames as a grid of side views (PNG bytes). With a result's
    ``particle_fates``, each particle in its outcome's colour (``OUTCOME_COLOURS``), faint before
    its ``decided_s``; with its ``detail["phase_ends_s"]``, each panel names its phase."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from .fates import phase_at
    from .pose import heading

    frames, scene = recorder.frames, recorder.scene
    if not frames:
        raise ValueError("no frames to draw")
    e = heading(scene.trajectory.waypoints)  # the plane of travel, as the motion defines it
    lines = [inner_profile(scene.container_model(), e) * 1e3]
    radius_mm = 1e3 * scene.balls.diameter / 2 if scene.balls.count else 0.0
    way = np.asarray(scene.trajectory.waypoints, float)
    path = np.c_[way @ e, way[:, 2]] * 1e3
    # the view holds the container and every pose of the hand; a particle that rolled off beyond
    # it is drawn at the view's edge (clipped)
    seen = np.concatenate([np.c_[f.hand @ e, f.hand[:, 2]] * 1e3 for f in frames] + lines)
    seen = seen[np.isfinite(seen).all(axis=1)]
    lo, hi = seen.min(axis=0) - 2 * radius_mm - 5, seen.max(axis=0) + 2 * radius_mm + 5
    rows = -(-len(frames) // columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 2.9 * rows), squeeze=False)
    for ax, f in zip(axes.flat, frames):
        for ln in lines:
            ax.plot(ln[:, 0], ln[:, 1], color="0.45", lw=1.0)
        ax.plot(path[:, 0], path[:, 1], ":", color="tab:red", lw=0.8)
        ax.scatter(f.hand @ e * 1e3, f.hand[:, 2] * 1e3, s=1.5, color="tab:blue", lw=0)
        if len(f.mount):
            ax.scatter(f.mount @ e * 1e3, f.mount[:, 2] * 1e3, s=1.5, color="0.2", lw=0)
        for i, p in enumerate(f.particles):
            if np.isfinite(p).all():
                xy = np.clip([p @ e * 1e3, p[2] * 1e3], lo, hi)
                colour, alpha = "tab:orange", 0.7
                if fates is not None:
                    colour = OUTCOME_COLOURS[fates[i]["outcome"]]
                    alpha = 0.9 if f.t >= fates[i]["decided_s"] - 1e-9 else 0.3
                ax.add_patch(Circle(tuple(xy), radius_mm, color=colour, alpha=alpha, lw=0))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        phase = f", {phase_at(f.t, phase_ends_s)}" if phase_ends_s is not None else ""
        ax.set_title(f"t = {f.t:.2f} s{phase}", fontsize=9)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(frames):]:
        ax.axis("off")
    particles = ("particles by outcome: scooped green, spilled red, remaining orange, through the sheet purple; "
                 "faint until decided" if fates is not None else "particles orange")
    fig.suptitle(title + "\n(side view along the travel, mm: container section grey, hand blue, mount black, "
                 f"waypoints red;\n{particles})", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
