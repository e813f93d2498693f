"""Corpora of speech + motion takes: finding the pairs, loading them, the paper's validation split.

A *pair* is one audio file and one BVH file of the same take (same file stem). A *take* is a
pair turned into frame-aligned model streams at 20 fps: speech features ``(T, D)`` float32
(MFCC12_E_D_A, D = 39, or raw waveform frames, D = 500) and upper-body motion ``(T, 45, 3)``
float32 (Hips-relative joint positions, corpus units). Layouts, alignment and the split are
described in ``docs/datasets.md``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from ..speech import audio, features, vad
from ..motion import bvh, skeleton
from . import metrics
from ..common.errors import DatasetError
from ..common.limits import MODEL_FPS

#: Model frame rate (Hz) of every stream.
FPS = MODEL_FPS

#: Audio file extensions a corpus may use (whatever libsndfile reads).
AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg")
MOTION_EXTENSIONS = (".bvh",)

#: Folder names that only say which modality they hold (GENEA 2020 ``Audio``/``Motion``, BEAT 2
#: ``wave16k``/``bvh``...): files in them are paired as if they sat in the parent folder.
MODALITY_FOLDERS = frozenset({"audio", "audios", "wav", "wavs", "wave", "wave16k", "speech",
                              "motion", "motions", "bvh", "bvhs", "bvh_rot", "mocap", "gesture", "gestures"})

#: Length of the validation excerpt cut from the middle of every training file (paper §3.1).
VALID_SECONDS = 25.0

Report = Callable[[str], None]


@dataclass(frozen=True)
class Pair:
    """One take's files: ``name`` (the shared file stem), ``audio`` and ``motion`` paths."""

    name: str
    audio: Path
    motion: Path


@dataclass(frozen=True, eq=False)
class Take:
    """Frame-aligned model streams of one take (or of a contiguous part of one).

    speech: ``(T, D)`` float32 features at ``fps`` (D = 39 for ``mfcc``, 500 for ``wave``).
    motion: ``(T, 45, 3)`` float32 Hips-relative joint positions (BVH axes, corpus units).
    start: index of frame 0 within the whole source take (non-zero for split parts).
    voice: ``(T,)`` bool, somebody speaks (:func:`vad.voice_activity` of the take's audio),
        or None when not known (treated as speech throughout).
    energy: ``(T,)`` float64 log RMS energy per 50 ms frame (:func:`metrics.log_energy`), or None.
    mirrored: ``(T, 45, 3)`` float32, ``skeleton.mirror_positions(motion)`` when already at hand
        (the feature cache maps it from disk), or None (:func:`mirror_take` computes it).
    """

    name: str
    speech: np.ndarray
    motion: np.ndarray
    fps: float = FPS
    kind: str = "mfcc"
    start: int = 0
    voice: np.ndarray | None = None
    energy: np.ndarray | None = None
    mirrored: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def seconds(self) -> float:
        return self.n_frames / self.fps

    def part(self, begin: int, end: int, suffix: str) -> "Take":
        """Frames ``[begin, end)`` as their own take, named ``<name>/<suffix>``."""
        return replace(self, name=f"{self.name}/{suffix}", speech=self.speech[begin:end],
                       motion=self.motion[begin:end], start=self.start + begin,
                       voice=None if self.voice is None else self.voice[begin:end],
                       energy=None if self.energy is None else self.energy[begin:end],
                       mirrored=None if self.mirrored is None else self.mirrored[begin:end])


def _warn(message: str) -> None:
    warnings.warn(message, stacklevel=3)


def _group_key(path: Path, root: Path) -> tuple[str, str]:
    """(folder, stem) that pairs files: a modality-only folder counts as its parent."""
    folder = path.parent
    if folder != root and folder.name.lower() in MODALITY_FOLDERS:
        folder = folder.parent
    return str(folder.relative_to(root)), path.stem


def _corpus_files(root: Path) -> list[Path]:
    """Every non-hidden file under ``root``, sorted, following symlinked folders once each.

    (Corpora are often assembled from symlinks to a shared data disk; ``Path.rglob`` in
    Python 3.11 does not descend into them, and a symlink cycle must not loop forever.)
    """
    seen: set[str] = set()
    files = []
    for folder, dirs, names in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        files += [Path(folder) / n for n in names if not n.startswith(".")]
    return sorted(f for f in files if f.is_file())


