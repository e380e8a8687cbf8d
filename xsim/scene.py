"""What is simulated: hand + roll, particles, the effects the scene calls for, numerical settings.

A scene is plain data, validated on load (pydantic, unknown keys are errors) and serialisable to
TOML and JSON. Units: SI everywhere except where a field name says otherwise (``roll_deg``).

Effects name the physics a scene needs; a backend builds nothing else and refuses (with the
names) the effects it cannot do:

    gravity, sheet_stretch, sheet_bending, sheet_damping, roll_links, sheet_self_collision,
    hand_motion, container_contact, particles, particle_contact, particle_sheet_contact,
    friction, table
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .hand_models import (GRAVITY, PRECONE_SLOPE, RIM_STEPS, ROLL_MAX_DEG, ROLL_MIN_DEG, SHEET_RADIUS, SHEET_THICKNESS,
                          HAND_MODELS, Hand, Material, Spoon, build_sheet, ideal_cone, spoon_for)

_MATERIAL = Material()  # the defaults, defined once in xsim.hand_models.material

__all__ = [
    "EFFECTS",
    "Effects",
    "SheetSpec",
    "MaterialSpec",
    "HandSpec",
    "BallsSpec",
    "TrajectorySpec",
    "Scene",
    "SceneError",
    "load_scene",
    "roll_scene",
    "cup_scene",
]

EFFECTS = (
    "gravity",
    "sheet_stretch",
    "sheet_bending",
    "sheet_damping",
    "roll_links",
    "sheet_self_collision",
    "hand_motion",
    "container_contact",
    "particles",
    "particle_contact",
    "particle_sheet_contact",
    "friction",
    "table",
    "rolling_resistance",
)

# Effects of the soft sheet alone: a rigid hand model (``hand.model = "spoon"``) has none of them.
SHEET_EFFECTS = ("sheet_stretch", "sheet_bending", "sheet_damping", "roll_links", "sheet_self_collision")

CONTACT_EFFECTS = (
    "sheet_self_collision",
    "container_contact",
    "particle_contact",
    "particle_sheet_contact",
    "table",
)


class SceneError(ValueError):
    """A scene that cannot be built as given; the message is one line for the user."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Effects(_Spec):
    """The physics a scene calls for. Defaults: what a roll of the hand under gravity needs."""

    gravity: bool = True
    sheet_stretch: bool = True
    sheet_bending: bool = True
    sheet_damping: bool = True
    roll_links: bool = True
    sheet_self_collision: bool = False
    hand_motion: bool = False
    container_contact: bool = False
    particles: bool = False
    particle_contact: bool = False
    particle_sheet_contact: bool = False
    friction: bool = False
    table: bool = False
    rolling_resistance: bool = False  # the balls' rolling friction (BallsSpec.rolling_resistance)

    def enabled(self) -> tuple[str, ...]:
        return tuple(name for name in EFFECTS if getattr(self, name))

    @property
    def any_contact(self) -> bool:
        return any(getattr(self, name) for name in CONTACT_EFFECTS)


class SheetSpec(_Spec):
    radius: float = Field(SHEET_RADIUS, gt=0, le=0.5, description="m")
    thickness: float = Field(SHEET_THICKNESS, gt=0, le=0.01, description="m")
    rings: int | Literal["coarse", "default", "fine"] = "default"
    rim_steps: int = Field(RIM_STEPS, ge=12, le=720)
    notch_deg: float = Field(0.0, ge=0, lt=180)


class MaterialSpec(_Spec):
    youngs_modulus: float = Field(_MATERIAL.youngs_modulus, gt=0, le=1e12, description="Pa")
    poisson: float = Field(_MATERIAL.poisson, gt=-1, lt=0.5)
    density: float = Field(_MATERIAL.density, gt=0, le=1e5, description="kg/m^3")
    damping_s: float = Field(_MATERIAL.damping_s, ge=0, le=10, description="s, stiffness-proportional")
    mass_damping_per_s: float = Field(_MATERIAL.mass_damping_per_s, ge=0, le=1000, description="1/s, the paper's c per unit mass")


class HandSpec(_Spec):
    roll_deg: float = Field(60.0, ge=ROLL_MIN_DEG, le=ROLL_MAX_DEG)
    sheet: SheetSpec = SheetSpec()
    material: MaterialSpec = MaterialSpec()
    precone_slope: float = Field(PRECONE_SLOPE, ge=0, le=1, description="initial z/s lift, 1:20")
    # World pose of the hand frame: apex position (m) and the direction of the cone axis.
    position: tuple[float, float, float] = (0.0, 0.0, 0.30)
    axis: tuple[float, float, float] = (0.0, 0.0, -1.0)
    grip: bool = Field(False, description="hold ring 1 at its ideal-cone place once rolled")
    # The hand model: the soft rolled sheet, or a rigid spoon with the opening and depth of the
    # sheet's cone at roll_deg, on the same mount (xsim.hand_models.spoon). For the spoon,
    # particle_sheet_contact means the particles against the spoon.
    model: Literal["sheet", "spoon"] = Field("sheet", description=", ".join(HAND_MODELS))


