"""Fidelity levels of the scoop rollout, per backend, as data; and how an optimisation uses them.

Each backend declares its levels (``Backend.FIDELITY_LEVELS``, the shared coarser sheets
``xsim.backends.base.MESH_LEVELS`` and its own step levels) and its default cheap level
(``Backend.DEFAULT_CHEAP_LEVEL``); this module reads them through the registry.

A **level** is a named set of scene updates (dotted keys of ``xsim.scene.Scene``, values in SI
units) applied to every candidate's scoop scene. ``faithful`` is every backend's own defaults
(no update: today's rollout). The cheaper levels coarsen what each backend's
``default_settings()`` and the shared sheet offer:

* the sheet mesh (``hand.sheet.rings`` / ``hand.sheet.rim_steps``; the default sheet has 4 rings
  of 72 rim steps, a vertex every 5 degrees). ``coarse`` (2 rings x 24 rim steps, a vertex every
  15 degrees) is the sheet the test suite scoops on; ``medium`` is 3 x 36 (10 degrees). Roll links
  snap to the coarser mesh's angular grid (the scoop result says by how much);
* the time step (MuJoCo: ``dt``, 1 ms in a scoop, ``xsim.scoop.media.SCOOP_SETTINGS``) or the
  substeps per protocol step (PyBullet, Warp, Newton): on the faithful sheet (``dt2``,
  ``substepsN``) or on the coarse one (``coarse-dt2``, ``coarse-substepsN``).

A key ``settings.<backend>.<name>`` sets that backend's numerical setting (merged into the
scene's ``settings``); any other key is a ``Scene.with_updates`` key.

A level a backend does not define is refused in one line naming the ones it does
(``FidelityError``). ``default_cheap(backend, hand)`` is the level ``xsim optimize --fidelity
cheap|multi`` searches on when ``--cheap-level`` is not given (a hand model measured otherwise
than the sheet has its own, ``Backend.CHEAP_LEVEL_BY_HAND``: MuJoCo's spoon none). MuJoCo: ``coarse-dt2``, the pick of the
30-candidate study on bowl-medium / 10 balls (``xsim fidelity --backend mujoco --n 30``,
``reports/fidelity/mujoco-n30/``): Spearman rho +0.98 against faithful (the noise floor, faithful
at the next pour seed, +0.96), the faithful best among its 3 best, 10.0 s of CPU per rollout
against 64.5 s (6.4x). Warp: none. Its study (``reports/fidelity/warp-n30/``) found no level
whose losses rank like faithful's: its scoops are so sensitive to the pour that faithful at the
next pour seed ranks below rho 0.8 too, and ``coarse`` spills where faithful does not.
``--fidelity multi`` on Warp is refused unless ``--cheap-level`` names a level. PyBullet and
Newton: ``coarse`` (the cheapest mesh the suite already trusts for bookkeeping), until
``xsim fidelity`` has measured them.

**Modes** of an optimisation (``Fidelity``): ``faithful`` (search and report on the faithful
level: the default, unchanged), ``cheap`` (search and report on a cheap level), ``multi``
(search on the cheap level; each generation's best and the run's final top 3 by the cheap loss
are re-evaluated on the faithful level, and the result, its plot and the stop at the loss's floor
use those faithful evaluations; see ``xsim.optimize.cmaes``). A problem's objective at a level is
``xsim.optimize.objectives.objective_at``.

The analytic stand-in (``--objective analytic``, tests) has the same levels: at any level other
than ``faithful`` its optimum moves by ``ANALYTIC_SHIFT`` box widths (a biased approximation)
and it sleeps ``ANALYTIC_COST`` of its delay (a cheaper one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = [
    "FidelityError",
    "FAITHFUL",
    "default_cheap",
    "MODES",
    "Fidelity",
    "levels_of",
    "level_updates",
    "cheap_levels",
    "apply_updates",
    "ANALYTIC_SHIFT",
    "ANALYTIC_COST",
]

FAITHFUL = "faithful"
MODES = ("faithful", "cheap", "multi")

ANALYTIC_SHIFT = 0.08  # unit-box widths the stand-in's optimum moves at a cheap level (every coordinate)
ANALYTIC_COST = 0.25  # fraction of the stand-in's delay a cheap level sleeps


class FidelityError(ValueError):
    """An unknown level or mode (one line for the user)."""


def _backend(backend: str):
    from ..backends.base import BackendUnavailable, get_backend
    from ..scene import SceneError

    try:
        return get_backend(backend)
    except (SceneError, BackendUnavailable) as err:
        raise FidelityError(f"backend {backend}: no fidelity levels here ({err})") from None


def levels_of(backend: str) -> dict[str, dict[str, Any]]:
    """The levels ``backend`` defines (``faithful`` first: its ``Backend.FIDELITY_LEVELS``), or a
    one-line FidelityError."""
    return {FAITHFUL: {}, **_backend(backend).FIDELITY_LEVELS}


def default_cheap(backend: str, hand: str = "sheet") -> str | None:
    """The level ``--fidelity cheap|multi`` searches on when none is named
    (``Backend.DEFAULT_CHEAP_LEVEL``, or the hand's own in ``Backend.CHEAP_LEVEL_BY_HAND``)."""
    cls = _backend(backend)
    return cls.CHEAP_LEVEL_BY_HAND[hand][0] if hand in cls.CHEAP_LEVEL_BY_HAND else cls.DEFAULT_CHEAP_LEVEL


def _no_cheap_reason(backend: str, hand: str) -> str:
    cls = _backend(backend)
    return cls.CHEAP_LEVEL_BY_HAND[hand][1] if hand in cls.CHEAP_LEVEL_BY_HAND else cls.NO_CHEAP_LEVEL


def level_updates(backend: str, level: str) -> dict[str, Any]:
    """The scene updates of ``level`` on ``backend`` (a copy); an undefined level is refused."""
    levels = levels_of(backend)
    if level not in levels:
        raise FidelityError(f"fidelity level {level!r} is not defined for {backend}; allowed: {', '.join(levels)}")
    return dict(levels[level])


def cheap_levels(backend: str) -> list[str]:
    """Every level of ``backend`` but ``faithful``, in definition order."""
    return [n for n in levels_of(backend) if n != FAITHFUL]


def apply_updates(scene, updates: dict[str, Any]):
    """``scene`` with a level's updates: ``settings.<backend>.<key>`` merged into its settings,
    the rest through ``Scene.with_updates`` (validated: a bad value is a one-line SceneError)."""
    if not updates:
        return scene
    settings = {b: dict(kv) for b, kv in scene.settings.items()}
    plain: dict[str, Any] = {}
    for key, value in updates.items():
        head, _, rest = key.partition(".")
        if head == "settings":
            backend, _, name = rest.partition(".")
            if not backend or not name or "." in name:
                raise FidelityError(f"fidelity update {key!r}: expected settings.<backend>.<name>")
            settings.setdefault(backend, {})[name] = value
        else:
            plain[key] = value
    if settings != scene.settings:
        plain["settings"] = settings
    return scene.with_updates(**plain)


@dataclass(frozen=True)
class Fidelity:
    """How an optimisation uses the levels: ``mode`` (one of MODES) and, for ``cheap`` and
    ``multi``, the cheap level (None: the backend's default, ``default_cheap``)."""

    mode: str = "faithful"
    cheap_level: str | None = None
    per_backend: tuple[tuple[str, str], ...] = ()  # (backend, level): a study's backends on their own levels

    def resolved(self, backend: str, hand: str = "sheet") -> "Fidelity":
        """This plan checked against ``backend`` (and the hand model), with the cheap level named
        (faithful: None)."""
        if self.mode not in MODES:
            raise FidelityError(f"--fidelity {self.mode}: allowed {', '.join(MODES)}")
        if self.mode == FAITHFUL:
            if self.cheap_level is not None or self.per_backend:
                named = self.cheap_level or ",".join(f"{b}={lv}" for b, lv in self.per_backend)
                raise FidelityError(f"--cheap-level {named}: only with --fidelity cheap or multi")
            return self
        level = dict(self.per_backend).get(backend, self.cheap_level)
        if level is None:
            level = default_cheap(backend, hand)
            if level is None:
                why = _no_cheap_reason(backend, hand)
                whose = backend if hand == "sheet" else f"{backend} with the {hand}"
                raise FidelityError(f"--fidelity {self.mode}: backend {whose} has no default cheap level"
                                    + (f": {why}" if why else f"; its levels: {', '.join(levels_of(backend))}"))
        level_updates(backend, level)  # refuses an undefined one
        if level == FAITHFUL:
            raise FidelityError(f"--cheap-level faithful: the cheap level must be a cheaper one; allowed: "
                                f"{', '.join(cheap_levels(backend))}")
        return Fidelity(self.mode, level)

    @classmethod
    def parse(cls, mode: str, cheap_level: str | None) -> "Fidelity":
        """From ``--fidelity`` and ``--cheap-level``: a level for every backend (``coarse``) or one
        per backend (``mujoco=coarse-dt2,warp=coarse``; the others take their default)."""
        if not cheap_level or "=" not in cheap_level:
            return cls(mode, cheap_level or None)
        pairs = []
        for item in cheap_level.split(","):
            backend, eq, level = (x.strip() for x in item.partition("="))
            if not eq or not backend or not level:
                raise FidelityError(f"--cheap-level {cheap_level}: expected LEVEL or BACKEND=LEVEL[,BACKEND=LEVEL]")
            pairs.append((backend, level))
        return cls(mode, None, tuple(pairs))

    @property
    def search_level(self) -> str:
        return FAITHFUL if self.mode == FAITHFUL else str(self.cheap_level)

    def manifest(self, backend: str) -> dict:
        """What a run folder records of the plan (the level's updates too, so a resume notices a
        changed definition)."""
        return {"mode": self.mode, "cheap_level": self.cheap_level,
                "cheap_updates": level_updates(backend, self.cheap_level) if self.cheap_level else {}}

