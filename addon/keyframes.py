# SPDX-License-Identifier: GPL-3.0-or-later
"""Write bone rotations into a new Action, fast: one ``keyframe_points.add`` + ``foreach_set``
per F-curve, never a per-key Python loop (hundreds of times faster than ``keyframe_insert``, see
bench/bench_keyframes.py and docs/blender.md).

Rotations are pose-bone local rotations (``PoseBone.rotation_*``: relative to the bone's rest
pose, in the bone's own axes), one row per key frame.
"""

from __future__ import annotations

import numpy as np

import bpy

from ..ddcccae_core.motion import rotations
from ..ddcccae_core.common.errors import BoneMapError, GestureError
from . import armature, compat

INTERPOLATIONS = ("CONSTANT", "LINEAR", "BEZIER")


def write_rotation_keys(obj: bpy.types.Object, action_name: str, bone_names, frames, rotations, *,
                        keep_previous: str = "NLA", interpolation: str = "LINEAR",
                        progress=None) -> bpy.types.Action:
    """Key ``rotations`` of ``bone_names`` at ``frames`` into a NEW Action assigned to ``obj``.

    obj: an armature object (pose mode or object mode; not edit mode).
    action_name: name of the new Action (Blender appends .001 … if taken).
    bone_names: B pose-bone names, unique; only these bones get F-curves.
    frames: (T,) float, strictly increasing scene frames (sub-frames allowed).
    rotations: (T, B, 4) unit quaternions (w, x, y, z), or (T, B, 3) Euler angles in radians
        in each bone's own Euler order. Each bone is keyed in its ``rotation_mode``:
        quaternions become ``rotation_quaternion`` (signs made continuous, so interpolation
        takes the short way), ``rotation_euler`` (continuous angles in the bone's order,
        ``rotations.continuous_euler``) or ``rotation_axis_angle``. Euler input needs every
        bone in an Euler mode.
    keep_previous: what happens to the object's current action: ``"NLA"`` pushes it into a
        new NLA track (still playing under the new one for bones the new action does not
        key), ``"FAKE_USER"`` unassigns it and gives it a fake user so it is saved.
    interpolation: of every key: ``"LINEAR"`` (dense per-frame keys), ``"BEZIER"``, ``"CONSTANT"``.
    progress: optional callback, called with the fraction done (0..1] after each bone.

    Returns the new Action, assigned through an action slot on Blender 4.4+.
    Raises BoneMapError for a bone the armature lacks or an armature that cannot be keyed
    (edit mode, linked from a library), GestureError for bad arrays/options; nothing has
    changed when it raises.
    """
    bones, frames, channels = check_rotation_keys(obj, bone_names, frames, rotations,
                                                  keep_previous=keep_previous, interpolation=interpolation)
    _keep_previous_action(obj, keep_previous)
    action = bpy.data.actions.new(action_name)
    slot = compat.assign_action(obj, action)
    interp_value = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items[interpolation].value
    co = np.empty((len(frames), 2), dtype=np.float32)  # (frame, value) pairs, reused per F-curve
    co[:, 0] = frames
    interp = np.full(len(frames), interp_value, dtype=np.int32)
    for done, (bone, (prop, values)) in enumerate(zip(bones, channels), start=1):
        data_path = f'pose.bones["{bpy.utils.escape_identifier(bone.name)}"].{prop}'
        for index in range(values.shape[1]):
            fcurve = compat.new_fcurve(action, slot, data_path, index, bone.name)
            points = fcurve.keyframe_points
            points.add(len(frames))
            co[:, 1] = values[:, index]
            points.foreach_set("co", co.ravel())
            points.foreach_set("interpolation", interp)
            fcurve.update()  # sorts and computes the auto-clamped handles
        if progress is not None:
            progress(done / len(bones))
    return action


