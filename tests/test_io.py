"""Claims about xsim's file writer: atomic, and files get the mode a plain write would give."""

import os
import stat

import pytest

from xsim.io import atomic_write_text, write_json


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def umask():
    old = os.umask(0o022)
    try:
        yield lambda m: os.umask(m)
    finally:
        os.umask(old)


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o002])
def test_a_new_file_gets_the_umasks_mode_not_the_temporary_files_0600(tmp_path, umask, mask):
    umask(mask)
    path = write_json(tmp_path / "out.json", {"a": 1})
    assert _mode(path) == 0o666 & ~mask


def test_an_existing_file_keeps_its_own_mode_when_rewritten(tmp_path, umask):
    path = tmp_path / "out.txt"
    path.write_text("old")
    os.chmod(path, 0o640)
    umask(0o000)
    atomic_write_text(path, "new")
    assert path.read_text() == "new" and _mode(path) == 0o640


def test_no_temporary_file_is_left_beside_the_output(tmp_path):
    atomic_write_text(tmp_path / "a.txt", "x")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
