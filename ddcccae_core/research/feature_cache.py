"""A corpus's features computed once: a cache keyed by content, filled by parallel processes.

Each take's streams (speech features, Hips-relative positions, voice activity, log energy:
what :func:`dataset.load_take` returns; and the positions' left/right mirror image, which
training with ``mirror = true`` learns from) are stored as plain ``.npy`` files in
``CACHE/<key>/`` and read back memory-mapped (``mmap_mode="r"``, ``allow_pickle=False``):
the ranks of a node that read the same take share its pages in the page cache instead of
each holding a copy, and a second run (another system, a resumed job, another number of
ranks) reads instead of recomputing.

The key is a SHA-256 of what the streams are computed from: the bytes of the audio and of
the BVH file, the speech feature kind, and the source of every module that computes them
(features, audio, bvh, skeleton, vad, metrics, dataset). Renaming or moving a file keeps
its entry; changing a sample, a joint or the code makes a new one. Entries are written to a
temporary folder and renamed into place, so two processes (two ranks, two array tasks)
filling the same entry at once leave one whole entry, and an interrupted fill leaves none.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from . import dataset
from ..common.errors import DatasetError
from ..motion import skeleton

#: Bumped when the layout of an entry changes.
LAYOUT = 2  # 2: with the mirror image
_ARRAYS = ("speech", "motion", "voice", "energy", "mirrored")
#: The modules whose code decides the streams (their source is part of every key).
_SOURCES = ("speech/features.py", "speech/audio.py", "speech/vad.py", "motion/bvh.py", "motion/skeleton.py",
            "research/metrics.py", "research/dataset.py")


def _file_digest(path: Path, h) -> None:
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)


def code_digest() -> str:
    """SHA-256 of the source of the modules that compute a take's streams."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for rel in _SOURCES:
        h.update(rel.encode() + b"\0")
        _file_digest(root / rel, h)
    return h.hexdigest()


def key(pair: dataset.Pair, kind: str, code: str | None = None) -> str:
    """The entry name of one pair's streams: hex SHA-256 of its files' bytes, kind and code."""
    h = hashlib.sha256(f"ddcccae-streams {LAYOUT} {kind} {code or code_digest()}\0".encode())
    for path in (pair.audio, pair.motion):
        _file_digest(path, h)
        h.update(b"\0")
    return h.hexdigest()


def _read(folder: Path, name: str, kind: str) -> dataset.Take:
    arrays = {a: np.load(folder / f"{a}.npy", mmap_mode="r", allow_pickle=False) for a in _ARRAYS}
    return dataset.Take(name, arrays["speech"], arrays["motion"], kind=kind, voice=arrays["voice"],
                        energy=arrays["energy"], mirrored=arrays["mirrored"])


def _fill(pair: dataset.Pair, kind: str, cache: Path, code: str) -> str:
    """Compute one pair's streams into its entry (if not there yet); returns the key."""
    k = key(pair, kind, code)
    final = cache / k
    if (final / "take.json").is_file():
        return k
    take = dataset.load_take(pair, kind=kind)
    take = dataclasses.replace(take, mirrored=skeleton.mirror_positions(take.motion).astype(np.float32))
    tmp = cache / f".tmp-{k}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for a in _ARRAYS:
            np.save(tmp / f"{a}.npy", np.ascontiguousarray(getattr(take, a)), allow_pickle=False)
        # take.json last: an entry is complete when it is there
        (tmp / "take.json").write_text(json.dumps({"layout": LAYOUT, "kind": kind, "frames": take.n_frames,
                                                   "audio": str(pair.audio), "motion": str(pair.motion)}) + "\n")
        try:
            os.rename(tmp, final)
        except OSError:  # another process put the same entry there first: it holds the same streams
            if not (final / "take.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return k


def load_corpus(root, *, kind: str, cache: str | Path, jobs: int = 1, progress: bool = False,
                report=None) -> list[dataset.Take]:
    """:func:`dataset.load_corpus` through the cache: every missing entry computed by ``jobs``
    processes (each pair once), then every take read memory-mapped, sorted by name.
    DatasetError naming the cache folder when it cannot be created or written."""
    cache = Path(cache)
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DatasetError(f"--cache {cache}: cannot create the folder ({err.strerror or err})") from None
    if not os.access(cache, os.W_OK):
        raise DatasetError(f"--cache {cache}: the folder is not writable")
    pairs = dataset.find_pairs(root, report=report)
    code = code_digest()
    if jobs > 1 and len(pairs) > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn, not fork: the parent may hold torch's thread pools
        with ProcessPoolExecutor(max_workers=min(jobs, len(pairs)),
                                 mp_context=multiprocessing.get_context("spawn")) as pool:
            keys = list(dataset._progress(pool.map(_fill, pairs, [kind] * len(pairs), [cache] * len(pairs),
                                                   [code] * len(pairs)), progress, f"features {kind}"))
    else:
        keys = [_fill(p, kind, cache, code) for p in dataset._progress(pairs, progress, f"features {kind}")]
    return [_read(cache / k, p.name, kind) for p, k in zip(pairs, keys)]
