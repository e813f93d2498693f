"""Scenes with several speakers: each character its own voice, listeners at rest, all or nothing
(addon/scene.py), and the headless `batch.py scene` on the example and on a glTF rig."""

import json
import subprocess

import bpy
import numpy as np
import pytest

from ddcccae_core.speech import audio, vad
from ddcccae_core.research import metrics
from ddcccae_core.motion import skeleton
from tests.support import FIXTURES, GENEA2020_FBX, ROOT, batch

EXAMPLE = ROOT / "examples" / "dialogue.toml"
HOST, GUEST = ROOT / "examples" / "dialogue_host.ogg", ROOT / "examples" / "dialogue_guest.ogg"
GLTF = FIXTURES / "rigs" / "genea2023_model" / "GENEA_Model.gltf"


def _character(name):
    before = set(bpy.data.objects)
    bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
    arm = next(o for o in bpy.data.objects if o not in before and o.type == 'ARMATURE')
    arm.name = name
    return arm


def _voice(path, n_frames):
    x, sr = audio.load_audio(path)
    return vad.fit_frames(vad.voice_activity(x, sr).speech, n_frames)


@pytest.fixture
def dialogue(extension):
    """The example's two tracks on two GENEA characters, generated as one scene."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene_mod, generate = extension.module("addon.scene"), extension.module("addon.generate")
    host, guest = _character("Host"), _character("Guest")
    pairs = [scene_mod.Pair(host, generate.GenerateOptions(), audio_path=str(HOST)),
             scene_mod.Pair(guest, generate.GenerateOptions(), audio_path=str(GUEST))]
    job = scene_mod.generate_scene(bpy.context, pairs, report=lambda m: None)
    return job, [j.positions() for j in job.jobs]


def test_each_character_speaks_in_its_turn_and_rests_in_the_others(dialogue):
    job, (host, guest) = dialogue
    assert [j.action.name for j in job.jobs] == ["dialogue_host", "dialogue_guest"]  # named after the voices
    assert len(host) == len(guest)                                # both cover the whole scene
    assert {tuple(j.action.frame_range) for j in job.jobs} == {tuple(job.jobs[0].action.frame_range)}
    moving = np.ones(45, bool)
    moving[0] = False  # the Spine: fixed to the Hips in the bundled capture
    for me, other, pos in (("host", "guest", host), ("guest", "host", guest)):
        mine, theirs = _voice(HOST if me == "host" else GUEST, len(pos)), _voice(GUEST if me == "host" else HOST, len(pos))
        speed = metrics.wrist_speed(pos)
        listening = theirs[1:] & ~mine[1:]
        speaking = mine[1:]
        ratio = speed[listening].mean() / speed[speaking].mean()
        # measured 0.045 (host) and 0.108 (guest) (docs/blender.md); the target is 0.3
        assert ratio <= 0.3, (me, ratio)
        assert metrics.longest_still(pos, moving) <= 40   # never frozen: something moves every 2 s
    hands = [skeleton.JOINT_INDEX["RightHand"], skeleton.JOINT_INDEX["LeftHand"]]
    r = np.mean([np.corrcoef(host[:, j, k], guest[:, j, k])[0, 1] for j in hands for k in range(3)])
    assert r < 0.2, r  # default seeds, one library: two characters, not one motion twice


def test_same_voice_same_library_two_characters_never_play_the_same_capture(extension):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene_mod, generate = extension.module("addon.scene"), extension.module("addon.generate")
    a, b = _character("A"), _character("B")
    pairs = [scene_mod.Pair(a, generate.GenerateOptions(), audio_path=str(HOST)),
             scene_mod.Pair(b, generate.GenerateOptions(), audio_path=str(HOST))]
    job = scene_mod.SceneJob(bpy.context, pairs, report=lambda m: None)
    assert [j.options.seed for j in job.jobs] == [0, 1]  # distinct seeds for a shared library
    while not job.step():
        pass
    pa, pb = (j.generation.path for j in job.jobs)
    # the same speech, never the same capture at the same moment (without the scene's avoidance
    # 40-67 % of the decisions played it, for seeds 1, 7 or 12345 against 0); their timing is the
    # voice's, so the trajectories still correlate (0.70): the voice decides when both rest
    assert np.mean(np.abs(pa - pb) < 5) <= 0.02  # measured 0.00; a soft cost, so a rare exception may pass
    assert a.animation_data is None and b.animation_data is None  # not finished: nothing written


def test_one_bad_pair_changes_no_armature_and_is_named(extension, tmp_path):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene_mod, generate, errors = (extension.module("addon.scene"), extension.module("addon.generate"),
                                   extension.module("ddcccae_core.common.errors"))
    host, guest = _character("Host"), _character("Guest")
    ok = scene_mod.Pair(host, generate.GenerateOptions(), audio_path=str(HOST))
    missing = scene_mod.Pair(guest, generate.GenerateOptions(), audio_path=str(tmp_path / "gone.wav"))
    with pytest.raises(errors.GestureError, match=r"pair 2 \('.*gone.wav' -> 'Guest'\): audio file not found"):
        scene_mod.generate_scene(bpy.context, [ok, missing], report=lambda m: None)
    twice = scene_mod.Pair(host, generate.GenerateOptions(), audio_path=str(GUEST))
    with pytest.raises(errors.GestureError, match="armature 'Host' is also in pair 1"):
        scene_mod.generate_scene(bpy.context, [ok, twice], report=lambda m: None)
    bone = bpy.data.objects.new("Stick", bpy.data.armatures.new("Stick"))  # no bone map possible
    bpy.context.scene.collection.objects.link(bone)
    with pytest.raises(errors.GestureError, match=r"pair 2 .*'Stick'"):
        scene_mod.generate_scene(bpy.context, [ok, scene_mod.Pair(bone, generate.GenerateOptions(),
                                                                  audio_path=str(GUEST))], report=lambda m: None)
    assert host.animation_data is None and guest.animation_data is None and len(bpy.data.actions) == 0


def test_auto_pairs_by_name_then_by_channel(extension):
    scene_mod = extension.module("addon.scene")

    class Strip:
        def __init__(self, name, channel):
            self.name, self.channel, self.frame_final_start = name, channel, 1

    class Arm:
        def __init__(self, name):
            self.name = name

    anna, bob, cleo = Arm("Anna.001"), Arm("Bob"), Arm("Cleo")
    strips = [Strip("third", 3), Strip("bob_take2.wav", 2), Strip("ANNA", 1)]
    pairs = [(s.name, a.name) for s, a in scene_mod.auto_pairs(strips, [anna, bob, cleo])]
    assert pairs == [("ANNA", "Anna.001"), ("bob_take2.wav", "Bob"), ("third", "Cleo")]
    assert scene_mod.distinct_seeds(["", "", "mine.npz", ""], [0, 0, 0, 7]) == [0, 1, 0, 9]


def _batch(*args, timeout=900):
    return batch("scene", *args, timeout=timeout)


def _streams(video):
    probe = subprocess.run(["ffprobe", "-v", "error", "-show_streams", "-of", "json", str(video)],
                           capture_output=True, text=True, check=True)
    return [s["codec_type"] for s in json.loads(probe.stdout)["streams"]]


def test_batch_scene_of_the_example_and_of_a_gltf_rig(tmp_path):
    out, preview = tmp_path / "dialogue.blend", tmp_path / "dialogue.mp4"
    done = _batch(EXAMPLE, "--out", out, "--preview", preview, "--resolution", "160x90")
    assert done.returncode == 0, done.stderr[-2000:]
    assert out.is_file() and "video" in _streams(preview)
    bpy.ops.wm.open_mainfile(filepath=str(out))
    arms = {o.name: o for o in bpy.data.objects if o.type == 'ARMATURE'}
    assert set(arms) == {"Host", "Guest"}
    assert {a.animation_data.action.name for a in arms.values()} == {"Host", "Guest"}
    assert arms["Host"].matrix_world.translation.x < -0.5 < 0.5 < arms["Guest"].matrix_world.translation.x
    # a glTF character and the GENEA one, as a user's own rigs would be
    mixed = tmp_path / "mixed.toml"
    mixed.write_text(f'[[characters]]\nname = "A"\nrig = "{GLTF}"\naudio = "{HOST}"\nlocation = [-1, 0, 0]\n'
                     f'[[characters]]\nname = "B"\nrig = "{GENEA2020_FBX}"\naudio = "{GUEST}"\n'
                     f'location = [1, 0, 0]\nseed = 3\n', encoding="utf-8")
    done = _batch(mixed, "--out", tmp_path / "mixed.blend")
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.mark.parametrize("body, message", [
    ('[[characters]]\nrig = "{rig}"\naudio = "{audio}"\nhat = 1\n', "unknown key 'hat'"),
    ('[[characters]]\nrig = "{tmp}/none.fbx"\naudio = "{audio}"\n', "none.fbx: file not found"),
    ('[[characters]]\nrig = "{rig}"\naudio = "{audio}"\nlocation = 3\n', "location must be three numbers"),
    ('[[characters]]\nrig = "{rig}"\naudio = "{audio}"\nlibrary = "nope"\n', "character 'dialogue_host': "),
])
def test_batch_scene_bad_input_is_one_line_and_writes_nothing(tmp_path, body, message):
    path = tmp_path / "bad.toml"
    path.write_text(body.format(rig=GENEA2020_FBX, audio=HOST, tmp=tmp_path), encoding="utf-8")
    out = tmp_path / "o.blend"
    done = _batch(path, "--out", out, timeout=300)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], done.stderr
    assert not out.exists()


def test_batch_scene_refuses_an_input_as_its_output(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text(f'[[characters]]\nrig = "{GENEA2020_FBX}"\naudio = "{HOST}"\n', encoding="utf-8")
    before = scene.read_bytes()
    for flags in (["--out", scene], ["--out", tmp_path / "x.blend", "--preview", scene]):
        done = _batch(scene, *flags, timeout=300)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), done.stderr
    assert scene.read_bytes() == before and not (tmp_path / "x.blend").exists()


def test_look_at_speaker_turns_the_listeners_head_towards_the_speaker(extension):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene_mod, generate = extension.module("addon.scene"), extension.module("addon.generate")
    host, guest = _character("Host"), _character("Guest")
    host.location, guest.location = (-0.65, 0, 0), (0.65, 0, 0)  # side by side, both facing -Y
    bpy.context.view_layer.update()
    pairs = [scene_mod.Pair(host, generate.GenerateOptions(), audio_path=str(HOST)),
             scene_mod.Pair(guest, generate.GenerateOptions(), audio_path=str(GUEST))]
    job = scene_mod.SceneJob(bpy.context, pairs, report=lambda m: None, look_at_speaker=True)
    while not job.step():
        pass
    yaw_host, yaw_guest = (np.degrees(y) for y in job.head_yaws())
    host_voice, guest_voice = job.jobs[0].voice, job.jobs[1].voice
    # the host listens while the guest speaks: it turns to its left (+), towards the guest at
    # +X; the guest looks right (-) while the host speaks; within the natural range, smoothly
    listening = guest_voice & ~host_voice
    assert yaw_host[listening].max() > 15.0 and yaw_host.max() <= 25.0 + 1e-6 and yaw_host.min() > -1.0
    assert yaw_guest[host_voice & ~guest_voice].min() < -15.0 and yaw_guest.min() >= -25.0 - 1e-6
    assert np.abs(np.diff(yaw_host)).max() < 3.0  # degrees per 20 fps frame: no snap
    assert abs(yaw_host[host_voice][5:]).mean() < 5.0  # looking ahead again while it speaks
    actions = job.finish()
    assert [a.name for a in actions] == ["dialogue_host", "dialogue_guest"]
