"""Claims about the command line: bad input is one line and exit code 2; export opens in MuJoCo."""

import subprocess
import sys

import pytest


def run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "xsim", *args], capture_output=True, text=True, timeout=300, **kw)


@pytest.mark.parametrize(
    "args, message",
    [
        (["validate", "--roll", "130"], "--roll 130: allowed 20 to 120 degrees"),
        (["validate", "--roll", "abc"], "--roll abc: not a number"),
        (["validate", "--backend", "nosuch"], "--backend nosuch: unknown; registered: mujoco"),
        (["validate", "--rol", "60"], "No such option: --rol"),
        (["export", "x.xml", "--backend", "nosuch"], "--backend nosuch: unknown"),
        (["validate", "--backend", "warp", "--device", "gpu"], "--device gpu: allowed cpu, cuda or cuda:N"),
        (["validate", "--backend", "mujoco", "--device", "cuda"], "none of the chosen backends (mujoco) has a device"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, message):
    proc = run(*args)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_scene_file_with_unknown_key_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[hand]\nroll_deg = 60\n\n[effects]\nmagnetism = true\n")
    proc = run("validate", "--scene", str(bad))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == "xsim: error: unknown key 'effects.magnetism' in scene"


def test_backends_lists_mujoco_with_its_capabilities():
    proc = run("backends")
    assert proc.returncode == 0
    assert "mujoco: 4." in proc.stdout and "particle_sheet_contact" in proc.stdout


def test_export_writes_a_model_that_mujoco_loads(tmp_path):
    mujoco = pytest.importorskip("mujoco")
    proc = run("export", "--backend", "mujoco", "--roll", "60", str(tmp_path / "hand.xml"))
    assert proc.returncode == 0, proc.stderr
    model = mujoco.MjModel.from_xml_path(str(tmp_path / "hand.xml"))
    assert model.nflex == 1 and model.flex_vertnum[0] == 293
    assert (tmp_path / "hand.obj").read_text().count("\nv ") == 293
