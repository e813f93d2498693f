# SPDX-License-Identifier: GPL-3.0-or-later
"""Build a motion library in Blender: from BVH files, or from the actions of an armature.

The plain functions (:func:`build_from_files`, :func:`build_from_actions`) are what scripts,
tests and the batch command call; the Motion Library operators (``library_ui``) run the same
work step by step with progress and ESC (:class:`ActionSampler`, :class:`FileBuild`).
Everything is checked before the first frame is sampled, and nothing is written until the
library is complete: a cancelled or failed build leaves no file behind.

From actions: each chosen action is played on the armature frame by frame
(``scene.frame_set``) and the mapped bones' heads are read from the depsgraph-evaluated pose
(constraints, drivers and IK included). The positions, in armature space, become model
space (BVH axes: X left, Y up, Z forward; relative to the Hips) through the inverse of the
rotation the retargeting uses (``retarget.model_to_armature``) and the object's scale and
the scene's unit scale (so in metres for a rig of real size; ``library.from_clips`` stores
centimetres, taking arm chains under 5 units as metres); they are resampled from the scene rate to 20 fps
(``bvh.resample_positions``). Joints the bone map leaves unmapped (fingers on a rig without
finger bones, extra spine joints) are marked absent in the library's ``joint_mask``, so the
search ignores them. Sampling restores the scene after each action: the frame, the
armature's action, slot and NLA settings and every pose bone's channels are put back as
they were.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import bpy
import numpy as np

from ..ddcccae_core.motion import bvh, skeleton
from ..ddcccae_core.matching import library
from ..ddcccae_core.common.errors import GestureError, LibraryError
from ..ddcccae_core.common.files import check_output_path
from ..ddcccae_core.motion.retarget import model_to_armature
from . import armature as rig_io
from . import compat, library_files, strip_audio

#: Joints a library source must carry: the arm chains (the search matches on them).
ARM_JOINTS = tuple(f"{side}{part}" for side in ("Left", "Right") for part in ("Arm", "ForeArm", "Hand"))
#: Bound on what one build samples (scene frames over all actions): 3 h at 60 fps.
MAX_SCENE_FRAMES = 3 * 3600 * 60
_BONE_PATH = re.compile(r'^pose\.bones\["((?:[^"\\]|\\.)*)"\]')
_CHANNELS = (("location", 3), ("rotation_quaternion", 4), ("rotation_euler", 3),
             ("rotation_axis_angle", 4), ("scale", 3))


def output_path(name: str, *, overwrite: bool = False) -> Path:
    """The file a new user library ``name`` goes to, checked before any work: a valid name,
    a writable folder, and no library of that name unless ``overwrite``."""
    path = library_files.user_library_dir(create=True) / f"{library_files.check_name(name)}.npz"
    if path.exists() and not overwrite:
        raise LibraryError(f"a library named {path.stem!r} exists already ({path}); choose another "
                           "name or allow overwriting")
    return check_output_path(path, what="library", suffixes=(".npz",))


def keyed_bones(obj, action) -> set[str]:
    """Names of the pose bones ``action`` has keys on for ``obj`` (its slot on 4.4+)."""
    slot = compat.slot_for(obj, action)
    if compat.SLOTTED_ACTIONS and slot is None:
        return set()
    names = set()
    for fc in compat.action_fcurves(action, slot):
        m = _BONE_PATH.match(fc.data_path)
        if m and len(fc.keyframe_points):
            names.add(m.group(1).replace('\\"', '"').replace("\\\\", "\\"))
    return names


def action_frames(action, fps: float) -> np.ndarray:
    """The scene frames an action is sampled at: every whole frame of its frame range
    (its manual range if set)."""
    first, last = (float(v) for v in action.frame_range)
    return np.arange(math.ceil(first - 1e-6), math.floor(last + 1e-6) + 1, dtype=np.float64)


class _SceneState:
    """What sampling changes, saved so it can be put back exactly: the scene's frame, the
    armature's animation data (action, slot, NLA use, blending) and pose channels."""

    def __init__(self, scene, obj):
        self.scene, self.obj = scene, obj
        self.frame = (scene.frame_current, scene.frame_subframe)
        anim = obj.animation_data
        self.had_anim = anim is not None
        if anim is not None:
            self.anim = {k: getattr(anim, k) for k in ("action", "use_nla", "action_extrapolation",
                                                       "action_blend_type", "action_influence")}
            if compat.SLOTTED_ACTIONS:
                self.anim["action_slot"] = anim.action_slot
        bones = obj.pose.bones
        self.channels = {}
        for name, width in _CHANNELS:
            buf = np.empty(len(bones) * width, np.float64)
            bones.foreach_get(name, buf)
            self.channels[name] = buf

    def play(self, action) -> None:
        """Make ``action`` alone drive the armature (NLA off, full influence)."""
        anim = self.obj.animation_data or self.obj.animation_data_create()
        anim.use_nla = False
        anim.action_blend_type = 'REPLACE'
        anim.action_influence = 1.0
        anim.action_extrapolation = 'HOLD'
        compat.assign_action(self.obj, action)

    def restore(self) -> None:
        obj = self.obj
        if not self.had_anim:
            obj.animation_data_clear()
        else:
            anim = obj.animation_data
            anim.action = self.anim["action"]
            if compat.SLOTTED_ACTIONS and self.anim["action"] is not None:
                anim.action_slot = self.anim["action_slot"]
            for k in ("use_nla", "action_extrapolation", "action_blend_type", "action_influence"):
                setattr(anim, k, self.anim[k])
        self.scene.frame_set(self.frame[0], subframe=self.frame[1])
        # After the frame change: channels the user had changed without keying come back too.
        for name, buf in self.channels.items():
            obj.pose.bones.foreach_set(name, buf)
        bpy.context.view_layer.update()


