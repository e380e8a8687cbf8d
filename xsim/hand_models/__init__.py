"""The SCU-Hand, defined once and free of any simulator, and a rigid spoon of its size.

Geometry (``build_sheet``), material (``Material`` -> ``discretise``), the reference energy of the
paper's eq. (2), roll actuation (links in stages, buckets), the ideal developable cone and the
mount. Backends build their engines from these objects only. The second hand model, a rigid
spoon with the rolled cone's opening and depth on the same mount, is ``spoon.Spoon``.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .actuation import (
    BUCKETS_DEG,
    PRECONE_SLOPE,
    ROLL_MAX_DEG,
    ROLL_MIN_DEG,
    RollSchedule,
    link_pairs,
    precone_positions,
    roll_bucket,
    roll_schedule,
)
from .cone import IdealCone, ideal_cone
from .energy import reference_energy, reference_energy_and_gradient
from .geometry import RESOLUTIONS, RIM_STEPS, SHEET_RADIUS, SHEET_THICKNESS, SheetMesh, build_sheet, dihedral_angles
from .material import Material, SheetParameters, discretise
from .mount import HandMount, flange_to_hand, hand_mount
from .spoon import SPOON_THICKNESS, HandOpening, Spoon, spoon_for

__all__ = [
    "BUCKETS_DEG", "GRAVITY", "PRECONE_SLOPE", "RIM_STEPS", "ROLL_MAX_DEG", "ROLL_MIN_DEG", "RESOLUTIONS",
    "SHEET_RADIUS", "SHEET_THICKNESS",
    "Hand", "HandMount", "IdealCone", "Material", "RollSchedule", "SheetMesh", "SheetParameters",
    "build_sheet", "dihedral_angles", "discretise", "flange_to_hand", "hand_mount", "ideal_cone",
    "link_pairs", "precone_positions", "reference_energy", "reference_energy_and_gradient",
    "roll_bucket", "roll_schedule", "HAND_MODELS", "HandOpening", "Spoon", "SPOON_THICKNESS", "spoon_for",
]

HAND_MODELS = ("sheet", "spoon")  # the soft rolled sheet (the SCU-Hand) and a rigid spoon of its size

GRAVITY = 9.81  # m/s^2 along world -z: the one value every backend and the static model use


@dataclass(frozen=True)
class Hand:
    """One SCU-Hand at one roll: everything a backend needs, derived from mesh and material."""

    mesh: SheetMesh
    material: Material
    roll_rad: float

    @cached_property
    def params(self) -> SheetParameters:
        return discretise(self.mesh, self.material)

    @cached_property
    def schedule(self) -> RollSchedule:
        return roll_schedule(self.mesh, self.roll_rad)

    @cached_property
    def cone(self) -> IdealCone:
        return ideal_cone(self.roll_rad, self.mesh.radius)

    @cached_property
    def mount(self) -> HandMount:
        return hand_mount(self.mesh)

    def start_positions(self, precone_slope: float = PRECONE_SLOPE) -> np.ndarray:
        return precone_positions(self.mesh, precone_slope)
