"""Editing a library: a clip's mirrored partner, frames near given positions, and a library
without given frame ranges (the study's leakage exclusion). Frames are 20 fps library frames.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

from ...common.errors import LibraryError
from ...motion.skeleton import N_JOINTS
from .data import FPS, MotionLibrary


def mirror_partner(library: MotionLibrary, c: int) -> int | None:
    """The clip holding clip ``c``'s mirror image (or, for a mirrored clip, its original), or
    None. :func:`from_clips` stores a mirror right after its original (same name, path and
    frames, ``mirrored`` flipped); after :func:`without_frames` an excerpt pairs with the
    excerpt of the same frames: the nearest such clip after an original, before a mirror."""
    sources = library.manifest.get("sources") or []
    if not 0 <= c < len(sources):
        return None
    me = sources[c]
    mirrored = bool(me.get("mirrored"))
    order = range(c + 1, len(sources)) if not mirrored else range(c - 1, -1, -1)
    for other in order:
        e = sources[other]
        if (bool(e.get("mirrored")) != mirrored and all(e.get(k) == me.get(k) for k in
                                                         ("name", "path", "frames", "excerpt"))):
            return other
    return None


def frames_near(library: MotionLibrary, positions: np.ndarray, *, tolerance_cm: float = 1.0,
                chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Which library frames hold (nearly) the poses of ``positions``: every pair (library
    frame, query frame) whose distance, the mean over the library's carried joints of the
    Euclidean joint distance (cm), is at most ``tolerance_cm``.

    positions: ``(T, 45, 3)`` model space (Hips-relative, BVH axes, cm) at any rate. Returns
    ``(library_frames, query_frames)``, two ``(K,)`` int64 arrays, sorted by library frame.
    A library holding the capture itself gives distance 0 (re-proportioned to another
    body, a few hundredths of a cm); the poses of another take are centimetres away.
    """
    joints = np.flatnonzero(library.joint_mask)
    every = len(joints) == N_JOINTS  # no copy of the library's positions to drop joints
    q = np.asarray(positions, dtype=np.float32)
    q = q if every else q[:, joints]
    J = len(joints)
    qf = q.reshape(len(q), -1)
    qn = np.einsum("ij,ij->i", qf, qf)
    # A mean distance <= tol needs sum(d_j^2) <= (sum d_j)^2 <= (J tol)^2: an exact necessary
    # condition that one matrix product tests for every pair; only those pairs are measured.
    # The product is float32 (its rounding, ~1e-7 of |p|^2, is covered by the 1 % slack).
    bound = 1.01 * (J * float(tolerance_cm)) ** 2 + 1.0
    out_l, out_q = [], []
    for a in range(0, library.n_frames, chunk):
        lib = library.positions[a:a + chunk]
        lib = lib if every else lib[:, joints]
        lf = lib.reshape(len(lib), -1)
        d2 = np.einsum("ij,ij->i", lf, lf)[:, None] + qn[None, :] - 2.0 * (lf @ qf.T)
        li, qi = np.nonzero(d2 <= bound)
        for b in range(0, len(li), 65536):
            l_, q_ = li[b:b + 65536], qi[b:b + 65536]
            diff = (lib[l_] - q[q_]).astype(np.float64)
            mean = np.sqrt(np.einsum("kjc,kjc->kj", diff, diff)).mean(axis=-1)
            ok = mean <= tolerance_cm
            out_l.append(l_[ok] + a)
            out_q.append(q_[ok])
    if not out_l:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(out_l).astype(np.int64), np.concatenate(out_q).astype(np.int64)


def without_frames(library: MotionLibrary, ranges: Iterable[tuple[int, int, int]], *,
                   mirror: bool = True, reason: str = "") -> MotionLibrary:
    """``library`` without frames ``[start, end)`` of clip ``clip`` for each ``(clip, start,
    end)`` in ``ranges`` (frames of that clip, 20 fps; clamped to it).

    A clip that loses frames in its middle becomes two clips (before and after), so the
    search never continues across the gap; a clip that loses all its frames is dropped.
    mirror: drop the same frames of each clip's mirror image too (:func:`mirror_partner`;
    it is the same moment, mirrored). Every kept clip keeps its manifest entry (name,
    licence, ``idle`` flag, ...), with its own ``frames``/``seconds`` and ``excerpt``: the
    ``[first, end)`` frames of the original clip it holds; the manifest's ``excluded`` lists
    what was removed (clip name, mirrored, frames of the original clip, ``reason``).
    The reference bone lengths and the joint mask are kept. LibraryError if nothing is left
    or a clip index is out of range.
    """
    n_clips = library.n_clips
    sources = library.manifest.get("sources")
    if not isinstance(sources, list) or len(sources) != n_clips:
        sources = [{"name": f"clip {c}", "frames": int(n)} for c, n in enumerate(np.diff(library.clip_starts))]
    keep = np.ones(library.n_frames, dtype=bool)
    removed: dict[int, list[tuple[int, int]]] = {}
    for clip, start, end in ranges:
        clip = int(clip)
        if not 0 <= clip < n_clips:
            raise LibraryError(f"clip {clip} out of range (the library has {n_clips})")
        for c in [clip] + ([mirror_partner(library, clip)] if mirror else []):
            if c is None:
                continue
            a, b = int(library.clip_starts[c]), int(library.clip_starts[c + 1])
            lo, hi = max(a, a + int(start)), min(b, a + int(end))
            if lo < hi:
                keep[lo:hi] = False
                removed.setdefault(c, []).append((lo - a, hi - a))
    if not removed:
        return library
    if not keep.any():
        raise LibraryError("excluding those frames leaves the library empty")
    starts, out_sources = [0], []
    for c in range(n_clips):
        a, b = int(library.clip_starts[c]), int(library.clip_starts[c + 1])
        kept = keep[a:b]
        if kept.all():
            out_sources.append(sources[c])
            starts.append(starts[-1] + (b - a))
            continue
        # runs of kept frames inside clip c
        edges = np.flatnonzero(np.diff(np.concatenate([[0], kept.view(np.int8), [0]])))
        offset = int((sources[c].get("excerpt") or [0, 0])[0])
        for lo, hi in zip(edges[0::2], edges[1::2]):
            entry = dict(sources[c])
            entry.update(frames=int(hi - lo), seconds=round((hi - lo) / FPS, 3),
                         excerpt=[offset + int(lo), offset + int(hi)])
            out_sources.append(entry)
            starts.append(starts[-1] + int(hi - lo))
    excluded = list(library.manifest.get("excluded") or [])
    for c in sorted(removed):
        offset = int((sources[c].get("excerpt") or [0, 0])[0])
        for lo, hi in sorted(removed[c]):
            excluded.append({"name": sources[c].get("name"), "mirrored": bool(sources[c].get("mirrored")),
                             "frames": [offset + lo, offset + hi], **({"reason": reason} if reason else {})})
    manifest = dict(library.manifest)
    total = int(keep.sum())
    manifest.update(frames=total, clips=len(out_sources), seconds=round(total / FPS, 3),
                    sources=out_sources, excluded=excluded)
    return MotionLibrary(np.ascontiguousarray(library.positions[keep]), np.asarray(starts, dtype=np.int64),
                         np.array(library.joint_mask), manifest, np.array(library.bone_lengths),
                         None if library.speech is None else np.ascontiguousarray(library.speech[keep]))
