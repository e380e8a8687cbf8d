"""Claims about ``xsim validate``'s verdict: a collapsed sheet is 'collapsed' however still it
hangs, tolerances come from one place (or the reference file), and --check fails CI on every
verdict but 'ok' and 'not settled'."""

import pytest

from xsim.scene import roll_scene
from xsim.studies.tolerances import Tolerances
from xsim.studies.validate import verdict

IDEAL = roll_scene(60).hand_model().cone.summary()  # half-angle 56.44 deg, depth 27.6 mm
CONE = {"against": "the developable cone", "half_angle_deg": IDEAL["half_angle_deg"],
        "rim_diameter_mm": IDEAL["rim_diameter_mm"], "out_of_round_mm": 0.0}


def row(**change) -> dict:
    r = {"stable": True, "settled": True, "failure": None, "half_angle_deg": IDEAL["half_angle_deg"],
         "depth_mm": IDEAL["depth_mm"], "rim_diameter_mm": IDEAL["rim_diameter_mm"], "out_of_round_mm": 1.0,
         "half_angle_drift_deg_per_s": 0.0, "axis_turn_deg_per_s": 0.0}
    return {**r, **change}


@pytest.mark.parametrize("change, kind, text, fails", [
    ({}, "ok", "ok", False),
    # PyBullet under gravity at roll 60 (README): narrow and deep, and its row said settled
    ({"half_angle_deg": 18.3, "rim_diameter_mm": 30.3, "depth_mm": 45.0}, "collapsed", "collapsed", True),
    ({"half_angle_deg": 85.0, "depth_mm": 4.0}, "collapsed", "collapsed", True),  # flattened back to a disc
    ({"half_angle_deg": IDEAL["half_angle_deg"] + 1.5}, "outside tolerance", "outside tolerance: half-angle", True),
    ({"rim_diameter_mm": IDEAL["rim_diameter_mm"] - 2.5, "out_of_round_mm": 2.1}, "outside tolerance",
     "outside tolerance: rim, out-of-round", True),
    ({"settled": False, "axis_turn_deg_per_s": 30.0}, "not settled", "not settled", False),
    ({"stable": False, "failure": "non-finite positions in stage 3"}, "unstable", "unstable", True),
    ({"refused": "backend 'warp': no CUDA device"}, "refused", "refused", True),
])
def test_verdict_names_what_went_wrong_and_whether_check_fails(change, kind, text, fails):
    v = verdict(row(**change), IDEAL, CONE, Tolerances())
    assert (v["kind"], v["text"], v["fails_check"]) == (kind, text, fails), v
    assert bool(v["why"]) == (kind != "ok")


def test_a_collapsed_sheet_is_collapsed_even_within_a_wide_tolerance():
    wide = Tolerances(half_angle_deg=90, rim_diameter_mm=100, out_of_round_mm=100)
    v = verdict(row(half_angle_deg=18.3, depth_mm=45.0), IDEAL, CONE, wide)
    assert v["kind"] == "collapsed" and "below 0.5 of the developable cone's 56.4" in v["why"][0]


def test_a_tolerance_exactly_met_passes_and_one_just_missed_fails():
    tol = Tolerances(half_angle_deg=0.5)
    at = verdict(row(half_angle_deg=IDEAL["half_angle_deg"] + 0.5), IDEAL, CONE, tol)
    past = verdict(row(half_angle_deg=IDEAL["half_angle_deg"] + 0.5001), IDEAL, CONE, tol)
    assert at["kind"] == "ok" and past["kind"] == "outside tolerance"


@pytest.fixture
def measured(tmp_path):
    """A reference at roll 60 that the model's minimum (56.20 deg) misses by about 0.2 deg."""
    def write(tolerances: str = "") -> str:
        path = tmp_path / "measured.toml"
        path.write_text('[[deformation]]\nroll_deg = 60\nhalf_angle_deg = 56.0\nsource = "our protractor"\n'
                        + tolerances)
        return str(path)
    return write


def test_the_reference_files_tolerances_replace_the_defaults(measured):
    from xsim.studies.validate import validate

    loose = validate(roll_scene(60), ["static"], measured())
    tight = validate(roll_scene(60), ["static"], measured("[tolerances]\nhalf_angle_deg = 0.05\n"))
    assert loose["tolerances"]["from"] == "xsim's defaults" and loose["tolerances"]["half_angle_deg"] == 1.0
    assert tight["tolerances"] == {**Tolerances().as_dict(), "half_angle_deg": 0.05, "from": "the reference file"}
    err = tight["backends"]["static"]["half_angle_deg"] - 56.0
    assert 0.05 < abs(err) < 1.0  # the premise: inside the default, outside the file's
    assert loose["backends"]["static"]["verdict"]["kind"] == "ok" and loose["check_passed"]
    v = tight["backends"]["static"]["verdict"]
    assert v["kind"] == "outside tolerance" and v["against"] == "the reference" and not tight["check_passed"]


