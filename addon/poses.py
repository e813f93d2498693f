# SPDX-License-Identifier: GPL-3.0-or-later
"""Keep Keyed Poses: the animator's keys in the armature's action, read before Generate.

A key of any type but ``GENERATED``, on a whole frame, on the rotation channel of a mapped
bone is a pose to keep (``ddcccae_core.matching.poses`` has the maths). A key at a fractional
frame is no pose: importers write them where a file's sample times fall between the scene's
frames (a glTF key at 0.0533 s is frame 1.6 at 30 fps); they stay in the previous action,
which Generate keeps, and are reported (docs/blender.md, "Keep Keyed Poses"). :func:`read_poses` reads them and checks them
(nothing is changed); the :class:`KeyedPoses` it returns then

* gives the matching search the keyed moments (:meth:`KeyedPoses.targets`: the keyed pose
  through the rig -> 45 positions path libraries from actions use, ``library_build``),
* bends the solved rotations through the poses (:meth:`KeyedPoses.apply`),
* and, once the new action is written, puts the animator's keys back exactly as they were
  (value, type, handles, interpolation) and copies every F-curve Generate does not write
  (unmapped bones, location and scale keys) unchanged (:meth:`KeyedPoses.write`).

Keys on bones the map leaves out (or the Bones option excludes) are not driven: they are
copied as they are and reported.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import bpy
import numpy as np

from ..ddcccae_core.common.errors import GestureError, LibraryError
from ..ddcccae_core.matching import poses as core
from ..ddcccae_core.motion import proportions, rotations
from . import compat, keyframes

_BONE_PATH = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]\.(\w+)$')
#: The rotation property each rotation mode keys.
_PROPERTY = {"QUATERNION": "rotation_quaternion", "AXIS_ANGLE": "rotation_axis_angle"}
#: Keyframe attributes copied when a key is put back or an F-curve copied.
_PAIRS = ("co", "handle_left", "handle_right")
_ENUMS = ("interpolation", "type", "easing", "handle_left_type", "handle_right_type")
_FLOATS = ("back", "amplitude", "period")
#: A key this close to a whole frame (frames) is on it: float32 frames of imported keys.
WHOLE_FRAME = 1e-4


def rotation_property(pose_bone) -> str:
    return _PROPERTY.get(pose_bone.rotation_mode, "rotation_euler")


def generated_type() -> int:
    """The enum value of the keyframe type the generator writes (``keyframes.KEY_TYPE``)."""
    return bpy.types.Keyframe.bl_rna.properties["type"].enum_items[keyframes.KEY_TYPE].value


def _bone_of(data_path: str):
    m = _BONE_PATH.match(data_path)
    if not m:
        return None, None
    return m.group(1).replace('\\"', '"').replace("\\\\", "\\"), m.group(2)


def read_points(fc) -> dict:
    """Every copied attribute of an F-curve's keys, as arrays (``foreach_get``)."""
    pts = fc.keyframe_points
    n = len(pts)
    out = {}
    for name in _PAIRS:
        buf = np.empty(2 * n, np.float32)
        pts.foreach_get(name, buf)
        out[name] = buf.reshape(n, 2)
    for name in _ENUMS:
        buf = np.empty(n, np.int32)
        pts.foreach_get(name, buf)
        out[name] = buf
    for name in _FLOATS:
        buf = np.empty(n, np.float32)
        pts.foreach_get(name, buf)
        out[name] = buf
    return out


def set_points(fc, data: dict) -> None:
    pts = fc.keyframe_points
    for name in _PAIRS:
        pts.foreach_set(name, np.ascontiguousarray(data[name], np.float32).ravel())
    for name in _ENUMS + _FLOATS:
        pts.foreach_set(name, data[name])


def to_quat(mode: str, values: np.ndarray) -> np.ndarray:
    """``(K, C)`` channel values of a bone in rotation ``mode`` -> ``(K, 4)`` unit quaternions."""
    v = np.asarray(values, np.float64)
    if mode == "QUATERNION":
        n = np.linalg.norm(v, axis=1, keepdims=True)
        if (n < 1e-8).any():
            raise GestureError("a keyed quaternion is zero")
        return v / n
    if mode == "AXIS_ANGLE":
        axis = v[:, 1:]
        n = np.linalg.norm(axis, axis=1)
        axis = np.where(n[:, None] > 1e-12, axis / np.maximum(n, 1e-12)[:, None], [0.0, 1.0, 0.0])
        return rotations.quat_from_axis_angle(axis, v[:, 0])
    return rotations.matrix_to_quat(rotations.euler_to_matrix(v, mode))


