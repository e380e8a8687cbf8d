"""Atomic file writes and safe readers (no pickle, no eval of user files)."""

from __future__ import annotations

import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any

__all__ = ["atomic_write_text", "atomic_write_bytes", "dumps_json", "write_json"]


def _file_mode(path: Path) -> int:
    """The mode ``open(path, "w")`` would leave: an existing file's own, else 0666 less the umask."""
    try:
        return stat.S_IMODE(path.stat().st_mode)
    except FileNotFoundError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename.

    The file gets the mode a plain write would give it (the temporary file's own 0600 is not kept).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = _file_mode(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def dumps_json(obj: Any, depth: int = 2) -> str:
    """JSON with the first ``depth`` levels of objects and arrays indented (two spaces) and every
    value below them on one line: a result's keys and each entry of a long list (an optimisation's
    generations, a sweep's rows) stay one per line to read and to diff, at about 60 % of the size
    of indenting everything. ``json.loads`` gives back the same object."""
    if depth <= 0 or not isinstance(obj, (dict, list)) or not obj:
        return json.dumps(obj, separators=(", ", ": "), allow_nan=True)
    pad = "  "
    if isinstance(obj, dict):
        # keys as json.dumps writes them: a non-string key (1, 1.5, True, None) as its JSON text
        items = [f"{json.dumps(k if isinstance(k, str) else json.dumps(k))}: {dumps_json(v, depth - 1)}"
                 for k, v in obj.items()]
        open_, close = "{", "}"
    else:
        items = [dumps_json(v, depth - 1) for v in obj]
        open_, close = "[", "]"
    body = ",\n".join(pad + item.replace("\n", "\n" + pad) for item in items)
    return f"{open_}\n{body}\n{close}"


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` atomically as ``dumps_json`` text (two levels indented)."""
    return atomic_write_text(path, dumps_json(obj) + "\n")