def test_check_exits_1_when_a_backend_is_outside_tolerance_and_0_when_none_is(measured, capsys):
    from xsim.cli.main import main

    main(["validate", "--backend", "static", "--reference", measured(), "--check"])  # returns: exit 0
    with pytest.raises(SystemExit) as done:
        main(["validate", "--backend", "static", "--reference", measured("[tolerances]\nhalf_angle_deg = 0.05\n"),
              "--check"])
    assert done.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["xsim: check failed: static (outside tolerance: half-angle)"]


def test_a_bad_tolerance_in_the_reference_file_is_one_line(measured, capsys):
    from xsim.cli.main import main

    with pytest.raises(SystemExit) as done:
        main(["validate", "--backend", "static", "--reference", measured("[tolerances]\nhalf_angle_deg = -1\n")])
    assert done.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tolerances.half_angle_deg" in err[0], err


def _four_backend_doc() -> dict:
    """A real static row and three rows made from it as MuJoCo, PyBullet and a refused Warp
    print them at roll 60 (README), verdicts judged as validate judges them."""
    import copy

    from xsim.studies.validate import _targets, validate

    doc = validate(roll_scene(60), ["static"])
    model = doc["backends"]["static"]
    mujoco = {**copy.deepcopy(model), "backend": "mujoco", "axis_tilt_deg": 50.0, "wall_s": 130.9, "settled": False,
              "axis_turn_deg_per_s": 164.1, "half_angle_drift_deg_per_s": 0.62, "deviations": []}
    pybullet = {**copy.deepcopy(model), "backend": "pybullet", "half_angle_deg": 18.27, "rim_diameter_mm": 30.33,
                "out_of_round_mm": 21.35, "depth_mm": 45.0, "wall_s": 38.7, "deviations": []}
    doc["backends"].update(mujoco=mujoco, pybullet=pybullet,
                           warp={"refused": "backend 'warp': device cuda: no CUDA device here", "stable": False})
    vs_model, vs_rest = _targets(doc["ideal"], None, model)
    for r in doc["backends"].values():
        r["verdict"] = verdict(r, doc["ideal"], vs_rest if r is model else vs_model, Tolerances())
    doc["pairwise"] = [{"a": a, "b": b, "half_angle_diff_deg": 37.93, "rim_diameter_diff_mm": 52.93,
                        "chamfer_mm": 16.3, "chamfer_aligned_mm": 17.52}
                       for a, b in (("static", "mujoco"), ("mujoco", "pybullet"))]
    doc["check_passed"] = not any(r["verdict"]["fails_check"] for r in doc["backends"].values())
    return doc


def _render(doc: dict, width: int, wide: bool = False) -> str:
    import io

    from rich.console import Console

    from xsim.cli.main import print_validate

    out = Console(width=width, file=io.StringIO())
    print_validate(doc, wide, out)
    return out.file.getvalue()


def test_the_default_report_fits_80_columns_without_cutting_a_value_or_header():
    doc = _four_backend_doc()
    text = _render(doc, 80)
    lines = text.splitlines()
    assert max(map(len, lines)) <= 80 and "…" not in text
    head = next(line for line in lines if "backend" in line and "verdict" in line)
    assert head.split() == ["backend", "verdict", "half-angle", "rim", "round", "err", "tilt", "wall"]
    assert "half-angle, tilt (cone axis from the hand axis), err" in " ".join(text.split())  # the unit: deg
    rows = {}
    for line in lines:  # the table's row is each name's first line
        if line.split() and line.split()[0] in doc["backends"]:
            rows.setdefault(line.split()[0], line)
    assert "collapsed" in rows["pybullet"] and "not settled" in rows["mujoco"] and "refused" in rows["warp"]
    assert "ok" in rows["static"].split()
    assert not doc["check_passed"]


def test_a_wide_terminal_gets_every_column_and_a_narrow_one_with_wide_still_does():
    doc = _four_backend_doc()
    assert "depth mm" in _render(doc, 300) and "depth mm" not in _render(doc, 80)
    assert "depth mm" in _render(doc, 80, wide=True)


def test_check_fails_when_the_asked_device_is_refused():
    """--device cuda where there is none: the row says refused and --check exits 1."""
    import subprocess
    import sys

    from xsim.backends.base import BackendUnavailable, get_backend

    try:
        get_backend("warp")
    except BackendUnavailable as err:
        pytest.skip(str(err))
    proc = subprocess.run([sys.executable, "-m", "xsim", "validate", "--backend", "warp", "--device", "cuda",
                           "--check"], capture_output=True, text=True, timeout=300)
    if "refused" not in proc.stdout:
        pytest.skip("this machine has a CUDA device")
    assert proc.returncode == 1 and "xsim: check failed: warp (refused)" in proc.stderr