@dataclass
class KeyedPoses:
    """The poses of one armature's action (see the module doc).

    spans: mapped bone name -> its :class:`core.Span` list (scene frames); keys: (data path,
    index) -> the pose keys of that F-curve as attribute arrays (put back exactly);
    undriven: bone name -> frames of its pose keys (bones Generate does not key); action:
    the action they were read from; fcurves: every F-curve of it (copied unless rewritten).
    """

    armature: object
    action: object
    spans: dict
    keys: dict
    undriven: dict
    fcurves: list = field(default_factory=list)
    ignored: list = field(default_factory=list)
    windows: object = None  # core.WindowChoice, once applied
    columns: dict = field(default_factory=dict)  # bone name -> its column in the keys
    copied: set = field(default_factory=set)  # (data path, index) of the F-curves write() copied
    unsampled: str = ""  # why the keyed poses could not guide the search, if they could not
    fractional: dict = field(default_factory=dict)  # bone name -> frames of its keys between frames

    @property
    def count(self) -> int:
        return sum(len(s) for s in self.spans.values())

    def frames(self) -> np.ndarray:
        return np.unique([f for spans in self.spans.values() for s in spans for f in (s.first, s.last)])

    # ---------------------------------------------------------------- the search
    def targets(self, context, *, start_frame: float, fps: float, n_frames: int, library, bone_map: dict,
                joint_of_bone: dict) -> core.PoseTargets | None:
        """The keyed moments for the matching search (20 fps output frames, library units),
        or None when none falls inside the ``n_frames`` (20 fps) generated from start_frame."""
        from . import library_build

        frames = self.frames()
        t20 = np.round((frames - start_frame) / fps * 20.0).astype(np.int64)
        inside = (t20 >= 0) & (t20 < n_frames)
        if not inside.any() or library is None:
            return None
        frames, t20 = frames[inside], t20[inside]
        try:
            pos = library_build.sample_frames(context, self.armature, self.action, frames, bone_map=bone_map)
        except LibraryError as err:  # a rig the library path cannot sample (one arm mapped...)
            self.unsampled = str(err)  # the poses are still kept by the blend, the search is not pulled
            return None
        lib_lengths = library.bone_lengths if library.bone_lengths is not None else \
            proportions.bone_lengths(library.positions)
        pos = proportions.reproportion(pos, lib_lengths)
        mask = np.zeros((len(frames), pos.shape[1]), bool)
        lib_mask = np.asarray(library.joint_mask, bool)
        for k, f in enumerate(frames):
            joints = [joint_of_bone[b] for b, spans in self.spans.items()
                      if any(s.first <= f <= s.last for s in spans) and b in joint_of_bone]
            mask[k] = core.below(joints) & lib_mask
        keep = mask.any(axis=1)
        if not keep.any():
            return None
        return core.PoseTargets(t20[keep], pos[keep].astype(np.float32), mask[keep],
                                core.arm_length(library.positions))

    def limit(self, positions20: np.ndarray, *, start_frame: float, fps: float, library) -> np.ndarray:
        """The generated 20 fps motion with every joint at most the library's p99 speed around
        the poses (1.2 s, the longest window, plus 0.5 s either side; ``core.limit_near``)."""
        spans = [((s.first - start_frame) * 20.0 / fps, (s.last - start_frame) * 20.0 / fps)
                 for spans in self.spans.values() for s in spans]
        vmax = speed_bound(library) * core.arm_length(library.positions) / 20.0  # units per 20 fps frame
        margin = int(np.ceil((core.WINDOWS_S[-1] + 0.5) * 20.0))
        return core.limit_near(positions20, [(np.floor(a), np.ceil(b)) for a, b in spans], vmax, margin)

    # ---------------------------------------------------------------- the rotations
    def apply(self, keys: tuple, *, target, library, fps: float, report=print) -> tuple:
        """Solved keys ``(bones, frames, quats)`` -> the same with the poses kept (the
        windows chosen by :func:`core.choose_windows`); poses outside the frames are
        ignored and reported."""
        bones, frames, quats = keys
        col = {b: i for i, b in enumerate(bones)}
        lo, hi = float(frames[0]), float(frames[-1])
        poses = {}
        for bone, spans in self.spans.items():
            kept = [s for s in spans if s.first >= lo - 1e-6 and s.last <= hi + 1e-6]
            for s in spans:
                if s not in kept:
                    self.ignored.append((bone, s.first))
            if kept and bone in col:
                poses[col[bone]] = kept
                self.columns[bone] = col[bone]
        if self.ignored:
            listed = ", ".join(f"{b} at {f:g}" for b, f in self.ignored[:6])
            report(f"{len(self.ignored)} keyed pose(s) lie outside the generated frames {lo:g}-{hi:g} "
                   f"and are ignored: {listed}{' …' if len(self.ignored) > 6 else ''}")
        if not poses:
            return keys
        rig, bone_map = target.rig, target.resolution.mapping
        lib = library
        positions, arm = library_positions(rig, bone_map, bones, lib)
        bound = speed_bound(lib)
        mapped = np.array([j in bone_map for j in core.JOINTS])
        bound = np.where(mapped, bound, np.inf)
        choice = core.choose_windows(frames, quats, poses, fps=fps, bound=bound, positions_of=positions, arm=arm)
        self.windows = choice
        if choice.too_close:
            pairs = [f"'{bones[b]}' at frames {a:g} and {c:g} ({ratio:.1f}x)" for b, a, c, ratio in choice.too_close]
            report(f"keyed poses closer than the rig can move at capture speed (the library's "
                   f"{core.SPEED_PERCENTILE:g}th percentile joint speed): {'; '.join(pairs[:6])}"
                   f"{f' and {len(pairs) - 6} more' if len(pairs) > 6 else ''}: both are kept, the move "
                   "between them is faster")
        return bones, frames, choice.quats

    def keep_frames(self, frames) -> dict | None:
        """``{bone: frames}``: the first and last frame of every applied pose, those among
        ``frames`` (scene frames of the keys), for ``keyframes.write_rotation_keys(keep_frames=)``:
        with Simplify, a key lands on each pose and at both ends of each hold."""
        out = {}
        for bone in self.columns:
            fr = np.array(sorted({f for s in self.spans[bone] for f in (s.first, s.last)}), np.float64)
            fr = fr[np.isin(fr, np.asarray(frames, np.float64))]
            if len(fr):
                out[bone] = fr
        return out or None

    # ---------------------------------------------------------------- the new action
    def write(self, action, armature) -> int:
        """Put the pose keys back into the new ``action`` exactly and copy the F-curves it
        does not have; returns how many keys were put back."""
        slot = compat.slot_for(armature, action)
        have = {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(action, slot)}
        put = 0
        for (path, index), data in self.keys.items():
            fc = have.get((path, index))
            if fc is None:
                continue
            pts = read_points(fc)
            frames = pts["co"][:, 0]
            if path.endswith(".rotation_euler"):
                _same_turn(pts, data)
            ends = {float(frames[0]): (pts["handle_left"][0].copy(), pts["handle_right"][0].copy()),
                    float(frames[-1]): (pts["handle_left"][-1].copy(), pts["handle_right"][-1].copy())}
            for k in range(len(data["co"])):
                f = data["co"][k, 0]
                hit = np.nonzero(frames == f)[0]
                if len(hit) == 0:
                    fc.keyframe_points.insert(float(f), float(data["co"][k, 1]), options={'FAST'})
                    pts = read_points(fc)
                    frames = pts["co"][:, 0]
                    hit = np.nonzero(frames == f)[0]
                i = int(hit[0])
                for name in pts:
                    pts[name][i] = data[name][k]
                put += 1
            set_points(fc, pts)
            fc.update()
            _keep_end_handles(fc, ends, data["co"][:, 0])
        for fc in self.fcurves:
            if (fc.data_path, fc.array_index) in have:
                continue
            bone, _prop = _bone_of(fc.data_path)
            new = compat.new_fcurve(action, slot, fc.data_path, fc.array_index, bone or "Object")
            self.copied.add((fc.data_path, fc.array_index))
            new.keyframe_points.add(len(fc.keyframe_points))
            set_points(new, read_points(fc))
            new.extrapolation = fc.extrapolation
            new.update()
        return put


