"""Reference values for the rolled hand's shape, each with its source.

No public measurement of the real SCU-Hand's cone exists, so the shipped file
``validation/reference/deformation.toml`` holds values derived from the developable-cone model,
marked as such, and written by ``python -m xsim.studies.reference`` (so they cannot drift from the
model; a test checks it). A user with measurements of their own hand writes the same format and
passes it with ``xsim validate --reference FILE``:

    [[deformation]]
    roll_deg = 60
    half_angle_deg = 56.4     # any of half_angle_deg, rim_diameter_mm, depth_mm may be given
    rim_diameter_mm = 83.3
    source = "our caliper measurement, 2027-01-10"     # required

    [tolerances]            # optional: overrides xsim.studies.tolerances.Tolerances for the verdict
    half_angle_deg = 0.5
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..hand_models import BUCKETS_DEG, ideal_cone
from ..io import atomic_write_text
from ..scene import SceneError

__all__ = ["ReferenceEntry", "ReferenceSet", "load_reference", "default_reference_path", "derived_reference_toml"]

REPO_ROOT = Path(__file__).resolve().parents[2]  # the checkout: xsim/studies/reference.py
VALIDATION_DIR = REPO_ROOT / "validation"


def default_reference_path() -> Path:
    return VALIDATION_DIR / "reference" / "deformation.toml"


class ReferenceEntry(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    roll_deg: float = Field(ge=0, le=360)
    half_angle_deg: float | None = None
    rim_diameter_mm: float | None = None
    depth_mm: float | None = None
    out_of_round_mm: float | None = None
    source: str = Field(min_length=3)


class ToleranceOverrides(BaseModel):
    """A reference file's own acceptance tolerances (any subset of ``Tolerances``' keys)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    half_angle_deg: float | None = Field(None, gt=0, description="deg")
    rim_diameter_mm: float | None = Field(None, gt=0, description="mm")
    out_of_round_mm: float | None = Field(None, gt=0, description="mm")


class ReferenceSet(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    description: str = ""
    deformation: list[ReferenceEntry]
    tolerances: ToleranceOverrides | None = None

    def at(self, roll_deg: float) -> ReferenceEntry | None:
        for entry in self.deformation:
            if abs(entry.roll_deg - roll_deg) < 1e-6:
                return entry
        return None


def load_reference(path: str | Path | None = None) -> tuple[ReferenceSet, Path]:
    path = Path(path) if path is not None else default_reference_path()
    if not path.is_file():
        raise SceneError(f"reference file '{path}' does not exist")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
        return ReferenceSet.model_validate(data), path
    except tomllib.TOMLDecodeError as err:
        raise SceneError(f"reference file '{path}' is not valid TOML: {err}") from None
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise SceneError(f"reference file '{path}': '{where}': {first['msg']}") from None


def derived_reference_toml(radius: float = 0.050) -> str:
    lines = [
        "# Shape of the rolled SCU-Hand per roll bucket. NOT a measurement: every value here is",
        "# derived from the developable-cone model (xsim.hand_models.cone) for a 100 mm disc.",
        "# Written by `python -m xsim.studies.reference`; replace with measurements of your own hand",
        "# (same format, a source per entry) and pass it with `xsim validate --reference FILE`.",
        'description = "derived from the developable-cone model, R = 50 mm"',
        "",
    ]
    for roll in BUCKETS_DEG:
        c = ideal_cone(np.deg2rad(roll), radius).summary()
        lines += [
            "[[deformation]]",
            f"roll_deg = {roll:g}",
            f"half_angle_deg = {c['half_angle_deg']:.4f}",
            f"rim_diameter_mm = {c['rim_diameter_mm']:.4f}",
            f"depth_mm = {c['depth_mm']:.4f}",
            f'source = "{c["source"]}"',
            "",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(atomic_write_text(default_reference_path(), derived_reference_toml()))


PAPER_FILE = VALIDATION_DIR / "reference" / "scooping_paper.toml"


def paper_reference(path: Path = PAPER_FILE) -> dict:
    """The paper's Table I and Table II as stored in ``validation/reference/scooping_paper.toml``."""
    with open(path, "rb") as fh:
        return tomllib.load(fh)
