"""What engines print from C when they load, kept off the terminal.

PyBullet prints its build-time banner and Warp a missing CUDA driver straight to the process'
file descriptors 1 and 2, past Python's ``sys.stdout``: on a terminal the text lands on the live
progress line. ``captured(source, drop)`` runs a block with descriptors 1 and 2 pointed at a
temporary file. Afterwards each captured line that matches a ``drop`` pattern (a banner that means
nothing to a user) is logged at debug level and discarded; every other line is logged at info
level and kept in ``messages()``, which result documents carry.

Use it where an engine loads, not around stepping, and not while another thread draws on the
terminal: that thread's writes would be captured too.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Sequence

__all__ = ["captured", "messages"]

_log = logging.getLogger("xsim.engines")
_kept: dict[str, list[str]] = {}


def _flush_c_stdio() -> None:
    """Flush C's stdio buffers (a ``printf`` to a pipe waits there until exit otherwise)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError, TypeError):  # no C library to call here (Windows): nothing buffered to flush
        pass


def _flush_python() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (AttributeError, OSError, ValueError):
            pass


@contextlib.contextmanager
def captured(source: str, drop: Sequence[str] = ()) -> Iterator[None]:
    """Run the block with file descriptors 1 and 2 captured; keep what ``source`` printed,
    less the lines matching a regular expression in ``drop``."""
    _flush_python()
    _flush_c_stdio()
    try:
        saved = {fd: os.dup(fd) for fd in (1, 2)}
    except OSError:  # no such descriptors (an embedded interpreter): nothing to capture
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        for fd in saved:
            os.dup2(tmp.fileno(), fd)
        try:
            yield
        finally:
            _flush_python()
            _flush_c_stdio()
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)
            tmp.seek(0)
            _record(source, tmp.read().decode(errors="replace"), drop)


def _record(source: str, text: str, drop: Sequence[str]) -> None:
    for line in (ln.rstrip() for ln in text.splitlines()):
        if not line.strip():
            continue
        if any(re.search(p, line) for p in drop):
            _log.debug("%s: %s", source, line)
        else:
            _log.info("%s: %s", source, line)
            _kept.setdefault(source, []).append(line)


def messages() -> dict[str, list[str]]:
    """What each engine printed while it loaded in this process, less its dropped banners."""
    return {k: list(v) for k, v in _kept.items()}
