"""Claims about xsim's file writer: atomic, files get the mode a plain write would give, and the
JSON it writes reads back as the same object."""

import json
import os
import stat

import pytest
from hypothesis import given
from hypothesis import strategies as st

from xsim.io import atomic_write_text, dumps_json, write_json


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


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=5),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=4), children, max_size=4),
    max_leaves=20)
keys = st.text(max_size=4) | st.integers() | st.booleans() | st.none()


@given(json_values)
def test_the_written_json_reads_back_as_the_same_object(obj):
    assert json.loads(dumps_json(obj)) == obj


@given(st.dictionaries(keys, json_values, max_size=4))
def test_non_string_keys_are_written_as_json_dumps_writes_them(obj):
    assert json.loads(dumps_json(obj)) == json.loads(json.dumps(obj))


def test_two_levels_are_indented_and_each_entry_of_a_list_below_the_top_is_one_line(tmp_path):
    history = [{"generation": g, "evaluations": [{"loss": -0.1 * g, "detail": {"cpu_s": 1.0}}]} for g in range(3)]
    text = write_json(tmp_path / "r.json", {"best": {"loss": -0.2}, "history": history}).read_text()
    lines = text.splitlines()
    assert lines[0] == "{" and lines[1] == '  "best": {' and lines[2] == '    "loss": -0.2'
    entries = [line for line in lines if line.lstrip().startswith('{"generation"')]
    assert len(entries) == 3 and all(json.loads(line.strip().rstrip(",")) in history for line in entries)


def test_a_state_file_gives_back_the_same_nest_of_arrays_and_plain_values_without_pickle(tmp_path):
    import numpy as np

    from xsim.io import read_state, write_state

    state = {"backend": "warp", "engine": {"x": np.arange(12.0).reshape(4, 3), "stage": np.array([1, 2], np.int64)},
             "grip_local": {0: np.ones((2, 3)), 3: np.zeros((1, 3))}, "steps_taken": 7, "failure": None,
             "ramps": [{"index": np.array([5, 6]), "total": 20, "done": 3}], "stable": True, "r": np.float64(0.25)}
    path = write_state(tmp_path / "s.npz", state)
    back = read_state(path)
    assert back["grip_local"].keys() == {0, 3}  # int keys stay ints
    assert np.array_equal(back["engine"]["x"], state["engine"]["x"]) and back["engine"]["x"].dtype == np.float64
    assert back["engine"]["stage"].dtype == np.int64 and back["ramps"][0]["total"] == 20
    assert back["failure"] is None and back["stable"] is True and back["r"] == 0.25 and back["steps_taken"] == 7
    with np.load(path, allow_pickle=False) as data:  # nothing in it needs pickle to read
        assert set(data.files) >= {"__skeleton__"}
    with pytest.raises(TypeError, match="cannot store a object"):
        write_state(tmp_path / "bad.npz", {"x": object()})
