"""What a batch run (addon/batch.py generate) keeps: only what the user brought. Without a
.blend it starts from an empty scene, so Blender's factory cube, camera and light never
reach the saved file or the preview; with one, everything in it stays."""

import bpy
import pytest

from tests.blender.frames import content_rows
from tests.support import FIXTURES, GENEA2020_FBX, batch

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"  # 4.0 s
GLTF = FIXTURES / "rigs" / "genea2023_model" / "GENEA_Model.gltf"


def _batch(*args):
    done = batch("generate", "--audio", SPEECH, *args)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    return done


def _objects(blend):
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    return {o.name: o.type for o in bpy.data.objects}, len(bpy.data.cameras), len(bpy.data.lights)


@pytest.mark.parametrize("rig", [GLTF, GENEA2020_FBX], ids=["gltf", "fbx"])
def test_a_rig_file_alone_gives_a_file_and_preview_of_the_character_only(rig, tmp_path):
    out, preview = tmp_path / "out.blend", tmp_path / "preview.mp4"
    _batch("--rig", str(rig), "--out", str(out), "--preview", str(preview), "--resolution", "320x180")
    # What the rig file holds, imported into an empty scene: the saved file has that and no more.
    if rig.suffix == ".fbx":
        bpy.ops.import_scene.fbx(filepath=str(rig))
    else:
        bpy.ops.import_scene.gltf(filepath=str(rig))
    imported = {o.name: o.type for o in bpy.data.objects}
    saved, n_cameras, n_lights = _objects(out)
    assert saved == imported and (n_cameras, n_lights) == (0, 0)
    assert not {"Cube", "Camera", "Light"} & set(saved)
    first, last = content_rows(preview, 1.0, tmp_path)  # the preview shows the character, head whole
    assert first is not None and first > 0.0 and last - first >= 0.30, (first, last)


def test_a_users_blend_keeps_everything_in_it(tmp_path):
    bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
    bpy.ops.mesh.primitive_cube_add(size=2.0, location=(0, 2, 0))
    bpy.context.active_object.name = "Stage set"
    bpy.ops.object.camera_add(location=(0, -4, 1.4))
    bpy.context.active_object.name = "Shot camera"
    scene_blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene_blend))
    before = {o.name: o.type for o in bpy.data.objects}
    out = tmp_path / "out.blend"
    _batch("--blend", str(scene_blend), "--rig", "Armature", "--out", str(out))
    saved, n_cameras, _ = _objects(out)
    assert saved == before and n_cameras == 1
    assert bpy.data.objects["Armature"].animation_data.action is not None  # and it was keyed
