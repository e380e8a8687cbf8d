"""Claims about the docs and the first screen: every figure table in README.md and docs/ is what
its data files under reports/ give, and ``xsim validate``'s default report fits one screen."""

import io
import json
import re
from pathlib import Path

import pytest

from xsim.studies import docs

ROOT = docs.ROOT


def test_every_committed_table_is_what_its_data_files_give():
    assert docs.run(ROOT, check=True) == [], "run `python -m xsim.studies.docs` and commit the tables it rewrites"


def test_every_table_the_generator_knows_is_shown_somewhere():
    shown = set()
    for path in docs.doc_files(ROOT):
        shown |= {m["name"] for m in docs.MARKER.finditer(path.read_text())}
    assert set(docs.TABLES) <= shown, sorted(set(docs.TABLES) - shown)


def test_every_table_names_its_data_files_and_they_exist():
    for name, t in docs.TABLES.items():
        assert t.sources and t.command, name
        for src in t.sources:
            assert src.startswith("reports/") and (ROOT / src).is_file(), (name, src)
        assert all(f"`{s}`" in docs.block(name) for s in t.sources)


def _tree(tmp_path: Path, text: str) -> Path:
    (tmp_path / "reports").mkdir()
    for child in (ROOT / "reports").iterdir():  # the data, not the committed reports/README.md
        if child.name != "README.md":
            (tmp_path / "reports" / child.name).symlink_to(child)
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text(text)
    return tmp_path


def test_a_hand_edited_figure_is_found_and_the_command_writes_it_back(tmp_path):
    good = f"# page\n\n<!-- table:ablation -->\n{docs.block('ablation')}<!-- /table:ablation -->\n"
    full = re.search(r"\| Full \| (\d+) ", good)
    bad = good.replace(full.group(0), f"| Full | {int(full.group(1)) + 1} ")
    root = _tree(tmp_path, bad)
    assert docs.run(root, check=True) == ["docs/page.md: ablation"]
    assert (root / "docs" / "page.md").read_text() == bad  # --check writes nothing
    assert docs.run(root) == ["docs/page.md: ablation"]
    assert (root / "docs" / "page.md").read_text() == good
    assert docs.run(root, check=True) == []


def test_a_marker_naming_no_table_is_an_error(tmp_path):
    root = _tree(tmp_path, "<!-- table:no-such-table -->\n<!-- /table:no-such-table -->\n")
    with pytest.raises(docs.DocsError, match="no-such-table"):
        docs.run(root, check=True)


def test_a_missing_data_file_is_an_error_naming_it(tmp_path):
    (tmp_path / "reports").mkdir()
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text("<!-- table:transfer -->\n<!-- /table:transfer -->\n")
    with pytest.raises(docs.DocsError, match="reports/transfer-mujoco-warp/transfer.json"):
        docs.run(tmp_path, check=True)


def test_the_check_command_exits_1_on_a_stale_table_and_0_when_all_match(tmp_path, capsys):
    root = _tree(tmp_path, "<!-- table:transfer -->\nstale\n<!-- /table:transfer -->\n")
    assert docs.main(["--check"], root) == 1 and "docs/page.md: transfer" in capsys.readouterr().out
    assert docs.main([], root) == 0 and docs.main(["--check"], root) == 0


def test_the_readme_is_a_front_door_with_its_two_set_up_commands():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) < 200
    assert ("    python3 -m venv .venv && . .venv/bin/activate && pip install -e . && xsim validate --roll 60\n"
            in text)
    assert '    . .venv/bin/activate && pip install -e ".[dev,newton]" && python -m pytest -q\n' in text


# ---- the first screen of `xsim validate` ---------------------------------------------------------

def _five_backend_roll60() -> dict:
    """The committed roll-60 result (static, MuJoCo, Warp, PyBullet) with Newton's row and its
    gaps from Newton's own roll-60 run: what `xsim validate --roll 60` prints with every engine."""
    doc = json.loads((ROOT / "reports/validation/grip-roll60.json").read_text())
    newton = json.loads((ROOT / "reports/validation/newton-grip-roll60.json").read_text())
    doc["backends"]["newton"] = newton["backends"]["newton"]
    doc["pairwise"] += newton["pairwise"] + [  # static - newton measured; the other pairs' numbers stand in
        {**newton["pairwise"][0], "a": a, "b": "newton"} for a in ("mujoco", "warp", "pybullet")]
    return doc


def _render(doc: dict, explain: bool = False) -> str:
    from rich.console import Console

    from xsim.cli.main import print_validate

    out = Console(width=80, file=io.StringIO())
    print_validate(doc, False, out, explain=explain)
    return out.file.getvalue()


def test_the_default_report_of_five_backends_fits_30_lines_of_80_columns():
    doc = _five_backend_roll60()
    assert len(doc["backends"]) == 5 and len(doc["pairwise"]) == 10
    lines = _render(doc).rstrip("\n").splitlines()
    assert len(lines) <= 30 and max(map(len, lines)) <= 80, "\n".join(lines)


def test_the_default_report_names_each_deviation_by_title_and_explain_gives_its_why():
    doc = _five_backend_roll60()
    short, full = _render(doc), _render(doc, explain=True)
    for name, r in doc["backends"].items():
        devs = r.get("deviations", [])
        if not devs:
            continue
        line = next(x for x in short.splitlines() if x.strip().startswith(f"{name}:"))
        assert devs[0]["what"] in line
        assert len(devs) == 1 or devs[1]["what"] in line or f"(+{len(devs) - 1} more)" in line
        for d in devs:
            why = " ".join(d["why"].split())
            assert why in " ".join(full.split()) and why not in " ".join(short.split()), (name, d["what"])


def test_a_refusal_keeps_its_install_extra_on_the_terminal():
    doc = _five_backend_roll60()
    msg = "backend 'newton' needs the package newton (pip install 'xsim[newton]')"
    doc["backends"]["newton"] = {"refused": msg, "stable": False,
                                 "verdict": {"kind": "refused", "text": "refused", "why": [msg], "against": None,
                                             "errors": {}, "fails_check": True}}
    assert "pip install 'xsim[newton]'" in " ".join(_render(doc).split())


def test_every_command_summary_is_one_unbroken_sentence():
    import inspect

    from xsim.cli.main import app

    for cmd in app.registered_commands:
        first = inspect.getdoc(cmd.callback).split("\n\n")[0]
        assert "\n" not in first and first.endswith("."), (cmd.callback.__name__, first)
