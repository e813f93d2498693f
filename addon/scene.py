# SPDX-License-Identifier: GPL-3.0-or-later
"""Scenes with several speakers: every character its own voice, listeners at rest, all or nothing.

A scene is a list of pairs, a voice (a sound strip or an audio file) and an armature. Each
pair is one :class:`generate.GestureJob`, and every job covers the *whole* scene's time
(the union of every voice's audible range): a character's own audio is padded with silence
where the others speak, so it rests there (``matching``'s rest in pauses) instead of
holding its last pose. :class:`SceneJob` builds every job first, so every check of every
pair (bone map, audio, library, options) runs before anything is changed; then it steps
them in turn (one progress for all; cancelling between steps changes nothing), retargets
and checks every character's keys, and only then writes them.

**Look at speaker** (off by default): a listener's head turns towards whoever speaks, within
``LOOK_LIMIT_DEG`` of straight ahead, smoothly (a critically damped follow with half-life
``LOOK_HALFLIFE_S``), on top of the head's own motion (a turn of the head bone about its
own axis). The limit is the BEAT speaker's own neck + head yaw range (docs/blender.md).

Characters that draw from the same library get different seeds (``seed + index``), and each
one's search keeps off the capture the earlier ones play at the same moments (``matching``'s
``avoid``), so two characters never play the same capture in sync, even to the same voice.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass

import numpy as np

from ..ddcccae_core.common import limits
from ..ddcccae_core.common.errors import GestureError
from . import generate, strip_audio

_SUFFIX = re.compile(r"\.\d{3}$")
#: Look at speaker: the largest turn of the head (degrees either way) and how fast it follows.
#: The BEAT speaker's neck + head yaw (SMPL-X parameters of 2_scott_0_1_1) spans 35 degrees
#: between its 1st and 99th percentiles, -28 to +7 around a median of -8.
LOOK_LIMIT_DEG = 25.0
LOOK_HALFLIFE_S = 0.3


def base_name(name: str) -> str:
    """A name without Blender's ``.001`` suffix, lower case: how strips and armatures pair."""
    return _SUFFIX.sub("", str(name)).strip().lower()


def auto_pairs(strips: list, armatures: list) -> list[tuple[object, object]]:
    """Pair sound strips with armatures, each armature at most once, in three passes:

    1. the same name (case and ``.001`` suffixes ignored): strip "Anna" -> armature "anna.001";
    2. a strip whose name contains an armature's name: "anna_take3.wav" -> "Anna";
    3. the rest by channel order (then start frame) against the rest of the armatures in
       ``armatures``' order (the view layer's).

    Returns ``[(strip, armature)]`` in channel order; strips left over (more strips than
    armatures) are not paired.
    """
    strips = sorted(strips, key=lambda s: (s.channel, s.frame_final_start, s.name))
    free = list(armatures)
    paired: dict[int, object] = {}
    for rule in (lambda s, a: base_name(s.name) == base_name(a.name),
                 lambda s, a: base_name(a.name) and base_name(a.name) in base_name(s.name)):
        for i, s in enumerate(strips):
            if i in paired:
                continue
            match = next((a for a in free if rule(s, a)), None)
            if match is not None:
                paired[i] = match
                free.remove(match)
    for i, s in enumerate(strips):
        if i not in paired and free:
            paired[i] = free.pop(0)
    return [(s, paired[i]) for i, s in enumerate(strips) if i in paired]


def distinct_seeds(libraries: list[str], seeds: list[int]) -> list[int]:
    """Seeds for characters in order: a character whose library an earlier one also uses gets
    its seed plus the number of earlier users (wrapping in 0..2**32-1), so no two share one."""
    out, used = [], {}
    for lib, seed in zip(libraries, seeds):
        k = used.get(lib, 0)
        used[lib] = k + 1
        out.append((int(seed) + k) % (limits.SEED_MAX + 1))
    return out


@dataclass(frozen=True)
class Pair:
    """One character: ``armature`` (a bpy Object), its voice (``strip`` or ``audio_path``),
    its ``options`` (:class:`generate.GenerateOptions`), and ``label`` (how reports name it)."""

    armature: object
    options: generate.GenerateOptions
    strip: object = None
    audio_path: str | None = None
    label: str = ""


