"""Render Preview (addon.render): an MP4 with H.264 video (+ AAC speech) of the right length,
rendered headless with Workbench, leaving the user's scene exactly as it was."""

import bpy
import pytest

from ddcccae_core.study import video
from tests.blender.build_options import AUDASPACE
from tests.blender.frames import content_rows
from tests.support import FIXTURES

SPEECH = FIXTURES / "speech" / "arctic_a0007.wav"  # 4.0 s


@pytest.fixture
def render(extension):
    return extension.module("addon.render")


@pytest.fixture
def rig(genea2020_rig):
    return genea2020_rig


def _settings(scene):
    r = scene.render
    return (r.engine, r.resolution_x, r.resolution_y, r.fps, r.fps_base, r.filepath,
            r.image_settings.file_format, scene.frame_start, scene.frame_end, scene.frame_current,
            scene.camera.name if scene.camera else None, len(scene.objects))


def test_preview_has_video_and_audio_of_the_right_length(render, rig, extension, tmp_path):
    scene = bpy.context.scene
    scene.render.fps = 20
    scene.frame_start, scene.frame_end = 1, 40  # 2 s
    if AUDASPACE:
        extension.module("addon.compat").new_sound_strip(scene, "speech", str(SPEECH), frame_start=1)
    before = _settings(scene)
    n_scenes, n_objects, n_cameras = len(bpy.data.scenes), len(bpy.data.objects), len(bpy.data.cameras)

    out = render.render_preview(bpy.context, tmp_path / "preview.mp4", armature=rig,
                                resolution=(320, 180), report=lambda *_: None)

    streams = video.probe(out)
    assert streams["video"]["codec_name"] == "h264"
    assert (streams["video"]["width"], streams["video"]["height"]) == (320, 180)
    assert streams["video"]["nb_frames"] == 40
    assert streams["video"]["duration"] == pytest.approx(2.0, abs=0.06)
    assert video.is_complete(out, duration_s=2.0, with_audio=AUDASPACE, fps=20)
    if AUDASPACE:
        assert streams["audio"]["codec_name"] == "aac"
        assert streams["audio"]["duration"] == pytest.approx(2.0, abs=0.1)
    else:  # the 4.2 wheel has no audio system, so there is nothing to mux
        assert "audio" not in streams
    # The user's scene is untouched and nothing made for the render is left behind.
    assert _settings(scene) == before
    assert (len(bpy.data.scenes), len(bpy.data.objects), len(bpy.data.cameras)) == (n_scenes, n_objects, n_cameras)


def test_silent_preview_at_another_frame_rate(render, rig, tmp_path):
    scene = bpy.context.scene
    scene.render.fps = 30
    scene.frame_start, scene.frame_end = 1, 30  # 1 s
    out = render.render_preview(bpy.context, tmp_path / "p.mp4", armature=rig, resolution=(160, 90),
                                fps=15, audio=False, report=lambda *_: None)
    streams = video.probe(out)
    assert "audio" not in streams
    assert streams["video"]["r_frame_rate"] == "15/1"
    assert streams["video"]["duration"] == pytest.approx(1.0, abs=0.1)


def test_bad_options_are_refused_before_rendering(render, rig, tmp_path):
    with pytest.raises(render.RenderError, match="even"):
        render.render_preview(bpy.context, tmp_path / "x.mp4", armature=rig, resolution=(321, 180))
    with pytest.raises(render.RenderError, match="engine"):
        render.render_preview(bpy.context, tmp_path / "x.mp4", armature=rig, engine="POVRAY")
    bpy.ops.wm.read_homefile(use_empty=True)
    with pytest.raises(render.RenderError, match="no armature"):
        render.render_preview(bpy.context, tmp_path / "x.mp4")
    assert not (tmp_path / "x.mp4").exists()


# --- What the preview shows -------------------------------------------------------------

RIGS = FIXTURES / "rigs"


class RenderSpy:
    """What the renderer sees, recorded by a ``render_pre`` handler: the camera of the scene
    being rendered (copied, since the preview's own is removed afterwards) and the
    ``hide_render`` of chosen objects."""

    def __init__(self, watch=()):
        self.watch, self.camera, self.hidden = list(watch), None, {}

    def __enter__(self):
        bpy.app.handlers.render_pre.append(self._pre)
        return self

    def __exit__(self, *exc):
        bpy.app.handlers.render_pre.remove(self._pre)

    def _pre(self, scene, *_):
        if self.camera is None:
            cam = scene.camera
            self.camera = {"matrix": cam.matrix_world.copy(), "lens": cam.data.lens,
                           "sensor_width": cam.data.sensor_width, "sensor_fit": cam.data.sensor_fit}
            self.hidden = {name: bpy.data.objects[name].hide_render for name in self.watch}

    def camera_object(self, scene):
        """The recorded camera, rebuilt in ``scene`` for world_to_camera_view."""
        data = bpy.data.cameras.new("seen")
        data.lens, data.sensor_width, data.sensor_fit = (
            self.camera["lens"], self.camera["sensor_width"], self.camera["sensor_fit"])
        cam = bpy.data.objects.new("seen", data)
        scene.collection.objects.link(cam)
        cam.matrix_world = self.camera["matrix"]
        return cam


