"""The acceptance tolerances for a rolled cone, stated once (``xsim validate``'s verdict,
``xsim select``, the report), and what counts as a collapsed sheet.

A reference file may override any of them in a ``[tolerances]`` table (same key names).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

__all__ = ["Tolerances", "COLLAPSED_FRACTION", "LABELS"]

# A sheet whose half-angle or depth is below this fraction of the developable cone's has lost
# most of its shape: it is collapsed, whatever its drift says.
COLLAPSED_FRACTION = 0.5

LABELS = {"half_angle_deg": "half-angle", "rim_diameter_mm": "rim", "out_of_round_mm": "out-of-round"}


@dataclass(frozen=True)
class Tolerances:
    """Largest accepted error of a rolled cone: half-angle (deg), rim diameter (mm), out-of-round (mm)."""

    half_angle_deg: float = 1.0
    rim_diameter_mm: float = 2.0
    out_of_round_mm: float = 2.0

    def with_overrides(self, overrides: dict | None) -> "Tolerances":
        return replace(self, **{k: v for k, v in (overrides or {}).items() if v is not None})

    def as_dict(self) -> dict:
        return asdict(self)
