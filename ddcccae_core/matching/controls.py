"""The evaluation's controls made from a library: random segments and the library played in
a loop (``docs/metrics.md``). Positions ``(T, 45, 3)`` float32 model space, 20 fps.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..common.errors import GestureError
from .blend import _cut_runs, _render, _valid_starts
from .generation import _load_library
from .options import MatchOptions
from .query import _check_library


#: Frames per window of the random-selection control: the matched default's mean run length
#: on the BEAT validation part (docs/matching.md), so both controls cut about as often.
RANDOM_SEGMENT = 30


def _check_n(n_frames) -> int:
    if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)) or not 1 <= n_frames <= 10**8:
        raise GestureError(f"n_frames must be a whole number from 1 to 10**8, got {n_frames!r}")
    return int(n_frames)


def random_selection(library, n_frames: int, *, seed: int, segment_frames: int = RANDOM_SEGMENT,
                     halflife: float = MatchOptions.blend_halflife) -> np.ndarray:
    """Evaluation control: library windows of ``segment_frames`` chosen uniformly at random
    (seeded) from its gesturing clips (not the idle ones), played with the matched style's
    blending. ``(n_frames, 45, 3)`` float32."""
    n = _check_n(n_frames)
    replace(MatchOptions(), seed=seed).checked()
    lib = _check_library(_load_library(library))
    seg = max(1, min(int(segment_frames), n))
    valid = _valid_starts(lib, seg)
    if (valid & ~lib.idle).any():  # the controls gesture: idle clips are for rests
        valid &= ~lib.idle
    starts = np.nonzero(valid)[0]
    rng = np.random.default_rng([int(seed), 1])
    k = -(-n // seg)
    picks = starts[rng.integers(0, len(starts), k)]
    lengths = np.minimum(seg, n - np.arange(k) * seg)
    return _render(lib, _cut_runs(lib, picks, lengths), n, halflife)


def library_loop(library, n_frames: int, *, halflife: float = MatchOptions.blend_halflife) -> np.ndarray:
    """Evaluation control: the library's gesturing clips (not the idle ones) played in order from
    its first frame, clip after clip, looping, with the matched style's blending at every clip
    change. ``(n_frames, 45, 3)``."""
    n = _check_n(n_frames)
    lib = _check_library(_load_library(library))
    bounds = np.concatenate([np.unique(lib.start), [lib.n]])
    clips = [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if not lib.idle[a]] or \
        [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:])]  # the controls gesture: no idle clips
    runs, t, c = [], 0, 0
    n_clips = len(clips)
    while t < n:
        a, b = clips[c % n_clips]
        length = min(b - a, n - t)
        runs.append((a, length))
        t += length
        c += 1
    return _render(lib, runs, n, halflife)