class BallsSpec(_Spec):
    """Rigid balls. The paper gives no sizes: 15 mm and 1.8 g are xsim's stated assumptions."""

    count: int = Field(10, ge=1, le=1000)
    diameter: float = Field(0.015, gt=0, le=0.1, description="m")
    mass: float = Field(1.8e-3, gt=0, le=1.0, description="kg")
    friction: float = Field(0.5, ge=0, le=5)
    rolling_resistance: float = Field(0.0, ge=0, le=1, description=(
        "dimensionless rolling-resistance coefficient mu_r: a rolling ball meets the torque "
        "mu_r * radius * normal force (a stand-in for a non-round grain's shape); needs the "
        "rolling_resistance effect"))
    drop_height: float = Field(0.04, ge=0, le=1, description="m above the cone opening")
    seed: int = 0


class TrajectorySpec(_Spec):
    """A hand path in world coordinates (m) with the end-effector pitch per waypoint (rad)."""

    waypoints: list[tuple[float, float, float]] = Field(min_length=2)
    pitch_rad: list[float]
    speed: float = Field(0.05, gt=0, le=2, description="m/s along the path")
    params: list[float] | None = Field(None, description="(k1, k2, a1, b1, dangle_deg) it came from")

    @model_validator(mode="after")
    def _same_length(self) -> "TrajectorySpec":
        if len(self.pitch_rad) != len(self.waypoints):
            raise ValueError(f"trajectory has {len(self.waypoints)} waypoints but {len(self.pitch_rad)} pitches")
        return self


class Scene(_Spec):
    name: str = "roll"
    hand: HandSpec = HandSpec()
    effects: Effects = Effects()
    balls: BallsSpec | None = None
    container: str | None = Field(None, description="a name from xsim.containers.CONTAINERS, or a user "
                                                    "container's spec (xsim.user_container)")
    trajectory: TrajectorySpec | None = None
    stage_s: float = Field(0.1, gt=0, le=10, description="simulated time per roll stage")
    settle_s: float = Field(0.5, ge=0.2, le=60, description="simulated time after the last stage")
    hold_s: float = Field(0.0, ge=0, le=60, description="time after settling with particles")
    settings: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="numerical settings per backend name, overriding defaults"
    )

    @model_validator(mode="after")
    def _consistent(self) -> "Scene":
        e = self.effects
        if e.particles != (self.balls is not None):
            raise ValueError("effects.particles and a [balls] table must come together")
        for name in ("particle_contact", "particle_sheet_contact"):
            if getattr(e, name) and not e.particles:
                raise ValueError(f"effects.{name} needs effects.particles")
        if e.friction and not e.any_contact:
            raise ValueError("effects.friction needs a contact effect")
        rolling = self.balls.rolling_resistance if self.balls is not None else 0.0
        if e.rolling_resistance and not (e.friction and rolling > 0):
            raise ValueError("effects.rolling_resistance needs effects.friction and balls.rolling_resistance > 0 "
                             f"(got {rolling})")
        if rolling > 0 and not e.rolling_resistance:
            raise ValueError(f"balls.rolling_resistance = {rolling} needs effects.rolling_resistance = true")
        if e.container_contact != (self.container is not None):
            raise ValueError("effects.container_contact and a container must come together")
        if self.container is not None:
            from .containers import get_container

            get_container(self.container)  # a built-in name or a user container's spec, else why not
        if self.hand.model != "sheet":
            sheet_only = [name for name in SHEET_EFFECTS if getattr(e, name)]
            if sheet_only:
                raise ValueError(f"hand.model = {self.hand.model!r} is rigid: it has no sheet effects; turn off "
                                 f"effects.{', effects.'.join(sheet_only)}")
            if self.hand.grip:
                raise ValueError(f"hand.model = {self.hand.model!r} is rigid: hand.grip applies only to the sheet")
        return self

    def container_model(self):
        """The scene's ``xsim.containers.Container`` (None without one)."""
        if self.container is None:
            return None
        from .containers import get_container

        return get_container(self.container)

    def hand_model(self) -> Hand:
        s, m = self.hand.sheet, self.hand.material
        mesh = build_sheet(s.rings, s.radius, s.thickness, s.rim_steps, s.notch_deg)
        material = Material(m.youngs_modulus, m.poisson, m.density, m.damping_s, m.mass_damping_per_s)
        return Hand(mesh, material, float(np.deg2rad(self.hand.roll_deg)))

    def spoon_model(self) -> Spoon:
        """The rigid spoon of this scene's roll: the opening and depth of the sheet's ideal cone."""
        return spoon_for(ideal_cone(float(np.deg2rad(self.hand.roll_deg)), self.hand.sheet.radius))

    def hand_opening(self):
        """The hand's opening (``rim_diameter``, ``depth``, m, hand frame): the sheet's ideal cone
        at the roll, or the spoon (of the same size by construction); what "in the hand" reads."""
        if self.hand.model == "spoon":
            return self.spoon_model()
        return ideal_cone(float(np.deg2rad(self.hand.roll_deg)), self.hand.sheet.radius)

    def friction_coefficient(self) -> float:
        """Coulomb coefficient of the scene's contacts: the balls' where there are balls, else the
        balls' default (the sheet against table or container); 0 without the ``friction`` effect."""
        if not self.effects.friction:
            return 0.0
        return (self.balls or BallsSpec()).friction

    def gravity(self) -> np.ndarray:
        """World gravity acceleration (m/s^2): ``GRAVITY`` along -z, or zero without the effect."""
        return np.array([0.0, 0.0, -GRAVITY if self.effects.gravity else 0.0])

    def hand_rotation(self) -> np.ndarray:
        """3x3 rotation taking hand-frame vectors to world (hand +z onto ``hand.axis``)."""
        z = np.asarray(self.hand.axis, float)
        z = z / np.linalg.norm(z)
        helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
        x = helper - z * (helper @ z)
        x /= np.linalg.norm(x)
        return np.stack([x, np.cross(z, x), z], axis=1)

    def with_updates(self, **changes: Any) -> "Scene":
        """A validated copy with top-level or dotted keys changed (``"hand.roll_deg": 80``)."""
        data = self.model_dump()
        for key, value in changes.items():
            node = data
            *parents, leaf = key.split(".")
            for p in parents:
                node = node[p]
            node[leaf] = value
        return parse_scene(data)

    def to_toml(self) -> str:
        return _to_toml(self.model_dump(exclude_none=True))


