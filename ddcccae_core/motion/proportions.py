"""Skeleton geometry of captured positions: bone lengths, units, joints the source lacks
filled in on the Trinity rest chain, and re-proportioning to a reference skeleton
(the decisions are in ``matching/library/__init__.py`` and ``docs/matching.md``).

Positions are model space ``(T, 45, 3)`` (Hips-relative, BVH axes, Y up), centimetres
after :func:`unit_scale`; lengths ``(45,)`` in the same units.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from ..common.errors import LibraryError
from . import skeleton
from .skeleton import N_JOINTS, PARENTS


#: An arm chain (upper arm + forearm) shorter than this many units means the clip is in metres.
METRES_BELOW = 5.0


def _bone_vectors(p: np.ndarray) -> np.ndarray:
    """``(..., 45, 3)`` vector of each joint from its parent (from the Hips origin for Spine)."""
    out = p - p[..., np.maximum(PARENTS, 0), :]
    out[..., PARENTS < 0, :] = p[..., PARENTS < 0, :]
    return out


def bone_lengths(positions: np.ndarray) -> np.ndarray:
    """``(45,)`` float64 median over frames of each joint's distance to its parent (Spine: to
    the Hips origin). positions: ``(T, 45, 3)`` model space."""
    bones = _bone_vectors(np.asarray(positions, dtype=np.float64))
    norms = np.sqrt(np.einsum("...i,...i->...", bones, bones))
    return np.median(np.ascontiguousarray(norms.T), axis=1)  # joint-major: ~3x faster


def _children() -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in range(N_JOINTS)]
    for j, p in enumerate(PARENTS):
        if p >= 0:
            kids[int(p)].append(j)
    return kids


_CHILDREN = _children()


@lru_cache(maxsize=1)
def _rest() -> np.ndarray:
    """``(45, 3)`` float64 rest positions of the model joints on the Trinity skeleton
    (``bvh.trinity_rest()``, cm, Hips-relative); read-only, parsed once."""
    from . import bvh

    rest = bvh.trinity_rest()
    pos = bvh.forward_kinematics(rest)[0]
    out = pos[skeleton.joint_indices(rest.names)] - pos[rest.root_index()]
    out.flags.writeable = False
    return out


def _swing(u: np.ndarray, v: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Rotate the fixed vector ``o (3,)`` by the smallest rotation taking the unit vector
    ``u (3,)`` onto each unit vector ``v (T, 3)``; returns ``(T, 3)``."""
    c = v @ u
    w = np.cross(np.broadcast_to(u, v.shape), v)
    out = o * c[:, None] + np.cross(w, o) + w * ((w @ o) / np.maximum(1.0 + c, 1e-12))[:, None]
    opposite = c < -1.0 + 1e-9
    if np.any(opposite):  # half a turn about any axis perpendicular to u
        a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        out[opposite] = 2.0 * (a @ o) * a - o
    return out