class ActionSampler:
    """Sample actions of an armature into 20 fps model-space clips, a few frames per step.

    Construction checks everything (armature, bone map, arm joints, each action's keys and
    length) and changes nothing; :meth:`step` samples up to ``frames_per_step`` frames and
    returns True when all actions are done (``clips``: one ``(T, 45, 3)`` float32 array per
    action; ``joint_mask``: ``(45,)`` bool, the mapped joints). :meth:`abort` puts the scene
    back when stopping early; it is restored after each action in any case.
    """

    def __init__(self, context, armature, actions, *, bone_map: str = "", frames_per_step: int = 16):
        rig_io.check_armature(armature)
        if armature.animation_data is not None and armature.animation_data.use_tweak_mode:
            raise LibraryError(f"'{armature.name}' is in NLA tweak mode: leave it (Tab in the NLA "
                               "editor) before sampling its actions")
        actions = list(actions)
        if not actions:
            raise LibraryError(f"choose at least one action of '{armature.name}' to build a library from")
        if len({a.name for a in actions}) != len(actions):
            raise LibraryError("an action is chosen twice")
        resolution = rig_io.resolve_bone_map(armature, bone_map)
        mapping = dict(resolution.mapping)
        missing = [j for j in ARM_JOINTS if j not in mapping]
        if missing:
            raise LibraryError(f"the bone map '{resolution.preset}' maps no bone of '{armature.name}' to "
                               f"{', '.join(missing)}: a library needs both arms (shoulder to hand); "
                               "edit the map in Properties > Armature > Gesture Bone Map")
        rig = rig_io.read_rig(armature)
        axes = model_to_armature(rig, mapping)  # BoneMapError without both arms and a spine
        self.scene = context.scene
        self.fps = strip_audio.scene_fps(self.scene)
        mapped = set(mapping.values())
        self.frames = []
        for action in actions:
            keyed = keyed_bones(armature, action)
            if not keyed & mapped:
                others = f" (it keys {', '.join(sorted(keyed)[:4])}{' …' if len(keyed) > 4 else ''})" if keyed else ""
                raise LibraryError(f"action '{action.name}' has no keys on the mapped bones of "
                                   f"'{armature.name}'{others}: nothing to sample")
            frames = action_frames(action, self.fps)
            if len(frames) < 2:
                raise LibraryError(f"action '{action.name}' spans {len(frames)} frame: a library clip "
                                   "needs at least two")
            self.frames.append(frames)
        total = sum(len(f) for f in self.frames)
        if total > MAX_SCENE_FRAMES:
            raise LibraryError(f"the chosen actions have {total} frames; at most {MAX_SCENE_FRAMES} "
                               "can be sampled into one library")
        if not isinstance(frames_per_step, int) or frames_per_step < 1:
            raise GestureError(f"frames_per_step must be an integer ≥ 1, got {frames_per_step!r}")

        self.armature, self.actions, self.resolution = armature, actions, resolution
        self.frames_per_step = frames_per_step
        names = [b.name for b in armature.data.bones]
        index = {n: i for i, n in enumerate(names)}
        self.joint_mask = np.array([j in mapping for j in skeleton.JOINTS], dtype=bool)
        self._joint_bones = np.array([index[mapping[j]] if j in mapping else -1 for j in skeleton.JOINTS])
        self._hips = self._hips_bone(armature, mapping, index)
        self._n_bones = len(names)
        # Armature space -> model space (row vectors): undo the axes, then the object's scale
        # and the scene's unit scale: metres for a rig of real size, which the library turns
        # into centimetres (arm chains under 5 units are metres); a rig imported 100 times
        # too large (a centimetre BVH read at scale 1) is taken as centimetres the same way.
        scale = float(np.mean(armature.matrix_world.to_scale()))
        self._to_model = axes * (scale * self.scene.unit_settings.scale_length)
        self.total_frames = total
        self.frames_done = 0
        self.clips: list[np.ndarray] = []
        self._action = 0
        self._buf: np.ndarray | None = None
        self._state: _SceneState | None = None

    @staticmethod
    def _hips_bone(armature, mapping, index) -> int:
        """The bone whose head is the Hips (the model's origin): the parent of the bone that
        plays the lowest mapped spine joint, else that bone itself."""
        low = next(j for j in ("Spine", "Spine1", "Spine2", "Spine3", "Neck") if j in mapping)
        bone = armature.data.bones[mapping[low]]
        return index[bone.parent.name] if bone.parent is not None else index[bone.name]

    @property
    def progress(self) -> float:
        return self.frames_done / self.total_frames if self.total_frames else 1.0

    @property
    def done(self) -> bool:
        return self._action >= len(self.actions)

    def step(self) -> bool:
        """Sample up to ``frames_per_step`` frames; True once every action is sampled."""
        if self.done:
            return True
        frames = self.frames[self._action]
        if self._state is None:
            self._state = _SceneState(self.scene, self.armature)
            self._state.play(self.actions[self._action])
            self._buf = np.empty((len(frames), skeleton.N_JOINTS, 3), np.float64)
            self._next = 0
        heads = np.empty(self._n_bones * 3, np.float64)
        try:
            stop = min(len(frames), self._next + self.frames_per_step)
            for k in range(self._next, stop):
                frame = frames[k]
                self.scene.frame_set(int(frame), subframe=float(frame - int(frame)))
                evaluated = self.armature.evaluated_get(bpy.context.evaluated_depsgraph_get())
                evaluated.pose.bones.foreach_get("head", heads)
                h = heads.reshape(-1, 3)
                pts = np.where(self._joint_bones[:, None] >= 0, h[self._joint_bones], h[self._hips])
                self._buf[k] = (pts - h[self._hips]) @ self._to_model
            self.frames_done += stop - self._next
            self._next = stop
        except BaseException:
            self.abort()
            raise
        if self._next >= len(frames):
            self._state.restore()
            self._state = None
            self.clips.append(self._finish_clip(self._buf))
            self._buf = None
            self._action += 1
        return self.done

    def _finish_clip(self, pos: np.ndarray) -> np.ndarray:
        """Scene-rate armature samples -> a 20 fps clip; unmapped joints take the position of
        their nearest mapped ancestor (finite filler; the mask says they are absent)."""
        for j, parent in enumerate(skeleton.PARENTS):
            if not self.joint_mask[j]:
                pos[:, j] = pos[:, parent] if parent >= 0 else 0.0
        if not np.isfinite(pos).all():
            raise LibraryError(f"action '{self.actions[self._action].name}' gives non-finite bone "
                               "positions (a bone scaled to zero?)")
        clip = pos if abs(self.fps - library.FPS) < 1e-9 else bvh.resample_positions(pos, self.fps, library.FPS)
        return np.ascontiguousarray(clip, dtype=np.float32)

    def abort(self) -> None:
        """Stop early: put the scene back as it was (no-op when between actions)."""
        if self._state is not None:
            self._state.restore()
            self._state = None
        self._buf = None


