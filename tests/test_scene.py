"""Claims about scenes: validation, serialisation, effects checked against a backend."""

import json

import pytest

from xsim.backends.base import Backend, merge_settings
from xsim.scene import Scene, SceneError, cup_scene, load_scene, parse_scene, roll_scene


def test_roll_scene_turns_on_only_what_a_roll_needs():
    enabled = set(roll_scene(60).effects.enabled())
    assert enabled == {"gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links"}
    assert "gravity" not in roll_scene(60, gravity=False).effects.enabled()


def test_scene_round_trips_through_toml_and_json(tmp_path):
    scene = cup_scene()
    (tmp_path / "s.toml").write_text(scene.to_toml())
    (tmp_path / "s.json").write_text(json.dumps(scene.model_dump()))
    assert load_scene(tmp_path / "s.toml") == scene
    assert load_scene(tmp_path / "s.json") == scene


def test_unknown_key_is_named(tmp_path):
    (tmp_path / "bad.toml").write_text("[hand]\nroll_deg = 60\nwobble = 3\n")
    with pytest.raises(SceneError, match=r"unknown key 'hand.wobble'"):
        load_scene(tmp_path / "bad.toml")


def test_out_of_range_roll_is_named():
    with pytest.raises(SceneError, match=r"hand.roll_deg.*120.*got 130"):
        parse_scene({"hand": {"roll_deg": 130}})


def test_particle_effects_need_particles():
    with pytest.raises(SceneError, match="particle_sheet_contact needs effects.particles"):
        parse_scene({"effects": {"particle_sheet_contact": True}})


class _RollOnly(Backend):
    name = "rollonly"
    CAPABILITIES = frozenset({"gravity", "sheet_stretch", "sheet_bending", "sheet_damping", "roll_links"})

    @classmethod
    def version(cls):
        return "0"

    @classmethod
    def default_settings(cls):
        return {"dt": 0.001}

    @classmethod
    def _build(cls, scene, settings):
        return settings


def test_backend_refuses_effects_it_cannot_do_by_name():
    assert _RollOnly.build(roll_scene(60))["dt"] == 0.001
    with pytest.raises(SceneError, match=r"cannot simulate effect\(s\) particles, particle_contact"):
        _RollOnly.build(cup_scene())


def test_unknown_backend_setting_is_an_error():
    scene = Scene(settings={"rollonly": {"dtt": 0.1}})
    with pytest.raises(SceneError, match="unknown rollonly setting 'dtt'; allowed: dt"):
        merge_settings({"dt": 0.001}, scene, "rollonly")


@pytest.mark.parametrize("name, text", [("empty.toml", ""), ("blank.json", "\n  \n"),
                                        ("comments.toml", "# a scene, one day\n"), ("empty.json", "{}")])
def test_an_empty_scene_file_is_an_error_not_the_default_scene(tmp_path, name, text):
    (tmp_path / name).write_text(text)
    with pytest.raises(SceneError, match=f"scene file '.*{name}' (is empty|holds no keys)"):
        load_scene(tmp_path / name)