def _keep_end_handles(fc, ends: dict, put_back) -> None:
    """A pose key put back before the first (after the last) generated key would make that
    key an inner one, and Blender would turn its auto-clamped handles towards the pose,
    bending the take's first (last) stretch away from the motion Simplify checked: the
    generated key keeps the flat handles it had as the curve's end (type FREE). ``ends``:
    frame -> (left, right) handle of the generated end keys before the poses were put back."""
    lo, hi = min(ends), max(ends)
    if not ((put_back < lo).any() or (put_back > hi).any()):
        return
    changed = False
    for k in fc.keyframe_points:
        frame = float(k.co[0])
        if frame in ends and ((frame == lo and (put_back < lo).any()) or (frame == hi and (put_back > hi).any())):
            if k.type != keyframes.KEY_TYPE:
                continue  # the animator's key at the end: theirs as it was
            k.handle_left_type = k.handle_right_type = 'FREE'
            k.handle_left, k.handle_right = ends[frame]
            changed = True
    if changed:
        fc.update()


def _same_turn(pts: dict, data: dict) -> None:
    """Euler angles equal modulo 360° are one rotation, but Blender interpolates the numbers:
    the generated keys of a channel (``pts``, in place) are turned by the whole turns that put
    them on the animator's first pose key there (``data``), so the curve does not spin into it."""
    generated = pts["type"] == generated_type()
    for k in range(len(data["co"])):
        hit = np.nonzero((pts["co"][:, 0] == data["co"][k, 0]) & generated)[0]
        if len(hit):
            turn = np.float32(2 * np.pi * np.round((data["co"][k, 1] - pts["co"][hit[0], 1]) / (2 * np.pi)))
            if turn:
                for name in ("co", "handle_left", "handle_right"):
                    pts[name][generated, 1] += turn
            return


