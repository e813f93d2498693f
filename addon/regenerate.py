# SPDX-License-Identifier: GPL-3.0-or-later
"""Regenerate Range: redo scene frames A..B of the armature's generated action, keep the rest.

The audio of A..B (with :data:`CONTEXT_S` of speech either side, so the model and the search
see what comes before and after) is generated again with the panel's options (a new seed is
the usual use); the new motion is faded in after A and out before B over a join chosen like
the lead-ins of keyed poses (``ddcccae_core.matching.poses.choose_join``: from 0.4 s up, within the
library's p99 joint speed), so position and speed are continuous at A and at B. The new
action is a copy of the old one whose keys inside A..B are replaced: every key outside A..B
keeps its value, type, interpolation and handles bit for bit. The previous action is kept as
Generate keeps it (NLA track or fake user); the operator is one undo step.
"""

from __future__ import annotations

import bpy
import numpy as np

from ..ddcccae_core.common import limits
from ..ddcccae_core.common.errors import GestureError
from ..ddcccae_core.matching import poses as core
from . import compat, generate, keyframes, library_files
from . import poses as pose_keys

#: Seconds of audio either side of the range the model and the search also see.
CONTEXT_S = 1.0


def parse_frames(text) -> tuple[int, int]:
    """``"A-B"`` -> ``(A, B)`` (``limits.frame_range``): RangeError for an empty, malformed,
    reversed or too short range."""
    return limits.frame_range(text)


def generated_action(armature):
    """The armature's current action if Generate wrote it (it has keys of the type
    GENERATED), else GestureError."""
    anim = armature.animation_data
    action = anim.action if anim is not None else None
    gen = pose_keys.generated_type()
    if action is not None:
        for fc in compat.action_fcurves(action, compat.slot_for(armature, action)):
            types = np.empty(len(fc.keyframe_points), np.int32)
            fc.keyframe_points.foreach_get("type", types)
            if (types == gen).any():
                return action
    what = f"its action '{action.name}' has no generated keys" if action is not None else "it has no action"
    raise GestureError(f"Regenerate Range redoes part of a generated action, and '{armature.name}' has "
                       f"none ({what}): click Generate Gestures first")


def default_range(scene, action) -> tuple[int, int]:
    """The scene's preview range when it is set, else 3 s around the current frame; inside
    the action."""
    first, last = (int(round(v)) for v in action.frame_range)
    if scene.use_preview_range:
        return scene.frame_preview_start, scene.frame_preview_end
    half = int(round(1.5 * scene.render.fps / scene.render.fps_base))
    a = max(first, scene.frame_current - half)
    return a, min(last, a + 2 * half)


def check_range(scene, action, a: int, b: int) -> None:
    """GestureError unless A..B is a forward range inside the action and inside the scene."""
    limits.check_frame_order(a, b)
    first, last = action.frame_range
    if a < first or b > last:
        raise GestureError(f"frames {a}-{b} lie outside the action '{action.name}' "
                           f"(frames {first:g}-{last:g})")
    if a < scene.frame_start or b > scene.frame_end:
        raise GestureError(f"frames {a}-{b} lie outside the scene (frames {scene.frame_start}-{scene.frame_end})")


