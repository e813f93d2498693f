# SPDX-License-Identifier: GPL-3.0-or-later
"""An armature object as plain arrays for the retargeting solver, and the solver's answer back.

The math lives in ``ddcccae_core.motion.retarget`` (numpy only); this module only talks to Blender:

* :func:`check_armature` refuses what cannot be animated, with one clear message: not an
  armature, linked from a library without an override, in Edit Mode (edit bones are not
  written back to the bones until Edit Mode is left).
* :func:`read_rig` reads the rest pose (``Bone.matrix_local``, lengths, parents) and each
  pose bone's rotation mode and current ``matrix_basis`` (kept for every bone not driven).
* :func:`detect_bone_map` picks the preset (bundled + the user's) that maps the most bones;
  :func:`resolve_bone_map` chooses the map generation uses (a named preset, the map edited
  in the Gesture Bone Map panel, else the detected one).
* :func:`solve` runs the solver on an object; :func:`apply_frame` writes one solved frame
  into the pose bones (keys are written by ``addon.keyframes``).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import bpy
import numpy as np

from ..ddcccae_core.motion import bonemap, retarget
from ..ddcccae_core.common.errors import BoneMapError
from . import extension

#: Sub-folder of the extension's user folder that holds the user's bone-map presets.
USER_BONEMAP_DIR = "bonemaps"


def user_bonemap_dir(create: bool = False) -> Path:
    """The user's bone-map folder: ``extension_path_user(<this extension>, "bonemaps")``,
    outside the extension's own (replaceable) folder."""
    return extension.user_folder(USER_BONEMAP_DIR, create=create)


def check_armature(obj) -> None:
    """BoneMapError unless ``obj`` is an armature object whose pose can be written."""
    if obj is None:
        raise BoneMapError("no armature selected: select the character's armature")
    if obj.type != 'ARMATURE':
        raise BoneMapError(f"{obj.name!r} is a {obj.type.lower()} object, not an armature")
    for owner, what in ((obj, "object"), (obj.data, "armature data")):
        lib = getattr(owner, "library", None)
        if lib is not None:
            raise BoneMapError(
                f"armature {obj.name!r}: its {what} is linked from {lib.filepath!r} and cannot be "
                f"animated here; make a library override first (Object > Library Override > Make)")
    if obj.mode == 'EDIT' or obj.data.is_editmode:
        raise BoneMapError(f"armature {obj.name!r} is in Edit Mode: switch to Object or Pose Mode first")


def read_rig(obj) -> retarget.RigRest:
    """The armature's rest pose and current pose as a :class:`retarget.RigRest`
    (armature space, the armature's units)."""
    check_armature(obj)
    bones = obj.data.bones
    names = [b.name for b in bones]
    index = {n: i for i, n in enumerate(names)}
    parents = [index[b.parent.name] if b.parent else -1 for b in bones]
    matrices = np.array([np.array(b.matrix_local) for b in bones]).reshape(-1, 4, 4)
    lengths = np.array([b.length for b in bones])
    pose = obj.pose.bones
    modes = [pose[n].rotation_mode for n in names]
    basis = np.array([np.array(pose[n].matrix_basis) for n in names]).reshape(-1, 4, 4)
    return retarget.RigRest(tuple(names), np.array(parents), matrices, lengths, tuple(modes), basis)


def bone_names(obj) -> list[str]:
    check_armature(obj)
    return [b.name for b in obj.data.bones]


def load_presets(errors: list[str] | None = None) -> list[bonemap.BoneMapPreset]:
    """Bundled presets, then the user's (bad user files reported in ``errors``)."""
    return bonemap.load_presets(user_bonemap_dir(), errors=errors)


def detect_bone_map(obj, presets=None) -> tuple[bonemap.Resolution, list[bonemap.Resolution]]:
    """(best, ranking): the preset mapping the most joints onto ``obj``'s bones, with its
    score and unmapped joints. BoneMapError when no preset matches a single bone."""
    return bonemap.detect(bone_names(obj), load_presets([]) if presets is None else presets)


