# SPDX-License-Identifier: GPL-3.0-or-later
"""Gesture cues in Blender: timeline markers named after a gesture, the vocabulary file, Add
Cue, and an action made into a labelled clip.

A marker whose name is a gesture of the vocabulary (``wave``, ``wave-right``, ``bow``,
``guide``), optionally with a style (``wave:active``), is a cue at its frame; Generate plays
the clip with its stroke on that frame (``ddcccae_core.matching.cues``). Other markers are
listed as not understood and left alone. docs/animators.md ("Gesture cues") is the guide.
"""

from __future__ import annotations

from pathlib import Path

import bpy
import numpy as np

from ..ddcccae_core.common.errors import GestureError, LibraryError
from ..ddcccae_core.matching import cues as core
from ..ddcccae_core.matching.library import vocabulary

_CACHE: dict = {}


def vocabulary_path(text: str) -> Path | None:
    """The vocabulary file of the option ('' = the bundled one: None; ``//`` = next to the .blend)."""
    if not text:
        return None
    return Path(bpy.path.abspath(text))


def _stamp(path: Path):
    try:
        stat = path.stat()
    except OSError:
        return None
    return (str(path), stat.st_mtime_ns, stat.st_size)


def load_vocabulary(text: str = "") -> vocabulary.Vocabulary:
    """The vocabulary of the option: '' = the user's own clips (:func:`user_vocabulary_path`,
    if any) before the bundled ones; else that file. Cached while the files are unchanged;
    LibraryError for a missing or bad file."""
    path = vocabulary_path(text) or vocabulary.BUNDLED_VOCABULARY
    user = user_vocabulary_path() if not text else None
    key = (_stamp(path), _stamp(user) if user is not None else None)
    if key[0] is None:
        raise LibraryError(f"gesture vocabulary {path}: no such file")
    if key not in _CACHE:
        _CACHE.clear()
        vocab = vocabulary.load(path)
        if key[1] is not None:
            vocab = vocabulary.merged(vocabulary.load(user), vocab)
        _CACHE[key] = vocab
    return _CACHE[key]


def _for_whom(name: str) -> tuple[str, str]:
    """``"Guest: wave:active"`` -> ``("Guest", "wave:active")``; no prefix -> ``("", name)``."""
    who, sep, rest = name.partition(": ")
    return (who.strip(), rest) if sep and who.strip() else ("", name)


def markers(scene, vocab: vocabulary.Vocabulary | None = None, armature=None) -> tuple[list, list]:
    """The scene's timeline markers as cues: ``([(name, style, frame)], [names not understood])``,
    in frame order. A marker is a cue when its name is a gesture of ``vocab`` (default: the
    bundled one and the user's clips) and its style, if given, one of that gesture's. A
    marker ``"Guest: wave"`` is a cue of the armature object named Guest only (a scene of
    several characters: a listener can wave); one without a name is every armature's.
    armature: the armature generated (None: every marker counts, as the panel lists them)."""
    vocab = vocab or load_vocabulary("")
    names = set(vocab.gestures())
    found, ignored = [], []
    for m in sorted(scene.timeline_markers, key=lambda m: m.frame):
        who, text = _for_whom(m.name)
        parsed = core.parse_name(text)
        if parsed is None or parsed[0] not in names or (parsed[1] and parsed[1] not in vocab.styles(parsed[0])):
            ignored.append(m.name)
            continue
        if armature is not None and who and who != armature.name:
            continue
        found.append((parsed[0], parsed[1], float(m.frame)))
    return found, ignored


def add_cue(scene, gesture: str, style: str = "", frame: int | None = None, who: str = ""):
    """A timeline marker named ``gesture`` (``gesture:style``; ``who: gesture`` for one
    armature of several) at ``frame`` (default: the current frame); GestureError for a
    gesture or style the vocabulary does not have."""
    vocab = load_vocabulary("")
    try:
        vocab.find(gesture, style)
    except GestureError as err:
        raise GestureError(f"Add Cue: {err}") from None
    name = f"{gesture}:{style}" if style else gesture
    if who:
        name = f"{who}: {name}"
    return scene.timeline_markers.new(name, frame=int(scene.frame_current if frame is None else frame))


#: The user's own labelled clips, in the folder of the user's libraries.
USER_VOCABULARY = "gestures.npz"


def user_vocabulary_path(create: bool = False) -> Path:
    from . import library_files

    return library_files.user_library_dir(create=create) / USER_VOCABULARY


def add_action_clip(context, *, armature, action, label: str, style: str = "normal", stroke_frame=None,
                    bone_map: str = "", report=print) -> Path:
    """Sample ``action`` on ``armature`` (``library_build.ActionSampler``, 20 fps model space)
    into a labelled clip and add it to the user's vocabulary (replacing a clip of the same
    label and style); returns the file. Cues find the user's clips before the bundled ones.
    LibraryError (nothing written, the scene as it was) for a bad label, style, stroke or
    length (0.3-30 s)."""
    from ..ddcccae_core.matching import library
    from . import library_build

    vocabulary.parse_label(label)
    sampler = library_build.ActionSampler(context, armature, [action], bone_map=bone_map)
    while not sampler.step():
        pass
    first = float(np.ceil(action.frame_range[0] - 1e-6))
    stroke = None if stroke_frame is None else (float(stroke_frame) - first) / sampler.fps
    clip, mask, entry = vocabulary.clip_from_positions(sampler.clips[0], sampler.joint_mask, label=label,
                                                       style=style, stroke_s=stroke, user=True,
                                                       name=f"{armature.name}: {action.name}")
    path = user_vocabulary_path(create=True)
    clips, masks, entries, names = [clip], [mask], [entry], [entry["take"]]
    if path.exists():
        old = vocabulary.load(path)
        for c in old.clips:
            if (c["label"], c["style"]) == (label, style):
                continue
            keep = {k: v for k, v in c.items() if k not in ("positions", "name")}
            clips.append(np.asarray(c["positions"], np.float64))
            masks.append(old.library.joint_mask)
            entries.append(keep)
            names.append(c["name"])
    library.save(vocabulary.from_labelled(clips, masks, entries, names=names), path)
    _CACHE.clear()
    report(f"added '{label}:{style}' ({len(clip) / 20:.2f} s, stroke at {entry['stroke'] / 20:.2f} s of the clip) "
           f"from action '{action.name}' to your gesture vocabulary: {path}")
    return path
