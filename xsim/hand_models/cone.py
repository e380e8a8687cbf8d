"""The ideal developable cone that a disc of radius R rolled by overlap phi becomes.

Rolling is isometric: a point at polar radius s and polar angle psi of the flat disc lands at
distance s from the apex along a generator, at azimuth psi / sin(alpha) around the axis, where
the half-angle alpha satisfies sin(alpha) = 1 - phi / 360 deg (the rim of length 2 pi R wraps
around a circle of radius R sin(alpha) with the overlap phi counted twice).

Cone frame: apex at the origin, axis +z pointing out of the opening, the slit edge psi = 0 at
azimuth 0 (+x). All values in SI units and radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import SheetMesh

__all__ = ["IdealCone", "ideal_cone"]


@dataclass(frozen=True)
class IdealCone:
    roll_rad: float
    radius: float  # sheet radius R, m

    @property
    def sin_half_angle(self) -> float:
        return 1.0 - self.roll_rad / (2 * np.pi)

    @property
    def half_angle(self) -> float:
        return float(np.arcsin(self.sin_half_angle))

    @property
    def rim_diameter(self) -> float:
        return 2 * self.radius * self.sin_half_angle

    @property
    def depth(self) -> float:
        return self.radius * float(np.cos(self.half_angle))

    def positions(self, mesh: SheetMesh) -> np.ndarray:
        """Isometric target position of every vertex of ``mesh`` on this cone (cone frame)."""
        s = np.linalg.norm(mesh.vertices[:, :2], axis=1)
        sa = self.sin_half_angle
        azimuth = mesh.psi / sa
        return np.stack(
            [s * sa * np.cos(azimuth), s * sa * np.sin(azimuth), s * np.cos(self.half_angle)], axis=1
        )

    def summary(self) -> dict:
        """The cone in the units the CLI and JSON use (degrees and millimetres)."""
        return {
            "roll_deg": float(np.rad2deg(self.roll_rad)),
            "half_angle_deg": float(np.rad2deg(self.half_angle)),
            "rim_diameter_mm": self.rim_diameter * 1e3,
            "depth_mm": self.depth * 1e3,
            "source": "derived from the developable-cone model",
        }


def ideal_cone(roll_rad: float, radius: float = 0.050) -> IdealCone:
    if not 0 < roll_rad < 2 * np.pi:
        raise ValueError(f"roll={np.rad2deg(roll_rad):g} deg: must lie in (0, 360)")
    return IdealCone(float(roll_rad), float(radius))