def _mesh_points(obj, stride=7):
    """World positions of a sample of ``obj``'s evaluated vertices: every ``stride``-th
    vertex and the extreme vertex along each world axis."""
    import numpy as np

    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    mesh = ev.to_mesh()
    co = np.empty(len(mesh.vertices) * 3)
    mesh.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    co = co.reshape(-1, 3)
    mw = np.array(ev.matrix_world)
    co = co @ mw[:3, :3].T + mw[:3, 3]
    idx = set(range(0, len(co), stride)) | set(co.argmin(axis=0)) | set(co.argmax(axis=0))
    return co[sorted(idx)]


def _in_view(scene, cam, points):
    """(N, 2) camera-view coordinates (0..1 across and up the frame) of world ``points``."""
    import numpy as np
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    return np.array([tuple(world_to_camera_view(scene, cam, Vector(p)))[:2] for p in points])


def _mixamo_style(scene):
    """The GENEA 2023 glTF character rebuilt the way Mixamo exports come in: bones in
    centimetres under an armature object scaled 0.01, the skin not parented (it keeps its
    world transform, so it still stands 1.8 m tall), and a non-deforming control bone
    40 m away. Returns (armature, skinned mesh)."""
    bpy.ops.import_scene.gltf(filepath=str(RIGS / "genea2023_model" / "GENEA_Model.gltf"))
    arm = next(o for o in scene.objects if o.type == "ARMATURE")
    mesh = next(o for o in scene.objects if o.type == "MESH" and any(m.type == "ARMATURE" for m in o.modifiers))
    world = mesh.matrix_world.copy()
    mesh.parent = None
    mesh.matrix_world = world
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    for eb in arm.data.edit_bones:
        eb.head, eb.tail = eb.head * 100, eb.tail * 100
    ctl = arm.data.edit_bones.new("ik_control")
    ctl.head, ctl.tail, ctl.use_deform = (0, 0, 4000), (0, 0, 4100), False
    bpy.ops.object.mode_set(mode="OBJECT")
    arm.scale = (0.01, 0.01, 0.01)
    bpy.context.view_layer.update()
    return arm, mesh


def _swing_arms(arm, shoulder_names, keys=((1, 0.0), (6, -0.6), (12, 1.3))):
    """Key the upper arms to swing about the front axis (world Y) by each (frame, radians)
    of ``keys``, positive downwards: from the rest pose up above the shoulders, then down
    to the hips, so the hands sweep the whole height of the upper body."""
    from mathutils import Quaternion, Vector

    front = (arm.matrix_world.to_3x3().inverted() @ Vector((0, 1, 0))).normalized()  # in armature space

    def local(pb, angle):  # the pose-space rotation that turns the bone by ``angle`` about ``front``
        rest = pb.bone.matrix_local.to_quaternion()
        return rest.inverted() @ Quaternion(front, angle) @ rest

    def height(pb):  # of the arm below the bone: where the hand goes
        return sum((arm.matrix_world @ b.tail).z for b in (pb, *pb.children_recursive))

    for name in shoulder_names:
        pb = arm.pose.bones[name]
        pb.rotation_mode = "QUATERNION"
        pb.rotation_quaternion = local(pb, 0.5)
        bpy.context.view_layer.update()
        down = height(pb)
        pb.rotation_quaternion = local(pb, -0.5)
        bpy.context.view_layer.update()
        side = 1.0 if down < height(pb) else -1.0
        for frame, angle in keys:
            pb.rotation_quaternion = local(pb, side * angle)
            pb.keyframe_insert("rotation_quaternion", frame=frame)