def _edited_map(obj) -> bonemap.Resolution | None:
    """The map the user edited in the armature's Gesture Bone Map panel, if any."""
    pg = getattr(obj.data, "ddcccae_bonemap", None)  # absent when the add-on is not registered
    mapping = {r.joint: r.bone for r in pg.rows if r.bone} if pg is not None else {}
    if not mapping:
        return None
    preset = bonemap.preset_from_mapping(f"{obj.name} (edited)", mapping)
    res = bonemap.resolve(preset, bone_names(obj), strict=True)  # names missing bones
    mapped = set(res.mapping.values())
    companions = {b: tuple(c) for b, c in json.loads(pg.companions or "{}").items() if b in mapped}
    return dataclasses.replace(res, mapped_parents=pg.mapped_parents, companions=companions)


def resolve_bone_map(obj, preset_name: str = "") -> bonemap.Resolution:
    """The bone map to use on ``obj``: a preset by name or by .json file path; else the map
    edited in the armature's Gesture Bone Map panel; else the best auto-detected preset."""
    if preset_name.lower().endswith(".json"):
        chosen = bonemap.load_preset(bpy.path.abspath(preset_name))
        presets = [chosen]
    else:
        presets = load_presets([])
        if not preset_name:
            return _edited_map(obj) or detect_bone_map(obj, presets)[0]
        chosen = next((p for p in presets if p.name == preset_name), None)
    if chosen is None:
        raise BoneMapError(f"no bone map preset named '{preset_name}' "
                           f"(have: {', '.join(p.name for p in presets)})")
    resolution = bonemap.resolve(chosen, bone_names(obj))
    if not resolution.mapping:
        raise BoneMapError(f"bone map '{preset_name}' maps no bone of armature '{obj.name}'")
    return resolution


def prepare_rig(obj, resolution: bonemap.Resolution) -> list[str]:
    """Set the pose-bone custom properties the preset asks for before solving (a control
    rig's FK switches, e.g. Rigify's ``IK_FK``); returns ``"bone[prop] = value"`` for each one
    changed. Only properties that already exist on the bone are touched."""
    check_armature(obj)
    changed = []
    for bone, values in resolution.pose_properties.items():
        pb = obj.pose.bones.get(bone)
        if pb is None:
            continue
        for prop, value in values.items():
            if prop in pb.keys() and pb[prop] != value:
                pb[prop] = type(pb[prop])(value) if isinstance(pb[prop], (int, float)) else value
                changed.append(f"{bone}[{prop!r}] = {value:g}")
    return changed


def solve(obj, positions, bone_map: dict[str, str] | None = None, *,
          resolution: bonemap.Resolution | None = None, **kw) -> retarget.RetargetResult:
    """Solve ``(T, 45, 3)`` model-space positions onto ``obj``.

    The map: ``bone_map`` if given (a plain joint -> bone dict), else ``resolution`` (a
    preset applied to this armature: its map, ``mapped_parents``, companions, and its pose
    properties set first with :func:`prepare_rig`), else the auto-detected preset's.
    Other keywords go to :func:`retarget.solve` (``model_axes``, ``mapped_parents``,
    ``companions``).
    """
    rig = read_rig(obj)  # checks the object before anything is changed
    if bone_map is None:
        res = resolution if resolution is not None else detect_bone_map(obj)[0]
        bone_map = res.mapping
        kw.setdefault("mapped_parents", res.mapped_parents)
        kw.setdefault("companions", res.companions)
        if prepare_rig(obj, res):
            bpy.context.view_layer.update()
    return retarget.solve(positions, rig, bone_map, **kw)


def apply_frame(obj, result: retarget.RetargetResult, frame: int) -> None:
    """Write frame ``frame`` (an index into the result) into the driven pose bones, in each
    bone's own rotation mode. Bones that are not driven are not touched."""
    check_armature(obj)
    pose = obj.pose.bones
    names = result.driven_names()
    # Check everything first, so that a refusal leaves the pose as it was.
    absent = [n for n in names if n not in pose]
    if absent:
        raise BoneMapError(f"armature {obj.name!r} has no bones {', '.join(map(repr, absent))}; solve again")
    changed = [n for n in names if pose[n].rotation_mode != result.rotation_modes[result.names.index(n)]]
    if changed:
        raise BoneMapError(f"bones changed rotation mode since the solve: {', '.join(changed)}; solve again")
    if not 0 <= frame < len(result.quaternions):
        raise BoneMapError(f"frame {frame} is outside the solved {len(result.quaternions)} frames")
    for name in names:
        kind, values = result.channel(name)
        setattr(pose[name], kind, tuple(float(v) for v in values[frame]))