class SceneJob:
    """Every pair of a scene, generated step by step with one progress; keys written at the end.

    Construction checks everything (the same armature twice, a pair without a voice, and every
    check of :class:`generate.GestureJob`): a GestureError names the pair, and nothing has
    been changed. ``span``: the scene frames ``(first, end)`` every character's motion covers.
    """

    def __init__(self, context, pairs: list[Pair], *, report=print, chunk_frames: int = 2048,
                 look_at_speaker: bool = False):
        if not isinstance(look_at_speaker, bool):
            raise GestureError(f"look at speaker must be true or false, got {look_at_speaker!r}")
        self.look_at_speaker = look_at_speaker
        if not pairs:
            raise GestureError("the scene has no pairs: add a sound strip and an armature per character")
        seen = {}
        for i, p in enumerate(pairs):
            name = getattr(p.armature, "name", None)
            if p.armature is None:
                raise GestureError(f"{self._label(p, i)}: no armature")
            if name in seen:
                raise GestureError(f"{self._label(p, i)}: armature '{name}' is also in "
                                   f"{self._label(pairs[seen[name]], seen[name])}; one voice per character")
            seen[name] = i
            if p.strip is None and not p.audio_path:
                raise GestureError(f"{self._label(p, i)}: no sound strip")
        seeds = distinct_seeds([p.options.library if p.options.style == "matched" else f"model:{i}"
                                for i, p in enumerate(pairs)], [p.options.seed for p in pairs])
        fps = strip_audio.scene_fps(context.scene)
        spans = []
        for i, p in enumerate(pairs):
            try:
                spans.append(self._range(context, p, fps))
            except GestureError as err:
                raise type(err)(f"{self._label(p, i)}: {err}") from None
        self.span = (min(a for a, _ in spans), max(b for _, b in spans))
        self.jobs: list[generate.GestureJob] = []
        self.pairs = pairs
        for i, (p, seed) in enumerate(zip(pairs, seeds)):
            options = dataclasses.replace(p.options, seed=seed,
                                          action_name=p.options.action_name or self._voice_name(p))
            try:
                self.jobs.append(generate.GestureJob(context, armature=p.armature, strip=p.strip,
                                                     audio_path=p.audio_path, options=options,
                                                     report=report, chunk_frames=chunk_frames,
                                                     span=self.span))
            except GestureError as err:
                raise type(err)(f"{self._label(p, i)}: {err}") from None
        self.report = report

    @staticmethod
    def _voice_name(p: Pair) -> str:
        if p.strip is not None:
            return p.strip.name
        from pathlib import Path
        return Path(p.audio_path).stem

    @staticmethod
    def _label(p: Pair, i: int) -> str:
        if p.label:
            return p.label
        voice = p.strip.name if p.strip is not None else (p.audio_path or "no voice")
        arm = getattr(p.armature, "name", "no armature")
        return f"pair {i + 1} ('{voice}' -> '{arm}')"

    @staticmethod
    def _range(context, p: Pair, fps: float) -> tuple[float, float]:
        """Scene frames ``[first, end)`` a pair's voice is heard."""
        if p.strip is not None:
            return float(p.strip.frame_final_start), float(p.strip.frame_final_end)
        if p.options.start_frame is not None:
            start = float(p.options.start_frame)
        else:
            start = float(context.scene.frame_start)
        seconds = generate.audio_file_seconds(p.audio_path)
        return start, start + seconds * fps

    @property
    def progress(self) -> float:
        return sum(j.progress for j in self.jobs) / len(self.jobs)

    def step(self) -> bool:
        """One step of the first unfinished job; True when every motion is ready."""
        for k, job in enumerate(self.jobs):
            if job.generation.result is None:
                if job.generation.steps_done == 0:
                    self._avoid_earlier(k)
                job.step()
                return all(j.generation.result is not None for j in self.jobs)
        return True

    def _avoid_earlier(self, k: int) -> None:
        """Before character k starts: keep it off the capture that earlier characters with the
        same library play at the same moments (``matching``'s ``avoid``)."""
        gen = self.jobs[k].generation
        if not hasattr(gen, "set_avoid"):  # the model style plays no capture
            return
        mine = self.jobs[k].options.library
        n = -(-gen.n_frames // gen.options.hop)
        paths = [j.generation.path for j in self.jobs[:k]
                 if j.options.style == "matched" and j.options.library == mine
                 and getattr(j.generation, "path", None) is not None and len(j.generation.path) == n]
        gen.set_avoid(paths)

    def finish(self) -> list:
        """Write every character's keys (new actions named after their voices). Every
        character is retargeted and its keys checked first, so a failure there (a GestureError
        naming the pair) still changes no armature."""
        yaws = self.head_yaws() if self.look_at_speaker else [None] * len(self.jobs)
        for i, (p, job, yaw) in enumerate(zip(self.pairs, self.jobs, yaws)):
            try:
                job.solve(yaw)
            except GestureError as err:
                raise type(err)(f"{self._label(p, i)}: {err}") from None
        return [job.finish() for job in self.jobs]

    def head_yaws(self) -> list:
        """Per character ``(T,)`` radians at 20 fps: the head's turn towards whoever else speaks
        (0 while it speaks itself or nobody else does), limited and smoothed; None for a rig
        whose head bone does not point up (no yaw to give it)."""
        places = [_head_and_forward(j.target) for j in self.jobs]
        out = []
        for k, job in enumerate(self.jobs):
            if places[k] is None:
                self.report(f"look at speaker: '{job.armature.name}' has no upright head bone; its head stays as generated")
                out.append(None)
                continue
            head, forward = places[k]
            n = len(job.voice)
            target = np.zeros(n)
            others = [j for j in range(len(self.jobs)) if j != k and places[j] is not None]
            for j in reversed(others):  # the first listed speaker wins when several speak
                to = places[j][0] - head
                angle = math.atan2(forward[0] * to[1] - forward[1] * to[0], forward[0] * to[0] + forward[1] * to[1])
                angle = max(-math.radians(LOOK_LIMIT_DEG), min(math.radians(LOOK_LIMIT_DEG), angle))
                speaking = self.jobs[j].voice[:n]
                target[:len(speaking)][speaking] = angle
            target[job.voice] = 0.0
            out.append(_follow(target, LOOK_HALFLIFE_S * 20.0))
        return out


def generate_scene(context, pairs: list[Pair], *, report=print, progress=None,
                   look_at_speaker: bool = False) -> SceneJob:
    """Run a whole scene synchronously (background mode, scripts, tests); see :class:`SceneJob`."""
    return generate.run_job(SceneJob(context, pairs, report=report, look_at_speaker=look_at_speaker), progress)



def _head_and_forward(target):
    """World XY position of the head and the unit direction the character faces (from its
    shoulders: left - right, crossed with up), or None without an upright Head bone."""
    arm, bones = target.armature, target.armature.data.bones
    names = {j: target.resolution.mapping.get(j) for j in ("Head", "LeftArm", "RightArm")}
    if any(b is None or b not in bones for b in names.values()):
        return None
    mw = arm.matrix_world
    head = bones[names["Head"]]
    axis = (mw.to_3x3() @ head.matrix_local.to_3x3()).col[1].normalized()
    if axis.z < 0.5:  # the head bone must point up for a turn about it to be a yaw
        return None
    left, right = (mw @ bones[names[s]].head_local for s in ("LeftArm", "RightArm"))
    side = np.array([left.x - right.x, left.y - right.y])
    if np.linalg.norm(side) < 1e-6:
        return None
    forward = np.array([side[1], -side[0]]) / np.linalg.norm(side)  # (left - right) x up, in XY
    h = mw @ head.head_local
    return np.array([h.x, h.y]), forward


def _follow(target: np.ndarray, halflife_frames: float) -> np.ndarray:
    """A critically damped follow of ``target`` (per frame), starting at rest at 0."""
    y = 2.0 * math.log(2.0) / max(halflife_frames, 1e-6)
    x = v = 0.0
    out = np.empty(len(target))
    for t, goal in enumerate(target):  # semi-implicit Euler of x'' = -y^2 (x - goal) - 2y x'
        v += (-y * y * (x - goal) - 2.0 * y * v)
        x += v
        out[t] = x
    return out
