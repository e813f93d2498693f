"""Scene files (ddcccae_core/scenes.py): the example loads; every mistake is one line naming
the file and the character, before anything is read."""

import pytest

from ddcccae_core import scenes
from tests.support import GENEA2020_FBX, ROOT

EXAMPLE = ROOT / "examples" / "dialogue.toml"
AUDIO = ROOT / "examples" / "dialogue_host.ogg"


def test_the_example_loads_with_both_characters():
    scene = scenes.load_scene(EXAMPLE)
    assert scene.fps == 25.0 and [c.name for c in scene.characters] == ["Host", "Guest"]
    host, guest = scene.characters
    assert host.rig == guest.rig == GENEA2020_FBX.resolve()  # the same rig file twice
    assert host.audio.name == "dialogue_host.ogg" and guest.location == (0.65, 0.0, 0.0)
    assert (host.style, host.seed, host.rest, host.pause_seconds) == ("matched", 0, True, 0.7)
    assert set(scene.inputs()) >= {EXAMPLE.resolve(), host.rig, host.audio, guest.audio}


def _scene(tmp_path, body: str):
    path = tmp_path / "s.toml"
    path.write_text(body, encoding="utf-8")
    return path


CHAR = f'[[characters]]\nrig = "{GENEA2020_FBX}"\naudio = "{AUDIO}"\n'


@pytest.mark.parametrize("body, message", [
    (CHAR + "colour = 3\n", r"\[\[characters\]\] 1: unknown key 'colour'"),
    (f'[[characters]]\naudio = "{AUDIO}"\n', r"\[\[characters\]\] 1: rig is required"),
    (f'[[characters]]\nrig = "missing.fbx"\naudio = "{AUDIO}"\n', r"rig .*missing.fbx: file not found"),
    (f'[[characters]]\nrig = "{AUDIO}"\naudio = "{AUDIO}"\n', r"must end in .fbx or .glb or .gltf"),
    (CHAR + "location = [0, 1]\n", r"location must be three numbers"),
    (f'[[characters]]\nrig = "{AUDIO.with_suffix(".fbx")}"\naudio = "{AUDIO}"\n', r"rig .*: file not found"),
    (CHAR + 'location = [0, "a", 1]\n', r"location must be three numbers"),
    (CHAR + "rotation = [0, 0, nan]\n", r"rotation must be three numbers"),
    (CHAR + "seed = -1\n", r"seed must be an integer from 0 to 4294967295"),
    (CHAR + "pause_seconds = 0.01\n", r"pause_seconds must be a number from 0.3 to 10"),
    (CHAR + 'style = "fancy"\n', r"style must be matched or model"),
    (CHAR + 'style = "model"\nlibrary = "x"\n', r"library applies to style"),
    (CHAR + CHAR, r"\[\[characters\]\] 2: name 'dialogue_host' is used twice"),
    ("[scene]\nfps = 0\n" + CHAR, r"\[scene\]: fps must be a number from 1 to 1000"),
    ("[scene]\nlight = 1\n" + CHAR, r"\[scene\]: unknown key 'light'"),
    ("", r"no \[\[characters\]\]"),
    ("[[characters]\n", r"not valid TOML"),
])
def test_mistakes_are_one_line_naming_the_file_and_character(tmp_path, body, message):
    path = _scene(tmp_path, body)
    with pytest.raises(scenes.SceneError, match=message) as err:
        scenes.load_scene(path)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


def test_a_hostile_rig_is_refused_before_any_import(tmp_path):
    import os
    import struct

    from ddcccae_core.motion import rig_files

    evil = tmp_path / "evil.fbx"
    evil.write_bytes(rig_files.FBX_MAGIC + struct.pack("<I", 7400) + os.urandom(3000))
    path = _scene(tmp_path, f'[[characters]]\nrig = "{evil}"\naudio = "{AUDIO}"\n')
    with pytest.raises(scenes.SceneError, match=r"\[\[characters\]\] 1: rig .*evil.fbx: "):
        scenes.load_scene(path)