def check_rotation_keys(obj: bpy.types.Object, bone_names, frames, rotations, *,
                        keep_previous: str = "NLA", interpolation: str = "LINEAR") -> tuple:
    """Every check :func:`write_rotation_keys` makes (same arguments, same errors), changing
    nothing, so several armatures can be checked before any is keyed. Returns ``(pose bones,
    frames (T,) float64, [(property name, (T, C) values)] per bone)``."""
    bones = _check_bones(obj, bone_names)
    frames = _check_frames(frames)
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.ndim != 3 or rotations.shape[:2] != (len(frames), len(bones)) \
            or rotations.shape[2] not in (3, 4):
        raise GestureError(f"rotations for {obj.name!r} must be (T={len(frames)}, B={len(bones)}, 4) "
                           f"quaternions or (T, B, 3) Euler angles, got shape {rotations.shape}")
    if not np.isfinite(rotations).all():
        t, b = np.argwhere(~np.isfinite(rotations).all(axis=2))[0]
        raise GestureError(f"rotation of bone {bones[b].name!r} at frame {frames[t]:g} is not finite")
    if keep_previous not in ("NLA", "FAKE_USER"):
        raise GestureError(f"keep_previous must be 'NLA' or 'FAKE_USER', not {keep_previous!r}")
    if interpolation not in INTERPOLATIONS:
        raise GestureError(f"interpolation must be one of {INTERPOLATIONS}, not {interpolation!r}")
    anim = obj.animation_data
    if anim is not None and anim.action is not None and anim.use_tweak_mode:
        raise GestureError(f"armature {obj.name!r} is in NLA tweak mode; leave it to write keys")
    return bones, frames, [_bone_channels(bone, rotations[:, i]) for i, bone in enumerate(bones)]


def _check_bones(obj, bone_names) -> list:
    armature.check_armature(obj)  # an armature object that can be animated here
    names = list(bone_names)
    if not names:
        raise BoneMapError(f"no bones to key on armature {obj.name!r}")
    if len(set(names)) != len(names):
        dupes = sorted({n for n in names if names.count(n) > 1})
        raise BoneMapError(f"bones listed twice for armature {obj.name!r}: {dupes}")
    missing = [n for n in names if n not in obj.pose.bones]
    if missing:
        raise BoneMapError(f"armature {obj.name!r} has no bone(s) {missing}")
    return [obj.pose.bones[n] for n in names]


def _check_frames(frames) -> np.ndarray:
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 1 or len(frames) == 0:
        raise GestureError(f"frames must be a non-empty (T,) array, got shape {frames.shape}")
    if not np.isfinite(frames).all():
        raise GestureError(f"frame {frames[~np.isfinite(frames)][0]} is not finite")
    steps = np.diff(frames)
    if (steps <= 0).any():
        i = int(np.argmax(steps <= 0))
        raise GestureError(f"frames must increase: frame {frames[i + 1]:g} follows {frames[i]:g}")
    return frames


def _keep_previous_action(obj, keep_previous: str) -> None:
    anim = obj.animation_data
    if anim is None or anim.action is None:
        return
    if anim.use_tweak_mode:
        raise GestureError(f"armature {obj.name!r} is in NLA tweak mode; leave it to write keys")
    previous = anim.action
    if keep_previous == "NLA":
        compat.push_action_to_nla(obj)
    else:
        previous.use_fake_user = True
        anim.action = None


def _bone_channels(bone, rotation: np.ndarray) -> tuple[str, np.ndarray]:
    """(property name, (T, C) values) for one bone from its (T, 3|4) rotations."""
    mode = bone.rotation_mode
    if rotation.shape[1] == 3:
        if mode not in rotations.EULER_ORDERS:
            raise GestureError(f"Euler angles given for bone {bone.name!r}, whose rotation mode is "
                               f"{mode}: pass quaternions (T, B, 4) instead")
        return "rotation_euler", rotation
    norms = np.linalg.norm(rotation, axis=1)
    if (norms < 1e-8).any():
        raise GestureError(f"zero quaternion for bone {bone.name!r} at row {int(np.argmax(norms < 1e-8))}")
    quat = rotations.make_continuous(rotation / norms[:, None])
    if mode == 'QUATERNION':
        return "rotation_quaternion", quat
    if mode == 'AXIS_ANGLE':
        return "rotation_axis_angle", rotations.quat_to_axis_angle(quat)
    return "rotation_euler", rotations.continuous_euler(rotations.quat_to_matrix(quat), mode)
