"""The registry and the house rules around it: engines load only when asked, and nothing outside
``xsim/backends`` decides by a backend's name."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from test_contract import CLAIMS  # the contract's claims, defined there once
from xsim.backends.base import FEATURES, REGISTRY, BackendUnavailable, get_backend
from xsim.scene import EFFECTS

PACKAGE = Path(__file__).resolve().parents[2] / "xsim"
# The engines' own modules that each registered backend may load (Newton runs on Warp); asking for
# a backend loads no other engine.
ENGINE_MODULES = {"mujoco": ("mujoco",), "pybullet": ("pybullet",), "warp": ("warp",), "newton": ("newton", "warp"),
                  "mujoco-warp": ("mujoco", "mujoco_warp", "warp"), "static": ()}
ENGINES = tuple(sorted({m for modules in ENGINE_MODULES.values() for m in modules}))


def test_every_registered_backend_is_known_to_these_tests():
    assert set(ENGINE_MODULES) == set(REGISTRY)


def test_importing_the_package_and_its_cli_loads_no_engine():
    code = ("import sys, xsim.cli, xsim.backends.base, xsim.roll, xsim.scene; "
            f"print([m for m in {ENGINES!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


@pytest.mark.parametrize("name", list(REGISTRY))
def test_asking_for_one_backend_loads_no_other_engine(name):
    others = [m for m in ENGINES if m not in ENGINE_MODULES.get(name, ())]
    code = (f"import sys; from xsim.backends.base import get_backend\n"
            f"try:\n    get_backend({name!r})\nexcept Exception as e:\n    print('unavailable', e); raise SystemExit\n"
            f"print([m for m in {others!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    if out.stdout.startswith("unavailable"):
        pytest.skip(out.stdout.strip())
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


@pytest.mark.parametrize("name", list(REGISTRY))
def test_capabilities_and_limits_are_data_the_contract_knows(name):
    try:
        b = get_backend(name)
    except BackendUnavailable as err:
        pytest.skip(str(err))
    assert b.CAPABILITIES <= set(EFFECTS) | set(FEATURES)
    for key, why in b.KNOWN_LIMITS.items():
        assert key.split("[")[0] in CLAIMS, key
        assert re.search(r"\d", why), f"{key}: a known limit states its measured number"
    assert b.SLOW_CLAIMS <= CLAIMS


# A backend's name compared, or a backend's method looked for, outside xsim/backends: the
# dispatch the capabilities replace.
DISPATCH = re.compile(r"""backend\s*[!=]=\s*["']|hasattr\(\s*(sim|backend|engine|b)\b|["'](mujoco|warp|pybullet|static)["']\s*(==|!=|in)\s*backend""")


def test_no_code_outside_the_backends_dispatches_on_a_backend_name():
    hits = []
    for path in PACKAGE.rglob("*.py"):
        if PACKAGE / "backends" in path.parents:
            continue
        for k, line in enumerate(path.read_text().splitlines(), 1):
            if DISPATCH.search(line):
                hits.append(f"{path.relative_to(PACKAGE.parent)}:{k}: {line.strip()}")
    assert not hits, "\n".join(hits)