def fill_missing(positions: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Fill in the joints a source lacks (module docstring, "Filled joints").

    positions: ``(T, 45, 3)`` model space; rows of joints outside ``mask (45,) bool`` are
    ignored (may be NaN). Returns ``(T, 45, 3)`` float64 with every joint finite; carried
    joints are unchanged.
    """
    out = np.array(positions, dtype=np.float64)
    rest = _rest()
    rest_bone = _bone_vectors(rest)
    rest_len = np.linalg.norm(rest_bone, axis=-1)
    present = np.array(mask, dtype=bool)
    n = out.shape[0]
    for j in range(N_JOINTS):  # parents come before their children in JOINTS
        if present[j]:
            continue
        parent = int(PARENTS[j])
        # Down the primary chain (first child) to the nearest carried joint.
        k, target = j, None
        while _CHILDREN[k]:
            k = _CHILDREN[k][0]
            if present[k]:
                target = k
                break
        if target is not None:
            out[:, j] = _between(out, present, rest, j, target)
        else:
            start = out[:, parent] if parent >= 0 else np.zeros((n, 3))
            out[:, j] = start + _turned_rest_offset(out, present, rest_bone, rest_len, j)
    return out


def _between(out, present, rest, j, target) -> np.ndarray:
    """``(T, 3)``: joint ``j`` between its nearest carried ancestor A (or the Hips origin) and
    the carried joint ``target`` below it: the Trinity rest chain from A to ``target``, turned
    (smallest rotation) and scaled so that its ends land on A and ``target``."""
    a = int(PARENTS[j])
    while a >= 0 and not present[a]:
        a = int(PARENTS[a])
    start = out[:, a] if a >= 0 else np.zeros((out.shape[0], 3))
    rest_start = rest[a] if a >= 0 else np.zeros(3)
    rest_span = rest[target] - rest_start
    rest_norm = np.linalg.norm(rest_span)
    span = out[:, target] - start
    norm = np.linalg.norm(span, axis=-1)
    if rest_norm < 1e-9:  # degenerate rest chain: halfway
        return start + 0.5 * span
    v = span / np.maximum(norm, 1e-12)[:, None]
    turned = _swing(rest_span / rest_norm, v, rest[j] - rest_start)
    return start + turned * (norm / rest_norm)[:, None]


def _turned_rest_offset(out, present, rest_bone, rest_len, j) -> np.ndarray:
    """``(T, 3)``: joint ``j``'s Trinity rest offset turned and scaled like the nearest
    carried bone above it (both ends carried) that has a length in the rest pose and in the
    clip. One rotation for a whole filled subtree (a hand's fingers), so it keeps its shape."""
    a = int(PARENTS[j])
    while a >= 0:
        p = int(PARENTS[a])
        if not (present[a] and (p < 0 or present[p])):
            a = p
            continue
        bone = out[:, a] - (out[:, p] if p >= 0 else 0.0)
        length = np.linalg.norm(bone, axis=-1)
        if rest_len[a] > 1e-6 and np.median(length) > 1e-6:
            v = bone / np.maximum(length, 1e-12)[:, None]
            u = rest_bone[a] / rest_len[a]
            scale = (length / rest_len[a])[:, None]
            return _swing(u, v, rest_bone[j]) * scale
        a = p
    return np.broadcast_to(rest_bone[j], (out.shape[0], 3)).copy()


def unit_scale(lengths: np.ndarray) -> float:
    """100.0 if a clip's arm chain (upper arm + forearm, mean of both sides) is shorter than
    5 units (metres), else 1.0 (centimetres). lengths: ``(45,)`` its :func:`bone_lengths`."""
    chain = np.mean([lengths[skeleton.JOINT_INDEX[f"{s}{j}"]] for s in ("Right", "Left")
                     for j in ("ForeArm", "Hand")]) * 2.0
    if not chain > 0:
        raise LibraryError("the arm joints do not move apart (zero-length arms)")
    return 100.0 if chain < METRES_BELOW else 1.0


def reproportion(positions: np.ndarray, reference: np.ndarray, lengths: np.ndarray | None = None) -> np.ndarray:
    """Re-proportion ``(T, 45, 3)`` positions to the ``(45,)`` reference bone lengths: each
    bone vector is scaled by ``reference / clip median length`` (bones of zero length stay
    zero) and the chain rebuilt from the Hips outwards. Directions are kept. Returns
    float64; a clip whose lengths already equal the reference comes back unchanged.
    lengths: the clip's own :func:`bone_lengths` if already known."""
    p = np.asarray(positions, dtype=np.float64)
    src = bone_lengths(p) if lengths is None else lengths
    scale = np.where(src > 1e-9, np.asarray(reference, dtype=np.float64) / np.maximum(src, 1e-9), 1.0)
    if np.all(scale == 1.0):
        return p.copy()
    bones = _bone_vectors(p)
    out = np.empty_like(p)
    for j in range(N_JOINTS):
        parent = int(PARENTS[j])
        out[:, j] = (out[:, parent] if parent >= 0 else 0.0) + scale[j] * bones[:, j]
    return out