def test_mixamo_style_rig_is_framed_on_its_skin_not_its_bones(render, tmp_path):

    scene = bpy.context.scene
    arm, mesh = _mixamo_style(scene)
    # The bones are where the issue saw them: tens of metres from the 1.8 m skin.
    bone_top = max((arm.matrix_world @ pb.tail).z for pb in arm.pose.bones)
    assert bone_top > 30 and mesh.dimensions.z < 2.5
    _swing_arms(arm, ["b_l_arm", "b_r_arm"])
    scene.render.fps, scene.frame_start, scene.frame_end = 20, 1, 12
    scene.render.resolution_x, scene.render.resolution_y = 320, 180
    icosphere = bpy.data.objects["Icosphere"]  # the importer's bone shape, moved where it renders
    for coll in list(icosphere.users_collection):
        coll.objects.unlink(icosphere)
    scene.collection.objects.link(icosphere)

    with RenderSpy(watch=["Icosphere"]) as spy:
        out = render.render_preview(bpy.context, tmp_path / "mixamo.mp4", armature=arm,
                                    resolution=(320, 180), report=lambda *_: None)
    assert spy.hidden == {"Icosphere": True} and not icosphere.hide_render  # hidden for the render only
    cam = spy.camera_object(scene)
    top = bottom = None
    for frame in (1, 6, 12):
        scene.frame_set(frame)
        pts = _mesh_points(mesh)
        hips_z = 0.5 * (pts[:, 2].min() + pts[:, 2].max())
        uv = _in_view(scene, cam, pts[pts[:, 2] >= hips_z])
        assert uv.min() >= 0.0 and uv.max() <= 1.0, (frame, uv.min(axis=0), uv.max(axis=0))
        top = uv[:, 1].max() if top is None else max(top, uv[:, 1].max())
        bottom = uv[:, 1].min() if bottom is None else min(bottom, uv[:, 1].min())
    assert 0.30 <= top - bottom <= 0.95  # the upper body fills the frame: not a dot, not cut
    first, last = content_rows(out, 0.0, tmp_path)  # and the rendered picture shows it
    assert first is not None and last - first >= 0.30, (first, last)
    assert first > 0.0  # a background row above the head: the head is whole


def test_hands_stay_in_the_preview_over_their_whole_path(render, rig, tmp_path):
    scene = bpy.context.scene
    scene.render.fps, scene.frame_start, scene.frame_end = 20, 1, 12
    scene.render.resolution_x, scene.render.resolution_y = 320, 180
    _swing_arms(rig, ["LeftArm", "RightArm"])
    hands = [o for o in scene.objects if o.type == "MESH"
             and o.parent_type == "BONE" and "Hand" in o.parent_bone]
    head = bpy.data.objects["HeadFaceMesh"]
    big_box = bpy.data.objects["pCube4"]  # the FBX file's 30 m box, hidden in the viewport
    assert hands and big_box.hide_viewport and not big_box.hide_render

    with RenderSpy(watch=["pCube4"]) as spy:
        render.render_preview(bpy.context, tmp_path / "hands.mp4", armature=rig,
                              resolution=(320, 180), audio=False, report=lambda *_: None)
    assert spy.hidden == {"pCube4": True} and not big_box.hide_render
    cam = spy.camera_object(scene)
    for frame in range(1, 13):
        scene.frame_set(frame)
        for obj in hands + [head]:
            uv = _in_view(scene, cam, _mesh_points(obj, stride=3))
            assert uv.min() >= 0.0 and uv.max() <= 1.0, (frame, obj.name, uv.min(axis=0), uv.max(axis=0))


def test_meshes_moved_together_are_framed_as_each_on_its_own(render, rig):
    """character_box transforms the meshes that only follow their object (the GENEA
    character's 53 parts) as one array per frame; a mesh with a modifier goes through its
    evaluated copy, one object at a time. A no-op modifier on every part sends them all the
    second way: the box must be the same, to float64 rounding (coordinates of a few metres,
    a few operations: ~1e-15 m; 1e-9 m allowed)."""
    scene = bpy.context.scene
    scene.frame_start, scene.frame_end = 1, 12
    _swing_arms(rig, ["LeftArm", "RightArm"])
    frames = list(range(1, 13))
    together = render.character_box(bpy.context, rig, frames)
    meshes = render.character_meshes(rig, scene, bpy.context.view_layer)
    assert len(meshes) > 40
    for obj in meshes:
        obj.modifiers.new("no-op", "SMOOTH").factor = 0.0
    one_by_one = render.character_box(bpy.context, rig, frames)
    for a, b in zip(together, one_by_one):
        assert max(abs(x - y) for x, y in zip(a, b)) < 1e-9, (together, one_by_one)
    # The hands moved: the box is not the rest pose's.
    scene.frame_set(1)
    rest = render.character_box(bpy.context, rig, [1])
    assert max(abs(x - y) for x, y in zip(together[1], rest[1])) > 0.01
