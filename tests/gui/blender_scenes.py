"""The .blend files the real-window cases open, made in the root's ``blender -b`` (set-up only).

    blender -b --factory-startup --python blender_scenes.py -- KIND OUT.blend [AUDIO]

KIND is one of the kinds below. Every file has the factory Layout workspace with the 3D View's
sidebar shown (its tab is left for the test to click); the character is imported with
Blender's own importers and its armature is active; a sound strip (AUDIO) starts at frame 1
and is the active strip unless the kind says otherwise.
"""

import sys

import bpy

ARGS = sys.argv[sys.argv.index("--") + 1:]
KIND, OUT = ARGS[0], ARGS[1]
AUDIO = ARGS[2] if len(ARGS) > 2 else ""
GENEA = "/gui/data/genea2020_gesturer.fbx"
POSE_BONE, POSE_FRAME = "RightArm", 20  # kind "pose": this bone selected in Pose Mode at this frame
PREVIEW_RANGE = (30, 50)  # kind "preview": the scene's preview range
ROBOT = "/gui/data/RobotExpressive.glb"


def clear():
    for obj in list(bpy.data.objects):
        bpy.data.objects.remove(obj)


def import_rig(path):
    if path.endswith(".fbx"):
        bpy.ops.import_scene.fbx(filepath=path)
    else:
        bpy.ops.import_scene.gltf(filepath=path)
    arm = next(o for o in bpy.context.scene.objects if o.type == 'ARMATURE')
    arm.animation_data_clear()  # the glTF robot comes with its own clips; start from none
    for obj in bpy.context.scene.objects:
        obj.select_set(obj == arm)
    bpy.context.view_layer.objects.active = arm
    return arm


def strips(scene):
    editor = scene.sequence_editor_create()
    return editor.sequences if hasattr(editor, "sequences") else editor.strips


def add_sound(scene, path, name="speech", channel=1, active=True):
    strip = strips(scene).new_sound(name, path, channel, 1)
    if active:
        scene.sequence_editor.active_strip = strip
    scene.frame_end = max(scene.frame_end, int(strip.frame_final_end))
    return strip


def no_map_rig():
    """An armature whose three bones match no joint of the model (names and chain)."""
    arm_data = bpy.data.armatures.new("Crane")
    arm = bpy.data.objects.new("Crane", arm_data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode='EDIT')
    prev = None
    for i, name in enumerate(("mast", "jib", "hook")):
        bone = arm_data.edit_bones.new(name)
        bone.head = (0, 0, i)
        bone.tail = (0, 0, i + 1)
        bone.parent = prev
        prev = bone
    bpy.ops.object.mode_set(mode='OBJECT')
    arm.select_set(True)
    return arm


def show_sidebars(editor_type='VIEW_3D'):
    """The main area shows ``editor_type`` with its sidebar (N panel) open."""
    screen = bpy.data.screens["Layout"]
    area = max(screen.areas, key=lambda a: a.width * a.height)
    area.type = editor_type
    area.spaces.active.show_region_ui = True


scene = bpy.context.scene
clear()
if KIND in ("genea", "long", "muted", "two_strips", "sequencer", "library", "pose", "preview"):
    import_rig(GENEA)
    add_sound(scene, AUDIO, active=KIND != "two_strips")
    if KIND == "muted":
        scene.sequence_editor.active_strip.mute = True
    if KIND == "two_strips":
        add_sound(scene, AUDIO, name="speech 2", channel=2, active=False)
        scene.sequence_editor.active_strip = None
    if KIND == "preview":  # Regenerate Range's default: the preview range
        scene.use_preview_range = True
        scene.frame_preview_start, scene.frame_preview_end = PREVIEW_RANGE
elif KIND == "dialogue":  # two characters, each with a strip of its name (Scene > Fill pairs them)
    for name, x in (("Alice", -1.0), ("Bob", 1.0)):
        known = set(bpy.data.objects)
        bpy.ops.import_scene.fbx(filepath=GENEA)
        arm = next(o for o in bpy.data.objects if o not in known and o.type == 'ARMATURE')
        arm.name, arm.location.x = name, x
        add_sound(scene, AUDIO, name=name, channel=1 if name == "Alice" else 2)
    bpy.context.view_layer.objects.active = arm
elif KIND == "robot":
    import_rig(ROBOT)
    add_sound(scene, AUDIO)
elif KIND == "no_strip":
    import_rig(GENEA)
elif KIND == "not_armature":
    import_rig(GENEA)
    add_sound(scene, AUDIO)
    bpy.ops.mesh.primitive_cube_add(location=(2, 0, 1))  # the active object: a mesh
elif KIND == "no_map":
    no_map_rig()
    add_sound(scene, AUDIO)
else:
    sys.exit(f"blender_scenes.py: unknown kind {KIND!r}")
scene.frame_start = 1
scene.frame_current = 1
if KIND == "pose":
    arm = bpy.context.view_layer.objects.active
    bpy.ops.object.mode_set(mode='POSE')
    for bone in arm.data.bones:
        bone.select = bone.name == POSE_BONE
    arm.data.bones.active = arm.data.bones[POSE_BONE]
    scene.frame_current = POSE_FRAME
show_sidebars('SEQUENCE_EDITOR' if KIND == "sequencer" else 'VIEW_3D')
bpy.ops.wm.save_as_mainfile(filepath=OUT)
print(f"made {KIND} -> {OUT}")
