"""Claims about ``xsim export``: what it writes is the rolled hand (the engine's model opens at
the rolled state; the sheet files hold the rolled sheet in the hand frame), not the flat disc."""

import copy
import subprocess
import sys

import numpy as np
import pytest

from xsim.backends.base import get_backend
from xsim.metrics import shape_metrics, vertex_strain
from xsim.roll import roll_to_rest
from xsim.scene import parse_scene, roll_scene


def run(*args):
    return subprocess.run([sys.executable, "-m", "xsim", *args], capture_output=True, text=True, timeout=600)


def read_obj(path) -> np.ndarray:
    return np.array([[float(c) for c in line.split()[1:]] for line in path.read_text().splitlines()
                     if line.startswith("v ")])


def read_ply(path) -> tuple[list[str], np.ndarray]:
    lines = path.read_text().splitlines()
    end = lines.index("end_header")
    props = [line.split()[-1] for line in lines[:end] if line.startswith("property double")]
    n = next(int(line.split()[-1]) for line in lines if line.startswith("element vertex"))
    return props, np.array([[float(c) for c in line.split()] for line in lines[end + 1:end + 1 + n]])


# A short, coarse roll (4 stages of 20 ms, 0.2 s settle, 1 ms steps): a few seconds on MuJoCo.
SHORT = parse_scene({"name": "short-roll", "hand": {"roll_deg": 20, "sheet": {"rings": "coarse"}},
                     "stage_s": 0.02, "settle_s": 0.2, "settings": {"mujoco": {"dt": 0.001}}})


def test_mujoco_model_exported_after_a_roll_opens_at_the_rolled_state_with_the_final_links_on():
    mujoco = pytest.importorskip("mujoco")
    sim = get_backend("mujoco").build(SHORT)
    r = roll_to_rest(sim)
    text, suffix = sim.export_model()
    assert suffix == ".xml"
    m = mujoco.MjModel.from_xml_string(text)
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "state"))
    mujoco.mj_forward(m, d)
    # the sim's own positions at its current state (its data copied, so the sim is untouched)
    here = copy.copy(sim.data)
    mujoco.mj_forward(sim.model, here)
    n = sim.hand.mesh.n_vertices
    assert np.abs(d.flexvert_xpos[:n] - here.flexvert_xpos[:n]).max() < 1e-6  # the XML's precision
    on = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_EQUALITY, k) for k in np.flatnonzero(m.eq_active0)}
    final = sim.hand.schedule.steps
    assert on == {"mount_apex"} | {f"roll{final}_{k}" for k in range(len(sim.hand.schedule.final_pairs))}
    loaded = shape_metrics(sim.hand, sim.world_to_hand(d.flexvert_xpos[:n]))
    assert abs(loaded.depth_mm - r.depth_mm) < 0.1 and abs(loaded.half_angle_deg - r.half_angle_deg) < 0.1


def test_exported_sheet_files_hold_the_rolled_cone_in_the_hand_frame(tmp_path):
    """static: the model's own minimum, about 1 s a roll."""
    for name in ("sheet.obj", "sheet.ply"):
        proc = run("export", "--backend", "static", "--roll", "60", str(tmp_path / name))
        assert proc.returncode == 0, proc.stderr
    sim = get_backend("static").build(roll_scene(60))
    r = roll_to_rest(sim)
    x = read_obj(tmp_path / "sheet.obj")
    assert x.shape == (sim.hand.mesh.n_vertices, 3)
    assert np.abs(x - sim.sheet_in_hand_frame()).max() < 1e-8
    m = shape_metrics(sim.hand, x)
    assert abs(m.depth_mm - r.depth_mm) < 1e-3 and m.depth_mm > 20  # a cone, not the flat disc
    assert "hand frame" in (tmp_path / "sheet.obj").read_text().splitlines()[2]
    props, rows = read_ply(tmp_path / "sheet.ply")
    assert props == ["x", "y", "z", "strain"]
    assert np.abs(rows[:, :3] - x).max() < 1e-8
    strain = vertex_strain(sim.hand, sim.sheet_in_hand_frame())
    assert np.abs(rows[:, 3] - strain).max() <= 1e-8 * np.abs(strain).max()  # 9 significant digits
    assert np.abs(strain).max() > 1e-6  # the rolled sheet is strained somewhere


def test_a_backend_without_its_own_model_file_is_told_to_write_the_sheet(tmp_path):
    proc = run("export", "--backend", "static", str(tmp_path / "hand.xml"))
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert "--backend static: cannot write its own model file" in lines[0] and ".obj or .ply" in lines[0]
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_mujoco_export_at_roll_60_opens_and_stays_as_the_validated_cone(tmp_path):
    """Loading hand.xml at its keyframe and stepping 1 s leaves the validate result's cone
    (half-angle within 1 deg); hand.obj's depth is within 1 mm of validate's."""
    mujoco = pytest.importorskip("mujoco")
    from xsim.studies.validate import validate

    proc = run("export", "--backend", "mujoco", "--roll", "60", str(tmp_path / "hand.xml"))
    assert proc.returncode == 0, proc.stderr
    ref = validate(roll_scene(60), ["mujoco"])["backends"]["mujoco"]
    sim = get_backend("mujoco").build(roll_scene(60))  # for the hand model and frame only
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "hand.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    mujoco.mj_step(m, d, nstep=int(round(1.0 / m.opt.timestep)))
    n = sim.hand.mesh.n_vertices
    after = shape_metrics(sim.hand, sim.world_to_hand(d.flexvert_xpos[:n]))
    assert abs(after.half_angle_deg - ref["half_angle_deg"]) < 1.0, (after, ref["half_angle_deg"])
    obj = shape_metrics(sim.hand, read_obj(tmp_path / "hand.obj"))
    assert abs(obj.depth_mm - ref["depth_mm"]) < 1.0