def _clip_names(armature, actions) -> list[str]:
    return [f"{armature.name}: {a.name}" for a in actions]


def finish_from_actions(sampler: ActionSampler, path: Path, *, mirror: bool = False,
                        licence: str = "") -> Path:
    """Turn a finished sampler's clips into a library and save it to ``path``."""
    if not sampler.done:
        raise LibraryError("the actions are not sampled yet")
    lib = library.from_clips(sampler.clips, names=_clip_names(sampler.armature, sampler.actions),
                             licences=licence, joint_mask=sampler.joint_mask, mirror=mirror)
    return library.save(lib, path)


def build_from_actions(context, *, armature, actions, name: str, bone_map: str = "", mirror: bool = False,
                       licence: str = "", overwrite: bool = False, report=print, progress=None,
                       cancel=None) -> Path:
    """Build the user library ``name`` from ``actions`` played on ``armature``; returns its
    path. progress(fraction) after each step; cancel() -> True stops the build with
    ``library.LibraryCancelled`` (if the core defines it, else LibraryError), writing nothing
    and leaving the scene as it was."""
    path = output_path(name, overwrite=overwrite)
    sampler = ActionSampler(context, armature, actions, bone_map=bone_map)
    while True:
        if cancel is not None and cancel():
            sampler.abort()
            raise _cancelled()
        finished = sampler.step()
        if progress is not None:
            progress(sampler.progress)
        if finished:
            break
    out = finish_from_actions(sampler, path, mirror=mirror, licence=licence)
    report(f"built library {out.stem!r} from {len(sampler.actions)} action(s) of '{armature.name}' "
           f"({sum(len(c) for c in sampler.clips) / library.FPS:.1f} s at 20 fps, "
           f"{int(sampler.joint_mask.sum())} of {skeleton.N_JOINTS} joints): {out}")
    return out