class RangeJob:
    """One Regenerate Range, with the step interface of :class:`generate.GestureJob`.

    Construction checks everything (the generated action, the range, then every check of
    Generate on the clipped audio) and changes nothing; :meth:`finish` writes the new action.
    """

    def __init__(self, context, *, armature, frames: tuple[int, int], strip=None, audio_path=None,
                 options=generate.GenerateOptions(), report=print):
        a, b = (int(f) for f in frames)
        self.scene = context.scene
        self.action = generated_action(armature)
        check_range(self.scene, self.action, a, b)
        self.frames = (a, b)
        self.armature, self.report = armature, report
        fps = self.scene.render.fps / self.scene.render.fps_base
        margin = CONTEXT_S * fps
        self.job = generate.GestureJob(context, armature=armature, strip=strip, audio_path=audio_path,
                                       options=options, report=self._quiet, clip=(a - margin, b + margin))
        made_from = self.action.get(generate.AUDIO_PROPERTY)
        if made_from is None:
            report(f"action '{self.action.name}' does not record the audio it was generated from (made before "
                   "takes kept it): make sure this is the take's own audio")
        elif made_from != self.job.audio_sha256:
            source = strip.name if strip is not None else audio_path
            raise GestureError(f"'{source}' is not the audio action '{self.action.name}' was generated from: "
                               "Regenerate Range redoes a stretch of a take with the take's own audio (the same "
                               "sound strip or file); to use other audio, Generate Gestures again")
        self.options = options
        self.new_action = None

    def _quiet(self, message: str) -> None:
        if "outside the generated frames" not in message:  # poses outside the clip are not lost
            self.report(message)

    @property
    def progress(self) -> float:
        return self.job.progress

    def step(self) -> bool:
        return self.job.step()

    def _old_quats(self, bones, frames) -> np.ndarray:
        """The old action's rotations of ``bones`` at ``frames``, ``(T, B, 4)``."""
        slot = compat.slot_for(self.armature, self.action)
        curves = {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(self.action, slot)}
        out = np.empty((len(frames), len(bones), 4))
        for i, name in enumerate(bones):
            pb = self.armature.pose.bones[name]
            prop = pose_keys.rotation_property(pb)
            path = f'pose.bones["{bpy.utils.escape_identifier(name)}"].{prop}'
            rest = np.array(getattr(pb, prop), np.float64)
            values = np.empty((len(frames), len(rest)))
            for c in range(len(rest)):
                fc = curves.get((path, c))
                values[:, c] = [fc.evaluate(float(f)) for f in frames] if fc is not None else rest[c]
            out[:, i] = pose_keys.to_quat(pb.rotation_mode, values)
        return out

    def finish(self):
        a, b = self.frames
        bones, frames_new, quats_new = self.job.solve()
        frames = np.arange(a, b + 1, dtype=np.float64)
        rows = np.searchsorted(frames_new, frames)
        if rows.max() >= len(frames_new) or not np.array_equal(frames_new[np.minimum(rows, len(frames_new) - 1)], frames):
            raise GestureError(f"the regenerated motion does not cover frames {a}-{b} (the audio is shorter)")
        new = quats_new[rows]
        # one frame either side, so the speed check sees the steps across the joins
        lo = max(self.action.frame_range[0], a - 1)
        hi = min(self.action.frame_range[1], b + 1)
        around = np.arange(lo, hi + 1, dtype=np.float64)
        old = self._old_quats(bones, around)
        inner = slice(int(a - lo), int(a - lo) + len(frames))
        new_around = old.copy()
        new_around[inner] = new
        target = self.job.target
        rig, bone_map = target.rig, target.resolution.mapping
        lib = self.job.library if self.job.library is not None else library_files.load_library("")
        positions, arm = pose_keys.library_positions(rig, bone_map, bones, lib)
        bound = pose_keys.speed_bound(lib)
        join, blended, _speed = core.choose_join(around, old, new_around, a, b, fps=self.job.fps, bound=bound,
                                                 positions_of=positions, arm=arm)
        self.join = join
        values = blended[inner]
        # write: a copy of the old action, keys inside A..B replaced
        armature = self.armature
        new_action = self.action.copy()
        new_action.name = self.options.action_name or self.action.name
        keyframes._keep_previous_action(armature, self.options.keep_previous)
        compat.assign_action(armature, new_action)
        slot = compat.slot_for(armature, new_action)
        curves = {(fc.data_path, fc.array_index): fc for fc in compat.action_fcurves(new_action, slot)}
        gen = pose_keys.generated_type()
        linear = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value
        for i, name in enumerate(bones):
            pb = armature.pose.bones[name]
            prop, channel = keyframes._bone_channels(pb, values[:, i])
            path = f'pose.bones["{bpy.utils.escape_identifier(name)}"].{prop}'
            for c in range(channel.shape[1]):
                fc = curves.get((path, c))
                if fc is None:
                    continue
                self._replace(fc, frames, channel[:, c], gen, linear, euler=prop == "rotation_euler",
                              own=self._own_frames(path, c))
        self.new_action = new_action
        self.report(f"regenerated frames {a}–{b} of '{armature.name}' into action '{new_action.name}' "
                    f"(seed {self.options.seed}; joins of {join:g} frames); the previous action is kept")
        return new_action

    def _own_frames(self, path: str, index: int) -> set:
        """Frames of the animator's keys on one F-curve (``read_poses`` found them; none when
        the action has only generated keys)."""
        if not hasattr(self, "_animator"):  # also with Keep Keyed Poses off: a redo never overwrites them
            self._animator = self.job.poses if self.options.keep_poses is not False else \
                pose_keys.read_poses(self.armature, set(self.job.target.bone_map.values()))
        poses = self._animator
        data = poses.keys.get((path, index)) if poses is not None else None
        return set() if data is None else set(data["co"][:, 0].astype(np.float64).tolist())

    @staticmethod
    def _replace(fc, frames, values, gen, linear, *, euler: bool, own: set) -> None:
        """Keys of ``fc`` inside frames[0]..frames[-1] -> one per frame with ``values``
        (keys of other types than GENERATED, the animator's, stay); every key outside keeps
        all its attributes bit for bit."""
        points = fc.keyframe_points
        a, b = frames[0], frames[-1]
        n = len(points)
        first = points[0].co[0] if n else 0.0
        i0 = int(round(a - first))
        # dense keys (one a frame, as Generate writes them): the range's keys are found by
        # index and rewritten one by one (a few dozen of thousands: faster than a whole-curve
        # foreach round trip)
        dense = n > 0 and 0 <= i0 and i0 + len(frames) <= n and points[i0].co[0] == a \
            and points[i0 + len(frames) - 1].co[0] == b and (i0 == 0 or points[i0 - 1].co[0] < a) \
            and (i0 + len(frames) == n or points[i0 + len(frames)].co[0] > b)
        if euler and i0 > 0 and dense:  # the same turn as the key before A (no 360° jump)
            prev = points[i0 - 1].co[1]
            values = values + 2 * np.pi * np.round((prev - values[0]) / (2 * np.pi))
        if not dense:
            if euler:
                before = [k.co[1] for k in points if k.co[0] < a]
                if before:
                    values = values + 2 * np.pi * np.round((before[-1] - values[0]) / (2 * np.pi))
            RangeJob._rebuild(fc, frames, values, gen, linear)
            return
        for k in range(len(frames)):
            if frames[k] not in own:  # the animator's keys stay (a LINEAR key's handles play no part)
                points[i0 + k].co[1] = values[k]

    @staticmethod
    def _rebuild(fc, frames, values, gen, linear) -> None:
        """The general case (sparse keys, e.g. simplified curves): the keys inside the range
        become one per frame; after Blender recomputes the handles, the keys outside get
        theirs back exactly."""
        pts = pose_keys.read_points(fc)
        f = pts["co"][:, 0]
        a, b = frames[0], frames[-1]
        before, after = f < a, f > b
        inside = ~before & ~after
        own = inside & (pts["type"] != gen)
        keep_frames = set(f[own].tolist())
        new_f = np.array([x for x in frames if x not in keep_frames], np.float64)
        new_v = np.array([v for x, v in zip(frames, values) if x not in keep_frames], np.float64)
        n_new = len(new_f)
        out = {}
        for name, arr in pts.items():
            mid = np.zeros((n_new,) + arr.shape[1:], arr.dtype)
            out[name] = np.concatenate([arr[before], mid, arr[own], arr[after]])
        k0, k1 = int(before.sum()), int(before.sum()) + n_new
        out["co"][k0:k1, 0], out["co"][k0:k1, 1] = new_f, new_v
        for name in ("handle_left", "handle_right"):
            out[name][k0:k1] = out["co"][k0:k1]
        out["interpolation"][k0:k1] = linear
        out["type"][k0:k1] = gen
        for name in ("easing", "handle_left_type", "handle_right_type", "back", "amplitude", "period"):
            out[name][k0:k1] = pts[name][inside][0] if inside.any() else out[name][k0:k1]
        order = np.argsort(out["co"][:, 0], kind="stable")
        out = {k: v[order] for k, v in out.items()}
        points = fc.keyframe_points
        points.clear()
        points.add(len(order))
        pose_keys.set_points(fc, out)
        fc.update()  # recomputes the new keys' handles ...
        outside = (out["co"][:, 0] < a) | (out["co"][:, 0] > b)
        kept = pose_keys.read_points(fc)
        for name in ("handle_left", "handle_right"):  # ... and the old keys get theirs back
            kept[name][outside] = out[name][outside]
        pose_keys.set_points(fc, kept)


def regenerate_range(context, *, armature, frames, strip=None, audio_path=None,
                     options=generate.GenerateOptions(), report=print, progress=None) -> RangeJob:
    """Run a whole Regenerate Range synchronously; returns the finished :class:`RangeJob`
    (``.new_action``). GestureError with nothing changed on bad input."""
    job = RangeJob(context, armature=armature, frames=frames, strip=strip, audio_path=audio_path,
                   options=options, report=report)
    while not job.step():
        if progress is not None:
            progress(job.progress)
    job.finish()
    return job

