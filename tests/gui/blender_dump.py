"""What a saved .blend holds for the gui cases, as JSON (run by the root's ``blender -b``).

    blender -b FILE.blend --python blender_dump.py -- OUT.json

Per armature: its action, the action's F-curves with every key (frame, value, interpolation,
keyframe type) and the pose (rotation of every pose bone); the selected bones; the scene's actions, frame range, current frame and
preview range (None when not used).
Floats are written as Python writes them (exact), so "exactly as before" compares equal.
"""

import json
import sys

import bpy

OUT = sys.argv[sys.argv.index("--") + 1]


def fcurves(action):
    if action is None:
        return []
    curves = list(getattr(action, "fcurves", []) or [])
    if not curves and hasattr(action, "layers"):  # layered actions (slots)
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    curves.extend(bag.fcurves)
    return [{"path": fc.data_path, "index": fc.array_index,
             "keys": [[k.co[0], k.co[1], k.interpolation, k.type] for k in fc.keyframe_points]}
            for fc in curves]


def pose(obj):
    out = {}
    for pb in obj.pose.bones:
        rot = pb.rotation_quaternion if pb.rotation_mode == 'QUATERNION' else pb.rotation_euler
        out[pb.name] = [pb.rotation_mode, list(rot), list(pb.location)]
    return out


scene = bpy.context.scene
state = {"actions": sorted(a.name for a in bpy.data.actions), "frame_start": scene.frame_start,
         "frame_end": scene.frame_end, "frame_current": scene.frame_current,
         "preview_range": ([scene.frame_preview_start, scene.frame_preview_end] if scene.use_preview_range
                           else None), "armatures": {}}
for obj in bpy.data.objects:
    if obj.type != 'ARMATURE':
        continue
    action = obj.animation_data.action if obj.animation_data else None
    state["armatures"][obj.name] = {"action": action.name if action else None,
                                    "fcurves": fcurves(action), "pose": pose(obj),
                                    "selected_bones": sorted(b.name for b in obj.data.bones if b.select)}
with open(OUT, "w", encoding="utf-8") as f:
    json.dump(state, f)
