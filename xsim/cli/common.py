"""What every ``xsim`` sub-command shares: the one-line user error, the console and the option
checks (roll angle, backend names, device, output paths)."""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

from rich.console import Console

from ..backends.base import REGISTRY, installed_backends
from ..hand_models import RIM_STEPS, ROLL_MAX_DEG, ROLL_MIN_DEG

console = Console()
err_console = Console(stderr=True, soft_wrap=True)


ROLL_HELP = (f"roll angle in degrees: any angle from {ROLL_MIN_DEG:g} to {ROLL_MAX_DEG:g}; links snap to the "
             f"{360 / RIM_STEPS:g}-degree grid of the default mesh, and the result says by how much")


class UserError(Exception):
    """Bad input: printed as one line, exit code 2."""


def _roll(text: str | float) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"--roll {text}: not a number; allowed {ROLL_MIN_DEG:g} to {ROLL_MAX_DEG:g} degrees") from None
    if not (math.isfinite(value) and ROLL_MIN_DEG <= value <= ROLL_MAX_DEG):
        raise UserError(f"--roll {value:g}: allowed {ROLL_MIN_DEG:g} to {ROLL_MAX_DEG:g} degrees")
    return value


def _backends(names: list[str] | None) -> list[str]:
    if not names:
        found = installed_backends()
        if not found:
            raise UserError("no backend is installed; registered: " + ", ".join(REGISTRY))
        return found
    for n in names:
        if n not in REGISTRY:
            raise UserError(f"--backend {n}: unknown; registered: {', '.join(REGISTRY)}")
    return list(dict.fromkeys(names))


def _fmt(v, spec=".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan"
    return format(v, spec)


def check_device(device: str) -> str:
    """``device`` if it names a compute device (cpu, cuda, cuda:N), else a one-line user error."""
    if not re.fullmatch(r"cpu|cuda(:\d+)?", device):
        raise UserError(f"--device {device}: allowed cpu, cuda or cuda:N")
    return device


def _creatable(path: Path, what: str) -> None:
    """``path`` (not there yet) can be made: its first existing ancestor is a writable folder."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise UserError(f"{what}: cannot create it: '{parent}' is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise UserError(f"{what}: cannot create it: folder '{parent}' is not writable")


def check_output_file(path: Path, option: str) -> Path:
    """``path`` if a file can be written there, else a one-line user error. Call it before any
    simulation starts, so that a bad path costs nothing."""
    what = f"{option} {path}" if option else str(path)
    if path.is_dir():
        raise UserError(f"{what}: is a folder; give a file name, e.g. {path / 'result.json'}")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise UserError(f"{what}: the file exists and is not writable")
        if not os.access(path.parent, os.W_OK | os.X_OK):
            raise UserError(f"{what}: folder '{path.parent}' is not writable")
        return path
    _creatable(path, what)
    return path


def check_output_dir(path: Path, option: str) -> Path:
    """``path`` if it is, or can be made, a writable folder, else a one-line user error."""
    what = f"{option} {path}"
    if path.exists():
        if not path.is_dir():
            raise UserError(f"{what}: is a file; give a folder")
        if not os.access(path, os.W_OK | os.X_OK):
            raise UserError(f"{what}: folder is not writable")
        return path
    _creatable(path, what)
    return path