def _cancelled() -> LibraryError:
    cls = getattr(library, "LibraryCancelled", LibraryError)
    return cls("library build cancelled: nothing was written")


def build_from_files(sources, *, name: str, mirror: bool = False, joint_map: str | None = None,
                     licence: str = "", overwrite: bool = False, report=print, progress=None,
                     cancel=None) -> Path:
    """Build the user library ``name`` from BVH files and/or folders (``library.build``);
    returns its path. Nothing is written when the build fails or is cancelled."""
    path = output_path(name, overwrite=overwrite)
    sources = [Path(bpy.path.abspath(str(s))) for s in sources]
    if not sources:
        raise LibraryError("choose BVH files or a folder of BVH files")
    lib = library.build(sources, mirror=mirror, joint_map=joint_map or None, licence=licence,
                        progress=progress, cancel=cancel)
    out = library.save(lib, path)
    report(f"built library {out.stem!r} from {len(sources)} source(s) ({lib.seconds:.1f} s): {out}")
    return out


class FileBuild:
    """``library.build`` over BVH files in a worker thread, for the modal operator.

    The core's build is numpy only (the thread never touches bpy); the operator polls
    :meth:`step` on its timer, shows :attr:`progress`, and :meth:`cancel` asks the build to
    stop at the next file. :meth:`finish` saves the library in the main thread, so a build
    cancelled at any point writes nothing.
    """

    def __init__(self, sources, *, name: str, mirror: bool = False, joint_map: str | None = None,
                 licence: str = "", overwrite: bool = False):
        import threading

        self.path = output_path(name, overwrite=overwrite)
        self.sources = [Path(bpy.path.abspath(str(s))) for s in sources]
        if not self.sources:
            raise LibraryError("choose BVH files or a folder of BVH files")
        missing = [str(s) for s in self.sources if not s.exists()]
        if missing:
            raise LibraryError(f"no such file or folder: {missing[0]}")
        self.progress = 0.0
        self.result: library.MotionLibrary | None = None
        self.error: BaseException | None = None
        self._stop = threading.Event()
        kwargs = dict(mirror=mirror, joint_map=joint_map or None, licence=licence,
                      progress=self._progress, cancel=self._stop.is_set)
        self._thread = threading.Thread(target=self._run, args=(kwargs,), daemon=True,
                                        name="ddcccae-library-build")
        self._thread.start()

    def _progress(self, fraction: float) -> None:
        self.progress = float(fraction)

    def _run(self, kwargs) -> None:
        try:
            self.result = library.build(self.sources, **kwargs)
        except BaseException as err:  # handed to the main thread by step()
            self.error = err

    def step(self) -> bool:
        """True once the build has ended; re-raises its error here, in the main thread."""
        if self._thread.is_alive():
            return False
        if self.error is not None:
            raise self.error
        return True

    def cancel(self) -> None:
        """Ask the build to stop and wait for it; nothing is written."""
        self._stop.set()
        self._thread.join()

    def finish(self) -> Path:
        if self.result is None:
            raise LibraryError("the library build has not finished")
        return library.save(self.result, self.path)