def library_positions(rig, bone_map: dict, bones, lib):
    """``(positions_of, arm)``: rotations ``(T, B, 4)`` of ``bones`` -> the rig's joint
    positions by forward kinematics, re-proportioned to the library's bone lengths (so a
    joint's speed compares with the same joint's in the capture whatever the rig's
    proportions), and the library's arm length, the unit of speeds."""
    lengths = lib.bone_lengths if lib.bone_lengths is not None else proportions.bone_lengths(lib.positions)

    def positions_of(quats):
        return proportions.reproportion(core.joint_positions(rig, bone_map, bones, quats), lengths)

    return positions_of, core.arm_length(lib.positions)


_BOUND: dict = {}


def speed_bound(lib) -> np.ndarray:
    """``core.speed_bound`` of a motion library (its gesturing frames), kept for the last
    library object (``library_files`` keeps the library itself)."""
    key = id(lib.positions)
    if key not in _BOUND:
        _BOUND.clear()
        _BOUND[key] = (lib.positions, core.speed_bound(lib.positions, lib.clip_starts, lib.joint_mask,
                                                       idle_frames(lib)))
    return _BOUND[key][1]


def idle_frames(lib) -> np.ndarray | None:
    sources = (lib.manifest or {}).get("sources")
    starts = np.asarray(lib.clip_starts)
    if not isinstance(sources, list) or len(sources) != len(starts) - 1:
        return None
    idle = np.array([isinstance(s, dict) and s.get("idle") is True for s in sources], bool)
    return np.repeat(idle, np.diff(starts))


def read_poses(armature, driven: set[str]) -> KeyedPoses | None:
    """The poses keyed in ``armature``'s current action on the bones in ``driven`` (the
    bones Generate keys), or None when the action has no key but generated ones (or there
    is no action). Reads only."""
    anim = armature.animation_data
    action = anim.action if anim is not None else None
    if action is None:
        return None
    slot = compat.slot_for(armature, action)
    fcurves = compat.action_fcurves(action, slot)
    gen = generated_type()
    frames_of: dict[str, set] = {}
    fractional: dict[str, set] = {}
    undriven: dict[str, list] = {}
    curves: dict[tuple, object] = {}
    for fc in fcurves:
        bone, prop = _bone_of(fc.data_path)
        if bone is None or bone not in armature.pose.bones or not len(fc.keyframe_points):
            continue
        types = np.empty(len(fc.keyframe_points), np.int32)
        fc.keyframe_points.foreach_get("type", types)
        if (types == gen).all():
            continue  # generated keys only (read first: a dense generated curve is long)
        pts = read_points(fc)
        mine = pts["type"] != gen
        if not mine.any():
            continue
        if bone in driven and prop == rotation_property(armature.pose.bones[bone]):
            x = pts["co"][:, 0].astype(np.float64)
            between = mine & (np.abs(x - np.round(x)) > WHOLE_FRAME)
            if between.any():
                fractional.setdefault(bone, set()).update(x[between].tolist())
                mine &= ~between
            if not mine.any():
                continue
        if bone not in driven:
            undriven.setdefault(bone, []).extend(pts["co"][mine, 0].tolist())
            continue
        if prop != rotation_property(armature.pose.bones[bone]):
            continue  # location / scale keys, or a rotation mode the bone does not use: copied
        frames_of.setdefault(bone, set()).update(pts["co"][mine, 0].tolist())
        curves[(fc.data_path, fc.array_index)] = (fc, pts, mine)
    spans, keys = {}, {}
    for bone, frames in frames_of.items():
        pb = armature.pose.bones[bone]
        prop = rotation_property(pb)
        frames = np.array(sorted(frames), np.float64)
        default = np.array(getattr(pb, prop), np.float64)
        values = np.empty((len(frames), len(default)))
        path = f'pose.bones["{bpy.utils.escape_identifier(bone)}"].{prop}'
        for c in range(len(default)):
            fc, pts, mine = curves.get((path, c), (None, None, None))
            if fc is None:
                values[:, c] = default[c]
                continue
            values[:, c] = [fc.evaluate(float(f)) for f in frames]
            keys[(path, c)] = {k: v[mine] for k, v in pts.items()}
        spans[bone] = core.spans_of(frames, to_quat(pb.rotation_mode, values))
    if not spans and not undriven and not fractional:
        return None
    for bone in undriven:
        undriven[bone] = sorted(set(undriven[bone]))
    return KeyedPoses(armature, action, spans, keys, undriven, fcurves,
                      fractional={b: sorted(f) for b, f in fractional.items()})


