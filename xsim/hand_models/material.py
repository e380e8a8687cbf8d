"""Sheet material and its discrete mass-spring-bending parameters.

Defaults are handbook values for homopolymer polypropylene (E 1.4-1.5 GPa, nu 0.4,
rho 900-910 kg/m^3); the SCU-Hand's own sheet has not been measured.

Discrete formulas (stated here once; every backend maps these numbers onto its engine):

* Stretch, per edge ij (Van Gelder 1998, "Approximate simulation of elastic membranes by
  triangulated spring meshes", rescaled for Poisson's ratio):
      k_s,ij = 2 / (3 (1 - nu)) * E t * sum_{T incident to ij} A_T / l_ij^2   [N/m]
  For nu = 1/3 this is Van Gelder's formula; the factor makes the spring energy of a uniform
  equibiaxial stretch equal the plane-stress value E t eps^2 A / (1 - nu) for any nu.
* Bending, per interior edge (hinge) e with triangles T1, T2, the hinge form of Grinspun et al.
  2003 ("Discrete shells"):
      k_b,e = C D l_e^2 / (A_T1 + A_T2),   D = E t^3 / (12 (1 - nu^2))   [N m],   C = 1.
  Discrete shells uses C = 3, which is calibrated for isotropic (spherical) curvature on
  equilateral triangles. The rolled hand is a cone: single curvature across the radial edges of
  this ring mesh, where C = 3 gave 3.1 times the plate-theory energy 1/2 D integral(kappa^2) dA
  (measured on the ideal cone at roll 60, 4 rings; 3.04 at 20 rings). With C = 1 the discrete
  energy of the ideal cone is within 5 % of plate theory (tests/test_hand_model.py).
* Mass, per vertex: rho t sum_{T incident to i} A_T / 3 (lumped by area).
* Damping: Rayleigh, stiffness-proportional, ``damping_s`` seconds (force -damping_s K v), the
  convention MuJoCo's elasticity uses; and ``mass_damping_per_s``, the paper's -c x_dot per unit
  mass (its c "suppresses spurious oscillations"). The default c = 4 /s is the linearised air
  drag on the sheet: 1/2 rho_air C_d A v^2 = c m v with rho_air 1.2 kg/m^3, C_d ~ 1.2 (a flat
  plate broadside), A = 7.85e-3 m^2, m = 1.42 g at v ~ 1 m/s gives c ~ 4 /s (and a terminal
  speed g / c ~ 2.5 m/s, near the 1.6 m/s of the quadratic law). A 1.4 g sheet feels air.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import SheetMesh, dihedral_angles

__all__ = ["Material", "SheetParameters", "discretise", "BENDING_CONSTANT"]

BENDING_CONSTANT = 1.0  # C in the hinge formula above


@dataclass(frozen=True)
class Material:
    """Isotropic thin-sheet material (SI units)."""

    youngs_modulus: float = 1.5e9  # Pa, homopolymer PP (handbook 1.4-1.5 GPa)
    poisson: float = 0.4  # handbook
    density: float = 905.0  # kg/m^3, handbook 900-910
    damping_s: float = 0.002  # s, stiffness-proportional Rayleigh damping
    mass_damping_per_s: float = 4.0  # 1/s, the paper's c per unit mass: air drag, see below

    def __post_init__(self) -> None:
        if not self.youngs_modulus > 0:
            raise ValueError(f"youngs_modulus={self.youngs_modulus}: must be > 0 Pa")
        if not -1 < self.poisson < 0.5:
            raise ValueError(f"poisson={self.poisson}: allowed -1 < nu < 0.5")
        if not self.density > 0:
            raise ValueError(f"density={self.density}: must be > 0 kg/m^3")
        if self.damping_s < 0 or self.mass_damping_per_s < 0:
            raise ValueError("damping must be >= 0")

    def bending_rigidity(self, thickness: float) -> float:
        """Plate bending rigidity D = E t^3 / (12 (1 - nu^2)) in N m."""
        return self.youngs_modulus * thickness**3 / (12 * (1 - self.poisson**2))

    def surface_density(self, thickness: float) -> float:
        return self.density * thickness


@dataclass(frozen=True)
class SheetParameters:
    """Per-element constants of the abstract sheet: what every backend is built from."""

    edges: np.ndarray  # (E, 2)
    rest_length: np.ndarray  # (E,)
    k_stretch: np.ndarray  # (E,) N/m
    hinges: np.ndarray  # (H, 4) p, q, a, b
    rest_angle: np.ndarray  # (H,) rad (0: flat rest sheet)
    k_bend: np.ndarray  # (H,) N m
    mass: np.ndarray  # (N,) kg
    damping_s: float
    mass_damping_per_s: float

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())


def discretise(mesh: SheetMesh, material: Material) -> SheetParameters:
    """Derive k_s, k_b and lumped masses from the material (formulas in the module docstring)."""
    x = mesh.vertices
    t = mesh.thickness
    E, nu = material.youngs_modulus, material.poisson
    areas = mesh.face_areas

    edges = mesh.edges
    rest = np.linalg.norm(x[edges[:, 1]] - x[edges[:, 0]], axis=1)
    # Area incident to each edge: scatter face areas onto the edges of each face.
    tm = mesh.trimesh
    edge_area = np.zeros(len(edges))
    np.add.at(edge_area, np.asarray(tm.edges_unique_inverse), np.repeat(areas, 3))
    k_s = 2.0 / (3.0 * (1.0 - nu)) * E * t * edge_area / rest**2

    hinges = mesh.hinges
    D = material.bending_rigidity(t)
    face_pairs = np.asarray(tm.face_adjacency)
    hinge_len = np.linalg.norm(x[hinges[:, 1]] - x[hinges[:, 0]], axis=1)
    k_b = BENDING_CONSTANT * D * hinge_len**2 / areas[face_pairs].sum(axis=1)

    mass = np.zeros(len(x))
    np.add.at(mass, mesh.faces.ravel(), np.repeat(areas / 3.0, 3))
    mass *= material.surface_density(t)

    return SheetParameters(
        edges=edges,
        rest_length=rest,
        k_stretch=k_s,
        hinges=hinges,
        rest_angle=dihedral_angles(x, hinges),
        k_bend=k_b,
        mass=mass,
        damping_s=material.damping_s,
        mass_damping_per_s=material.mass_damping_per_s,
    )