def _fmt_error(err: ValidationError) -> str:
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"]) or "scene"
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        return f"unknown key '{where}' in scene"
    value = first.get("input")
    shown = "" if isinstance(value, dict) else f" (got {value!r})"
    return f"scene key '{where}': {msg}{shown}"


def parse_scene(data: dict) -> Scene:
    try:
        return Scene.model_validate(data)
    except ValidationError as err:
        raise SceneError(_fmt_error(err)) from None


def load_scene(path: str | Path) -> Scene:
    """Read a scene from TOML or JSON (by suffix). Errors are one-line ``SceneError``s."""
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"scene file '{path}' does not exist")
    text = path.read_text(encoding="utf-8")
    if not text.strip():
        raise SceneError(f"scene file '{path}' is empty; a scene names at least one key, e.g. "
                         "[hand] roll_deg = 60 (the roll scene itself needs no file)")
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise SceneError(f"scene file '{path}': suffix must be .toml or .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise SceneError(f"scene file '{path}' is not valid {path.suffix[1:]}: {err}") from None
    if not isinstance(data, dict):
        raise SceneError(f"scene file '{path}': expected a table of keys, got {type(data).__name__}")
    if not data:
        raise SceneError(f"scene file '{path}' holds no keys (only comments); a scene names at least one, "
                         "e.g. [hand] roll_deg = 60")
    from .user_container import scene_container

    try:
        data = scene_container(data, path.parent)  # container = "PATH" of a mesh file, with container_units
    except ValueError as err:
        raise SceneError(f"scene file '{path}': {err}") from None
    return parse_scene(data)


def roll_scene(roll_deg: float = 60.0, gravity: bool = True, grip: bool = True) -> Scene:
    """The roll validation: only what a roll needs (sheet, links, gravity), no contacts.

    The hand hangs with its apex up (cone axis pointing down). ``grip`` (the default) holds it as
    the real hand holds it: the supporting frame (ring 1) and the roller pair pinching the overlap
    seam keep those vertices on their ideal-cone places, so the cone's orientation is the
    mount's and the free sheet between seam and rim takes its own shape. ``grip=False`` holds
    the apex alone (diagnosis): the cone then hangs like a pendulum at the tilt its overlap's
    extra mass gives it, and its whole shape is the sheet's own, which is what tells the engines'
    elasticity apart most sharply.
    """
    hand = {"roll_deg": roll_deg, "grip": bool(grip)}
    return parse_scene({"name": "roll", "hand": hand, "effects": {"gravity": gravity}})


def cup_scene(roll_deg: float = 60.0, count: int = 10) -> Scene:
    """The cup test: the cone apex down, gripped by the mount, balls released 5 mm above the rim."""
    return parse_scene(
        {
            "name": "cup",
            "hand": {"roll_deg": roll_deg, "axis": (0.0, 0.0, 1.0), "position": (0, 0, 0.1), "grip": True},
            "effects": {"particles": True, "particle_contact": True, "particle_sheet_contact": True,
                        "friction": True},
            "balls": {"count": count, "drop_height": 0.005},
            "hold_s": 2.0,
        }
    )


def _to_toml(data: dict, prefix: str = "") -> str:
    simple, tables = [], []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            simple.append(f"{key} = {_toml_value(value)}")
    out = []
    if simple:
        if prefix:
            out.append(f"[{prefix}]")
        out += simple
        out.append("")
    for key, value in tables:
        out.append(_to_toml(value, f"{prefix}.{key}" if prefix else key))
    return "\n".join(out)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")
