"""Claims about what a new user meets first: the version, the --roll help, the containers note,
the scoop's loss explained, the err ref column only where the reference is not the cone itself."""

import subprocess
import sys
from importlib.metadata import version
from types import SimpleNamespace

import pytest

from xsim.cli.main import validate_table
from xsim.cli.scoop import loss_explained
from xsim.scene import roll_scene
from xsim.scoop.config import ScoopWeights
from xsim.scoop.scoring import scoop_loss


def run(*args, **env):
    import os

    return subprocess.run([sys.executable, "-m", "xsim", *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


def test_version_prints_the_installed_package_version():
    proc = run("--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"xsim {version('xsim')}"


def test_roll_help_says_any_angle_and_the_grid_it_snaps_to():
    proc = run("validate", "--help", COLUMNS="300")
    assert proc.returncode == 0
    assert "any angle from 20 to 120; links snap to the 5-degree grid" in proc.stdout
    assert "any value" not in proc.stdout


def test_containers_says_the_sizes_are_assumptions():
    proc = run("containers", COLUMNS="300")
    assert proc.returncode == 0 and "sizes are xsim's assumptions" in proc.stdout


@pytest.mark.parametrize("counts", [(3, 5, 1, 2), (10, 0, 0, 0), (0, 10, 1, 21)])
def test_scoop_loss_is_explained_as_terms_that_sum_to_it(counts):
    import re

    scooped, overflow, collision, unreached = counts
    n, n_wp = 10, 21
    r = SimpleNamespace(scooped=scooped, overflow=overflow, remaining=n - scooped - overflow, collision=collision,
                        unreached=unreached, n_particles=n, n_waypoints=n_wp,
                        loss=scoop_loss(scooped, overflow, collision, unreached, n, n_wp, ScoopWeights()))
    lines = loss_explained(r)
    assert "collision: the mount came within 3 mm" in lines[0] and "more than 5 mm" in lines[0]
    total = float(re.match(r"loss ([+-][\d.]+) =", lines[1]).group(1))
    terms = [float(v) for v in re.findall(r"\(([+-][\d.]+)\)", lines[1])]
    assert len(terms) == 4 and total == pytest.approx(r.loss, abs=5e-4)
    assert sum(terms) == pytest.approx(r.loss, abs=2e-3)  # four terms, each rounded to 1e-3


@pytest.fixture(scope="module")
def static_doc():
    from xsim.studies.validate import validate

    return validate(roll_scene(60), ["static"])


def _headers(table) -> list[str]:
    return [str(c.header) for c in table.columns]


def test_err_ref_column_is_dropped_where_the_reference_is_the_developable_cone(static_doc):
    assert static_doc["reference"]["derived_from_cone"] is True
    t = validate_table(static_doc, wide=True)
    assert "err ideal deg" in _headers(t) and "err ref deg" not in _headers(t)
    assert "the reference at this roll is the developable cone itself" in str(t.caption)


def test_err_ref_column_is_shown_for_a_measured_reference(tmp_path):
    from xsim.studies.validate import validate

    ref = tmp_path / "measured.toml"
    ref.write_text('[[deformation]]\nroll_deg = 60\nhalf_angle_deg = 55.0\nsource = "our caliper"\n')
    doc = validate(roll_scene(60), ["static"], ref)
    assert doc["reference"]["derived_from_cone"] is False
    t = validate_table(doc, wide=True)
    assert "err ref deg" in _headers(t)
    col = _headers(t).index("err ref deg")
    assert float(list(t.columns[col].cells)[0]) == pytest.approx(doc["backends"]["static"]["half_angle_deg"] - 55.0,
                                                                 abs=0.006)


def test_validate_says_how_far_the_links_snap_the_roll(capsys):
    from xsim.cli.main import main

    main(["validate", "--roll", "62", "--backend", "static"])  # returns (no SystemExit) when all went well
    out = capsys.readouterr().out
    assert "the links realise roll 60 deg (-2.00 deg): they snap to the mesh's 5-degree grid" in out