def find_pairs(root, *, report: Report | None = None) -> list[Pair]:
    """Every (audio, BVH) pair under ``root``, sorted by name.

    Files pair when they have the same stem in the same folder, where a folder named for a
    modality (``Audio``, ``Motion``, ``wav``, ``bvh``, ... see MODALITY_FOLDERS) counts as its
    parent: so the GENEA 2020 release (``Training_data/Audio/Recording_001.wav`` +
    ``Training_data/Motion/Recording_001.bvh``), ``Audio/`` + ``Motion/`` at the top, BEAT and
    ZEGGS folders (``2_scott_0_1_1.wav`` beside ``2_scott_0_1_1.bvh``) and any folder of
    same-stem pairs at any depth all work. Hidden files and folders are skipped; symlinked
    folders are followed (each real folder once).
    Files without a partner (e.g. GENEA's ``Test_data`` audio) are listed in one message to
    ``report`` (default: a warning). DatasetError naming ``root`` when it is not a folder,
    when two files claim the same take, or when there is no pair at all.
    """
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise DatasetError(f"{root} is a file; --data takes a corpus folder")
    if not root.is_dir():
        raise DatasetError(f"corpus folder not found: {root}")
    audio_files: dict[tuple[str, str], Path] = {}
    motion_files: dict[tuple[str, str], Path] = {}
    for path in _corpus_files(root):
        rel = path.relative_to(root)
        ext = path.suffix.lower()
        table = audio_files if ext in AUDIO_EXTENSIONS else motion_files if ext in MOTION_EXTENSIONS else None
        if table is None:
            continue
        key = _group_key(path, root)
        if key in table:
            raise DatasetError(f"{root}: two files for take {key[1]!r} in {key[0] or '.'}: "
                               f"{table[key].relative_to(root)} and {rel}")
        table[key] = path

    pairs = [Pair(key[1], audio_files[key], motion_files[key]) for key in sorted(audio_files.keys() & motion_files.keys())]
    lonely = sorted([p for k, p in audio_files.items() if k not in motion_files]
                    + [p for k, p in motion_files.items() if k not in audio_files])
    if not pairs:
        found = f"{len(audio_files)} audio and {len(motion_files)} BVH files, none with a partner" \
            if (audio_files or motion_files) else "no audio (.wav/.flac/.ogg) or .bvh files"
        raise DatasetError(f"{root}: no speech/motion pairs ({found}); a pair is NAME.wav + NAME.bvh "
                           f"in one folder or in sibling Audio/ and Motion/ folders")
    if lonely:
        names = ", ".join(str(p.relative_to(root)) for p in lonely[:10])
        more = f" and {len(lonely) - 10} more" if len(lonely) > 10 else ""
        (report or _warn)(f"{root}: {len(lonely)} file(s) without a partner, skipped: {names}{more}")
    duplicates = sorted({p.name for p in pairs if sum(q.name == p.name for q in pairs) > 1})
    if duplicates:
        # same stem in different folders: keep them apart by folder in their names
        pairs = [Pair(str(p.audio.parent.relative_to(root) / p.name) if p.name in duplicates else p.name,
                      p.audio, p.motion) for p in pairs]
    return sorted(pairs, key=lambda p: p.name)


def speech_features(samples: np.ndarray, sr: int, kind: str) -> np.ndarray:
    """Speech features of mono samples: ``kind`` ``"mfcc"`` -> ``(T, 39)``, ``"wave"`` -> ``(T, 500)``, 20 fps."""
    if kind == "mfcc":
        return features.mfcc(samples, sr)
    if kind == "wave":
        return features.waveform_frames(samples, sr)
    raise DatasetError(f"unknown speech feature kind {kind!r} (expected 'mfcc' or 'wave')")


def load_take(pair: Pair, *, kind: str = "mfcc", report: Report | None = None) -> Take:
    """Load one pair as frame-aligned streams at 20 fps.

    Speech features (``kind`` ``"mfcc"`` or ``"wave"``) and motion (:func:`bvh.upper_body_positions`)
    both start at time 0 of their files; frame ``t`` is the motion at ``t / 20`` s and the
    speech feature frame ``t`` (see features' alignment). Both are cut to the shorter length
    (audio and capture usually end a fraction of a second apart); a mismatch of more than a second
    is passed to ``report`` (default: a warning) because it usually means the files are not
    the same take. Errors from reading either file name that file.
    """
    if kind not in ("mfcc", "wave"):
        raise DatasetError(f"unknown speech feature kind {kind!r} (expected 'mfcc' or 'wave')")
    samples, sr = audio.load_audio(pair.audio)
    speech = np.asarray(speech_features(samples, sr, kind), dtype=np.float32)
    motion = bvh.upper_body_positions(bvh.read_bvh(pair.motion), fps=FPS)
    n = min(len(speech), len(motion))
    if n == 0:
        raise DatasetError(f"{pair.audio} / {pair.motion}: no frames in common "
                           f"(speech {len(speech)}, motion {len(motion)} frames)")
    if abs(len(speech) - len(motion)) > FPS:
        (report or _warn)(f"{pair.name}: speech is {len(speech) / FPS:.1f} s but motion {len(motion) / FPS:.1f} s; "
                          f"using the first {n / FPS:.1f} s of both")
    voice = vad.fit_frames(vad.voice_activity(samples, sr).speech, n)
    energy = metrics.log_energy(samples, sr, n)
    return Take(pair.name, np.ascontiguousarray(speech[:n]), np.ascontiguousarray(motion[:n]),
                fps=FPS, kind=kind, voice=voice, energy=energy)


