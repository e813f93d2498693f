"""The exported BVH (Trinity skeleton, 20 fps) reads back to the same positions in Blender's
own BVH importer and in the core's parser."""

from pathlib import Path

import bpy
import numpy as np
import pytest

from ddcccae_core.motion import bvh, bvh_export
from ddcccae_core.model import runtime
from tests.support import FIXTURES


@pytest.fixture(scope="module")
def generated():
    """Real generated motion: the bundled model on real speech."""
    import soundfile as sf

    samples, sr = sf.read(str(FIXTURES / "speech" / "arctic_a0007.wav"), dtype="float32")
    return runtime.generate(runtime.load_model(), samples, sr)


def test_blender_importer_and_core_parser_agree(generated, tmp_path):
    path = bvh_export.write_positions_bvh(tmp_path / "gen.bvh", generated)
    parsed = bvh.read_bvh(path)
    core = bvh.forward_kinematics(parsed)  # (T, 57, 3) cm, BVH axes (Y up)
    bpy.ops.import_anim.bvh(filepath=str(path), global_scale=1.0, axis_forward="-Z", axis_up="Y",
                            rotate_mode="NATIVE", use_fps_scale=False, update_scene_fps=True)
    arm = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
    scene = bpy.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(20.0)
    names = parsed.names
    worst = 0.0
    for frame in (0, len(core) // 2, len(core) - 1):
        scene.frame_set(1 + frame)
        heads = np.array([tuple(arm.matrix_world @ arm.pose.bones[n].head) for n in names])
        # Blender space (Z up, -Y forward) back to BVH axes (Y up, Z forward).
        back = np.stack([heads[:, 0], heads[:, 2], -heads[:, 1]], axis=1)
        worst = max(worst, float(np.abs(back - core[frame]).max()))
    assert worst < 1e-3  # cm
    assert parsed.n_frames == len(generated) and parsed.fps == 20.0


def test_export_bvh_default_name_stays_in_the_output_folder(extension, generated, tmp_path):
    """Export BVH names the file after the armature; an armature called like an absolute or
    a climbing path must still write into the output folder, and nowhere else."""
    import tempfile

    operators = extension.module("addon.ui.operators")
    prefs = extension.module("addon.ui.preferences").preferences()
    out_dir = tmp_path / "gestures"
    outside = Path(tempfile.mkdtemp(prefix="ddx"))  # short: object names hold 63 bytes
    names = {"../escaped": "___escaped.bvh", f"{outside}/evil": f"{bpy.path.clean_name(str(outside))}_evil.bvh"}
    prefs.output_dir = str(out_dir)
    try:
        for name, expected in names.items():
            arm = bpy.data.objects.new(name, bpy.data.armatures.new("rig"))
            bpy.context.scene.collection.objects.link(arm)
            bpy.context.view_layer.objects.active = arm
            assert arm.name == name
            operators.LAST_MOTION[arm.name] = generated
            assert bpy.ops.ddcccae.export_bvh() == {'FINISHED'}
            assert bvh.read_bvh(out_dir / expected).n_frames == len(generated)
            # As the panel calls it (invoke: the file browser opens on this path in a window;
            # in background mode it writes there): the same file.
            (out_dir / expected).unlink()
            assert bpy.ops.ddcccae.export_bvh('INVOKE_DEFAULT') == {'FINISHED'}
            assert bvh.read_bvh(out_dir / expected).n_frames == len(generated)
    finally:
        prefs.output_dir = ""
        for name in names:
            operators.LAST_MOTION.pop(name, None)
    assert sorted(p.name for p in out_dir.iterdir()) == sorted(names.values())  # no temporary files
    assert not (tmp_path / "escaped.bvh").exists() and not list(outside.iterdir())
    outside.rmdir()