def key_pose(armature, bone_names, frame: float, keytype: str = "KEYFRAME") -> int:
    """Key the current rotation of ``bone_names`` at ``frame`` as a pose to keep: a key of
    the type ``keytype`` (KEYFRAME, EXTREME, BREAKDOWN, MOVING_HOLD or JITTER), also where a
    generated key is (Blender keeps the type of a key it replaces, so keying over a
    generated action with I leaves a GENERATED key, which Generate does not keep). Returns
    how many keys were written."""
    if keytype == "GENERATED" or keytype not in bpy.types.Keyframe.bl_rna.properties["type"].enum_items:
        raise GestureError(f"a pose key cannot be of the type {keytype!r}")
    names = list(bone_names)
    if not names:
        raise GestureError("no bone to key: select the bones of the pose (Pose Mode)")
    missing = [n for n in names if n not in armature.pose.bones]
    if missing:
        raise GestureError(f"armature '{armature.name}' has no bone(s) {missing}")
    done = 0
    for name in names:
        pb = armature.pose.bones[name]
        prop = rotation_property(pb)
        pb.keyframe_insert(prop, frame=frame)
        path = f'pose.bones["{bpy.utils.escape_identifier(name)}"].{prop}'
        action = armature.animation_data.action
        for fc in compat.action_fcurves(action, compat.slot_for(armature, action)):
            if fc.data_path == path:
                for k in fc.keyframe_points:
                    if abs(k.co[0] - frame) < 1e-4:
                        k.type = keytype
                        done += 1
    return done


def poses_to_keep(armature, driven: set[str], *, keep: bool | None, report=print) -> KeyedPoses | None:
    """What Generate keeps of ``armature``'s action (``GenerateOptions.keep_poses``: None =
    when there are poses, True, False = nothing): the :class:`KeyedPoses`, or None. Reports
    a requested keep with nothing to keep, and keys on bones Generate does not drive (kept
    as they are, copied into the new action)."""
    if keep is False:
        return None
    found = read_poses(armature, driven)
    if found is None or not found.spans:
        if keep:
            report(f"keep poses: '{armature.name}' has no keyed poses (no keys, or only "
                   "generated ones): nothing to keep")
    if found is not None and found.fractional:
        count = sum(len(f) for f in found.fractional.values())
        listed = ", ".join(f"{b} ({', '.join(f'{f:g}' for f in fr[:3])}{' …' if len(fr) > 3 else ''})"
                           for b, fr in list(found.fractional.items())[:4])
        report(f"keep poses: {count} key(s) at fractional frames are not poses (an imported animation "
               f"sampled between the scene's frames?); they stay in the previous action: {listed}")
    if found is not None and found.undriven:
        listed = ", ".join(f"{b} ({', '.join(f'{f:g}' for f in fr[:3])}{' …' if len(fr) > 3 else ''})"
                           for b, fr in list(found.undriven.items())[:4])
        report(f"poses on bones Generate does not key (not in the bone map or the Bones option) are "
               f"not driven; their keys are kept as they are: {listed}")
    return found
