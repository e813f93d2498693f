"""Generation objects: the 'model' and 'matched' styles behind one step-wise interface
(:class:`runtime.Generation`'s: ``step()``, ``progress``, ``done``, ``result``), and the
functions that run them.

Speech features ``(T, Dx)`` at 20 fps in; positions ``(T, 45, 3)`` float32 model space out.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from ..common.errors import GestureError
from ..model import runtime
from ..motion.skeleton import N_JOINTS
from ..speech import features, vad
from .activity import _Activity, rest_frames
from .blend import _cut_runs, _render, _valid_starts
from .options import _BLOCK, DEFAULT_STYLE, STYLES, MatchOptions
from .query import _check_library, _embedding_frames, _motion_frames, _offsets, _predicted_embedding, _windows
from .search import _Search


class _ModelGeneration:
    """The 'model' style: :class:`runtime.Generation` plus the pose amplitude scales around."""

    def __init__(self, model: runtime.GestureModel, speech: np.ndarray, *, chunk_frames: int):
        self._job = runtime.Generation(model, speech, chunk_frames=chunk_frames)
        self.mean_pose = model.motion_norm.mean.reshape(N_JOINTS, 3).astype(np.float32)
        self.style = "model"

    def step(self) -> bool:
        return self._job.step()

    def __getattr__(self, name):  # progress, done, total_steps, steps_done, result, n_frames
        return getattr(self._job, name)


class MatchedGeneration:
    """The 'matched' style, step by step: model chunks, then the features, the search blocks and
    the blend. Same interface as :class:`runtime.Generation`; :attr:`mean_pose` is the library's."""

    def __init__(self, model: runtime.GestureModel, speech: np.ndarray, library, options: MatchOptions,
                 *, chunk_frames: int = 2048, voice: np.ndarray | None = None,
                 mfcc: np.ndarray | None = None, avoid=None):
        self.options = options.checked()
        if isinstance(chunk_frames, bool) or not isinstance(chunk_frames, (int, np.integer)) or chunk_frames < 1:
            raise GestureError(f"chunk_frames must be a whole number >= 1, got {chunk_frames!r}")
        self._lib = _check_library(library)
        self.model = model
        self._job = runtime.Generation(model, speech, chunk_frames=chunk_frames)  # checks the speech
        self.speech = self._job.speech
        self.n_frames = self._job.n_frames
        self.voice = _check_voice(voice, self.n_frames)
        self.rest = rest_frames(self.voice, self.options.pause_seconds) if self.options.rest \
            else np.zeros(self.n_frames, bool)
        self.chunk_frames = int(chunk_frames)
        self.mfcc = None
        if self.options.speech_weight > 0:
            if self._lib.speech is None:
                raise GestureError("speech_weight needs a library with its speech "
                                   "(library build --speech, sources with their audio beside them)")
            m = None if mfcc is None else np.asarray(mfcc, dtype=np.float32)
            if m is None or m.ndim != 2 or m.shape[1] != 39 or abs(len(m) - self.n_frames) > 4:
                raise GestureError(f"speech_weight needs the input's MFCC ({self.n_frames}, 39) "
                                   f"(features.mfcc of the same audio), got {None if m is None else m.shape}")
            if len(m) < self.n_frames:
                m = np.concatenate([m, np.repeat(m[-1:], self.n_frames - len(m), axis=0)])
            self.mfcc = features.Standardiser.fit(m[:self.n_frames]).apply(m[:self.n_frames])
        self.mean_pose = self._lib.mean_pose
        self.style = "matched"
        _valid_starts(self._lib, min(self.options.hop, self.n_frames))  # fail before any work
        if self.options.query != "motion":
            if model.system != "d-dcccae" or "motion_encoder" not in model.meta.get("networks", {}):
                raise GestureError(f"query {self.options.query!r} needs a d-dcccae model with a motion "
                                   f"encoder g; {model.path} has none (use query='motion')")
        n_dec = -(-self.n_frames // self.options.hop)
        self._blocks_per_step = max(1, (self.chunk_frames // self.options.hop) // _BLOCK)
        n_search = -(-(-(-n_dec // _BLOCK)) // self._blocks_per_step)
        self.total_steps = self._job.total_steps + 1 + n_search + 1
        self.steps_done = 0
        self.result: np.ndarray | None = None
        self.query_positions: np.ndarray | None = None  # the model's output, kept for inspection
        self.path: np.ndarray | None = None              # library start frame per decision
        self._search: _Search | None = None
        self.avoid = None
        self.set_avoid(avoid)

    @property
    def progress(self) -> float:
        return self.steps_done / self.total_steps

    @property
    def done(self) -> bool:
        return self.result is not None

    def set_avoid(self, paths) -> None:
        """Other characters' ``path`` (library start frame per decision, same length) to keep
        away from (``make_generation(avoid=)``); before the search starts. None or [] clears it."""
        if self._search is not None or self.path is not None:
            raise GestureError("avoid must be set before the search starts")
        if paths is None or len(paths) == 0:
            self.avoid = None
            return
        n_dec = -(-self.n_frames // self.options.hop)
        arrays = [np.asarray(p, dtype=np.int64).reshape(-1) for p in paths]
        if any(len(p) != n_dec for p in arrays):
            raise GestureError(f"avoid: each path must have {n_dec} decisions (another character's "
                               f"MatchedGeneration.path of the same length), got {[len(p) for p in arrays]}")
        self.avoid = np.stack(arrays)

    def step(self) -> bool:
        """Run one step; True once :attr:`result` is ready."""
        if self.result is not None:
            return True
        if not self._job.done:
            self._job.step()
        elif self._search is None:
            self._prepare()
        elif not self._search.done:
            for _ in range(self._blocks_per_step):
                if self._search.done:
                    break
                self._search.run_block()
        else:
            self._finish()
        self.steps_done = min(self.steps_done + 1, self.total_steps)
        return self.result is not None

    def _prepare(self) -> None:
        o, lib = self.options, self._lib
        self.query_positions = self._job.result
        T = self.n_frames
        lib_starts = np.concatenate([np.unique(lib.start), [lib.n]])
        offsets = _offsets(o.window)
        dec = np.arange(0, T, o.hop)
        parts_q, parts_l, frames_l = [], [], None
        gestures = ~lib.idle  # the standardisation describes gestures, not rests
        if o.query in ("motion", "both"):
            fq = _motion_frames(self.query_positions, np.array([0, T]), lib, fit=~self.rest)
            fl = _motion_frames(lib.positions, lib_starts, lib, fit=gestures)
            wq = (1.0 - o.embedding_weight if o.query == "both" else 1.0) * (1.0 - o.speech_weight)
            parts_q.append(np.sqrt(wq) * _windows(fq, dec, np.full(len(dec), T - 1), offsets))
            parts_l.append(np.sqrt(wq) * _windows(fl, np.arange(lib.n), lib.end - 1, offsets))
            frames_l = fl
        if o.query in ("embedding", "both"):
            eq = _predicted_embedding(self.model, self.speech, self.chunk_frames)
            el = _embedding_frames(self.model, lib)
            we = (o.embedding_weight if o.query == "both" else 1.0) * (1.0 - o.speech_weight)
            parts_q.append(np.sqrt(we) * _windows(eq, dec, np.full(len(dec), T - 1), offsets))
            parts_l.append(np.sqrt(we) * _windows(el, np.arange(lib.n), lib.end - 1, offsets))
        if o.speech_weight > 0:  # the input's speech against the library's own
            ws = np.sqrt(o.speech_weight)
            parts_q.append(ws * _windows(self.mfcc, dec, np.full(len(dec), T - 1), offsets))
            parts_l.append(ws * _windows(lib.speech, np.arange(lib.n), lib.end - 1, offsets))
        if frames_l is None:  # the transition cost always compares poses and velocities
            frames_l = _motion_frames(lib.positions, lib_starts, lib, fit=gestures)
        q = np.ascontiguousarray(np.concatenate(parts_q, axis=1), dtype=np.float32)
        L = np.ascontiguousarray(np.concatenate(parts_l, axis=1), dtype=np.float32)
        if o.shape > 0:
            for w in (q, L):
                w /= np.maximum(np.sqrt(np.einsum("nd,nd->n", w, w)), 1e-6)[:, None] ** o.shape
        # the activity object also keeps idle clips out of speech, so it exists whenever the
        # library has idle clips, even with rest off or no activity cost
        activity = _Activity(lib, self.query_positions, self.rest, o, self.avoid) \
            if (o.activity_weight > 0 or self.rest.any() or lib.idle.any() or self.avoid is not None) else None
        self._search = _Search(lib, q, L, frames_l, T, o, activity)

    def _finish(self) -> None:
        o = self.options
        path = self._search.path()
        lengths = np.minimum(o.hop, self.n_frames - np.arange(len(path)) * o.hop)
        self.path = path
        self.result = _render(self._lib, _cut_runs(self._lib, path, lengths), self.n_frames, o.blend_halflife)
        self._search = None


def _load_library(library):
    if library is None or (isinstance(library, str) and library == ""):
        from . import library as library_module  # the bundled library
        return library_module.load()
    if isinstance(library, (str, bytes)) or hasattr(library, "__fspath__"):
        from . import library as library_module
        return library_module.load(library)
    return library


def _check_voice(voice, n_frames: int) -> np.ndarray:
    """The voice activity as ``(n_frames,)`` bool (None: speech throughout)."""
    if voice is None:
        return np.ones(n_frames, bool)
    v = np.asarray(voice)
    if v.ndim != 1 or v.dtype != np.bool_:
        raise GestureError(f"voice must be a (T,) bool array (vad.voice_activity(...).speech), got {v.shape} {v.dtype}")
    if abs(len(v) - n_frames) > 4:  # speech rows and motion frames of one file differ by < 4
        raise GestureError(f"voice has {len(v)} frames, the speech features {n_frames}: not the same audio")
    return vad.fit_frames(v, n_frames)


def make_generation(model: runtime.GestureModel, speech: np.ndarray, *, style: str = DEFAULT_STYLE,
                    library=None, options: MatchOptions = MatchOptions(), chunk_frames: int = 2048,
                    voice: np.ndarray | None = None, mfcc: np.ndarray | None = None, avoid=None):
    """A step-wise generation for speech features ``(T, Dx)`` (``model.speech_features``), T >= 1.

    style: "matched" (motion matching on the model's prediction; default) or "model" (the
    model's output as it is). library: a MotionLibrary, a path to a library ``.npz``, or
    None / "" for the bundled one (ignored for "model"). voice: ``(T,)`` bool, somebody
    speaks (``vad.voice_activity(samples, sr).speech`` of the same audio; None: speech
    throughout, so the character never rests). mfcc: ``(T, 39)`` ``features.mfcc`` of the same
    audio, needed when ``options.speech_weight`` > 0. avoid: the ``path`` of other characters'
    matched generations of the same length and library (a scene): library frames they play at
    a decision cost ``AVOID_COST`` there, so two characters never play the same capture in
    sync. The returned object has the
    :class:`runtime.Generation` interface (``step() -> bool``, ``progress``, ``done``,
    ``total_steps``, ``steps_done``, ``result`` ``(T, 45, 3)`` float32) and ``mean_pose``
    ``(45, 3)``: the pose :func:`apply_amplitude` scales around. Bad options, speech or
    library raise GestureError subclasses before any work.
    """
    if style not in STYLES:
        raise GestureError(f"unknown style {style!r}: choose {' or '.join(STYLES)}")
    if not isinstance(options, MatchOptions):
        raise GestureError(f"options must be MatchOptions, got {type(options).__name__}")
    options.checked()
    if style == "model":
        return _ModelGeneration(model, speech, chunk_frames=chunk_frames)
    return MatchedGeneration(model, speech, _load_library(library), options, chunk_frames=chunk_frames,
                             voice=voice, mfcc=mfcc, avoid=avoid)


def run(job, *, progress: Callable[[float], None] | None = None,
        cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Step a generation to its end; progress(fraction) after each step, cancel() before each
    (True raises :class:`runtime.GenerationCancelled`). Returns ``job.result``."""
    while True:
        if cancel is not None and cancel():
            raise runtime.GenerationCancelled(f"cancelled after {job.steps_done} of {job.total_steps} steps")
        finished = job.step()
        if progress is not None:
            progress(job.progress)
        if finished:
            return job.result


def generate(model: runtime.GestureModel, samples: np.ndarray, sr: int, *, style: str = DEFAULT_STYLE,
             library=None, options: MatchOptions = MatchOptions(), chunk_frames: int = 2048,
             progress: Callable[[float], None] | None = None,
             cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Mono audio ``(n,)`` float32 at ``sr`` Hz -> positions ``(T, 45, 3)`` float32 at 20 fps
    (the voice activity of the same audio decides the pauses, ``vad.voice_activity``)."""
    speech = model.speech_features(samples, sr)
    voice = vad.voice_activity(samples, sr).speech if style == "matched" else None
    mfcc = features.mfcc(samples, sr) if style == "matched" and options.speech_weight > 0 else None
    job = make_generation(model, speech, style=style, library=library,
                          options=options, chunk_frames=chunk_frames, voice=voice, mfcc=mfcc)
    return run(job, progress=progress, cancel=cancel)


def apply_amplitude(positions: np.ndarray, mean_pose: np.ndarray, amplitude: float) -> np.ndarray:
    """The one amplitude rule: ``mean_pose + amplitude · (positions − mean_pose)``.

    positions ``(T, 45, 3)``, mean_pose ``(45, 3)`` (``job.mean_pose``); amplitude >= 0
    (1 = as generated). Returns float32, a new array.
    """
    a = amplitude
    if isinstance(a, bool) or not isinstance(a, (int, float)) or not (math.isfinite(a) and a >= 0):
        raise GestureError(f"amplitude must be a number >= 0, got {a!r}")
    pos = np.asarray(positions, dtype=np.float32)
    mean = np.asarray(mean_pose, dtype=np.float32).reshape(1, N_JOINTS, 3)
    if a == 1.0:
        return pos.copy()
    return (mean + np.float32(a) * (pos - mean)).astype(np.float32)
