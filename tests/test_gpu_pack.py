"""benchmarks/gpu_pack.sh and ``gpu_session.sh install``: what a bare GPU machine needs travels in
chunks that each fit one device call beside the working tree, and unpacks to the same bytes."""

from __future__ import annotations

import io
import lzma
import os
import shutil
import subprocess
import tarfile
import zipfile
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
MIB = 1 << 20

pytestmark = pytest.mark.skipif(shutil.which("git") is None or shutil.which("xz") is None,
                                reason="needs git and xz")


def _repo(tmp_path: Path, tree_bytes: int) -> Path:
    """A git work tree with the two scripts and one tracked file of ``tree_bytes``."""
    repo = tmp_path / "repo"
    (repo / "benchmarks").mkdir(parents=True)
    for name in ("gpu_pack.sh", "gpu_session.sh"):
        shutil.copy(ROOT / "benchmarks" / name, repo / "benchmarks" / name)
    (repo / "tracked.bin").write_bytes(b"\0" * tree_bytes)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(git + ["init", "-q"], cwd=repo, check=True)
    subprocess.run(git + ["add", "."], cwd=repo, check=True)
    return repo


def _parts(tmp_path: Path, rng) -> tuple[Path, Path, bytes]:
    """Warp's parts (warp-rest.tar.xz with warp/bin/, warp.so xz-split in two) and a wheel folder."""
    parts = tmp_path / "parts"
    parts.mkdir()
    rest = io.BytesIO()
    with tarfile.open(fileobj=rest, mode="w:xz") as t:
        info = tarfile.TarInfo("warp/bin")
        info.type = tarfile.DIRTYPE
        t.addfile(info)
        data = b"import sys\n"
        info = tarfile.TarInfo("warp/__init__.py")
        info.size = len(data)
        t.addfile(info, io.BytesIO(data))
    (parts / "warp-rest.tar.xz").write_bytes(rest.getvalue())
    so = rng.integers(0, 256, size=int(1.5 * MIB), dtype=np.uint8).tobytes()  # incompressible
    xz = lzma.compress(so)
    (parts / "warpso.aa").write_bytes(xz[: len(xz) // 2])
    (parts / "warpso.ab").write_bytes(xz[len(xz) // 2:])
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    for name in ("tiny-1.0-py3-none-any.whl", "mujoco-9.9-py3-none-any.whl"):
        with zipfile.ZipFile(wheels / name, "w") as z:
            z.writestr(name.split("-")[0] + "/__init__.py", "X = 1\n")
    return parts, wheels, so


def test_chunks_fit_each_call_and_unpack_to_the_same_bytes(tmp_path):
    rng = np.random.default_rng(0)
    repo = _repo(tmp_path, tree_bytes=MIB)
    parts, wheels, so = _parts(tmp_path, rng)
    r = subprocess.run(["bash", "benchmarks/gpu_pack.sh", str(parts), "--wheels", str(wheels),
                        "--out", "calls", "--limit-mib", "2"], cwd=repo, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    calls = sorted((repo / "calls").iterdir(), key=lambda p: int(p.name))
    assert len(calls) >= 2, r.stdout  # 1.5 MiB of payload, under 1 MiB of room per call
    room = 2 * MIB - MIB - 2 * MIB // 32
    for c in calls:
        assert sum(f.stat().st_size for f in c.iterdir()) <= room
    assert "bash benchmarks/gpu_session.sh install" in r.stdout.splitlines()[-1]

    home = tmp_path / "home"
    (home / "gpuw").mkdir(parents=True)
    for c in calls:
        for f in c.iterdir():
            shutil.copy(f, home / "gpuw" / f.name)
    env = dict(os.environ, HOME=str(home), OUT=str(tmp_path / "out"), PATH=os.environ["PATH"])
    r = subprocess.run(["bash", "benchmarks/gpu_session.sh", "install"], cwd=repo, env=env,
                       capture_output=True, text=True)
    site = home / "gpu-site"
    assert (site / "warp" / "bin" / "warp.so").read_bytes() == so
    assert (site / "tiny" / "__init__.py").read_text() == "X = 1\n"
    assert not (site / "mujoco").exists()  # left out by the default --exclude
    assert r.returncode == 1  # the import check fails here: this "warp" is a stand-in


def test_bad_limit_is_one_clear_line(tmp_path):
    repo = _repo(tmp_path, tree_bytes=10)
    r = subprocess.run(["bash", "benchmarks/gpu_pack.sh", str(tmp_path), "--limit-mib", "0.5"],
                       cwd=repo, capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip() == "--limit-mib 0.5: need a whole number of MiB >= 1"


def test_tree_larger_than_the_limit_is_refused(tmp_path):
    rng = np.random.default_rng(1)
    repo = _repo(tmp_path, tree_bytes=2 * MIB)
    parts, wheels, _ = _parts(tmp_path, rng)
    r = subprocess.run(["bash", "benchmarks/gpu_pack.sh", str(parts), "--wheels", str(wheels),
                        "--limit-mib", "2"], cwd=repo, capture_output=True, text=True)
    assert r.returncode == 1
    assert "leaves no room under 2 MiB" in r.stderr
