"""What every ``xsim`` sub-command shares: the one-line user error, the console and the option
checks (roll angle, backend names, device)."""

from __future__ import annotations

import math
import re

from rich.console import Console

from ..backends.base import REGISTRY, installed_backends
from ..hand_models import ROLL_MAX_DEG, ROLL_MIN_DEG

console = Console()
err_console = Console(stderr=True, soft_wrap=True)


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