def _progress(items, enabled: bool, desc: str):
    if not enabled:
        return items
    from tqdm import tqdm  # research tooling only; never imported inside Blender
    return tqdm(items, desc=desc, unit="file")


def load_corpus(root, *, kind: str = "mfcc", progress: bool = False, report: Report | None = None) -> list[Take]:
    """Every pair under ``root`` (:func:`find_pairs`) loaded with :func:`load_take`, sorted by name."""
    pairs = find_pairs(root, report=report)
    return [load_take(p, kind=kind, report=report) for p in _progress(pairs, progress, f"loading {kind}")]


def split_take(take: Take, seconds: float = VALID_SECONDS) -> tuple[list[Take], Take | None]:
    """The paper's split of one file: ``(train parts, validation part or None)``.

    The validation part is ``round(seconds * fps)`` frames from the middle of the take; the frames
    before and after it are two separate training parts (``<name>/train-a``, ``<name>/train-b``),
    so no training window straddles the cut. A take shorter than twice the validation length
    stays whole in training (``None`` for validation): cutting 25 s out of it would leave too
    little to train on either side.
    """
    v = int(round(seconds * take.fps))
    if v <= 0:
        raise DatasetError(f"validation length must be positive, got {seconds} s")
    n = take.n_frames
    if n < 2 * v:
        return [take], None
    begin = (n - v) // 2
    return [take.part(0, begin, "train-a"), take.part(begin + v, n, "train-b")], take.part(begin, begin + v, "valid")


def mirror_take(take: Take) -> Take:
    """Left/right mirror image of a take (skeleton.mirror_positions); speech unchanged. Named ``<name>~mirror``.

    A take that carries its mirror image (``take.mirrored``, memory-mapped from the feature
    cache) gives it as is, so the ranks of a node share those pages instead of each computing
    a copy; the image of the image is the take's own motion."""
    mirrored = take.mirrored if take.mirrored is not None else skeleton.mirror_positions(take.motion).astype(np.float32)
    return replace(take, name=f"{take.name}~mirror", motion=mirrored, mirrored=take.motion)


def split_validation(takes: Iterable[Take], seconds: float = VALID_SECONDS, *,
                     mirror: bool = False) -> tuple[list[Take], list[Take]]:
    """Split every take as in the paper (:func:`split_take`): ``(train, valid)`` lists of parts.

    mirror: also add the left/right mirror image of every *training* part (data augmentation;
    validation is never mirrored, so it stays comparable to the paper's).
    """
    train: list[Take] = []
    valid: list[Take] = []
    for take in takes:
        parts, held_out = split_take(take, seconds)
        train.extend(parts)
        if held_out is not None:
            valid.append(held_out)
    if mirror:
        train = train + [mirror_take(t) for t in train]
    return train, valid


def textgrid_words(path) -> list[tuple[float, float, str]]:
    """The non-empty intervals of the first IntervalTier of a Praat TextGrid (long text form, as
    BEAT ships word timings): ``(start s, end s, label)`` in file order. DatasetError for a file
    that is not such a TextGrid."""
    import re

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise DatasetError(f"{path}: cannot read ({err.strerror or err})") from None
    tiers = re.split(r'class = "IntervalTier"', text)
    if len(tiers) < 2 or 'Object class = "TextGrid"' not in text:
        raise DatasetError(f"{path}: not a Praat TextGrid with an interval tier")
    found = re.findall(r'xmin = ([-\d.eE+]+)\s*xmax = ([-\d.eE+]+)\s*text = "((?:[^"]|"")*)"', tiers[1])
    return [(float(a), float(b), label.replace('""', '"')) for a, b, label in found if label.strip()]


def word_frames(words: Iterable[tuple[float, float, str]], n_frames: int) -> np.ndarray:
    """``(n_frames,)`` bool at 20 fps: the speech-feature row ``t`` (centred at ``t/20 + 0.05`` s)
    lies inside a word."""
    centre = np.arange(int(n_frames)) / FPS + 0.05
    out = np.zeros(int(n_frames), bool)
    for a, b, _ in words:
        out |= (centre >= a) & (centre < b)
    return out
