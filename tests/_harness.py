"""Helpers for the tests that run the ``xsim`` command line in a subprocess: one run to its end
(``xsim``), or one killed with SIGKILL part-way (``kill_9_when``, ``kill_9_mid_optimize``)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

# The console script's way in (``xsim.cli:main``); ``python -m xsim.cli`` would load xsim.cli twice.
XSIM = [sys.executable, "-c", "from xsim.cli import main; main()"]


def xsim(*args, **kw):
    return subprocess.run([*XSIM, *args], capture_output=True, text=True, timeout=240, **kw)


def checkpoint_generation(folder: Path) -> int:
    """The generation an optimize run in ``folder`` has checkpointed; -1 before its first."""
    try:
        return json.loads((folder / "checkpoint.json").read_text())["generation"]
    except (OSError, ValueError, KeyError):
        return -1


def kill_9_when(args: Sequence[str], out: Path, progress: Callable[[], int], at: int, timeout_s: float = 120) -> int:
    """Start ``xsim *args --out out`` and kill -9 it once ``progress()`` reaches ``at`` (or after
    ``timeout_s``, or when it has ended by itself); returns ``progress()`` just before the kill."""
    proc = subprocess.Popen([*XSIM, *args, "--out", str(out)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + timeout_s
    while progress() < at and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    seen = progress()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    return seen


def kill_9_mid_optimize(args: Sequence[str], out: Path, generation: int = 2) -> int:
    """``kill_9_when`` for an optimize run, once it has checkpointed ``generation``; checks that it
    was killed mid-way and lost nothing it had committed. Returns the generation seen at the kill."""
    seen = kill_9_when(args, out, lambda: checkpoint_generation(out), generation)
    assert seen >= generation and not (out / "result.json").exists(), "the run must be killed mid-way"
    assert checkpoint_generation(out) >= seen, "nothing committed is lost; at most the generation in flight"
    return seen
