"""Rotation maths in numpy: quaternions (w, x, y, z), 3x3 matrices, axis-angle and Euler
angles in Blender's six orders, continuity across frames. Arrays carry any leading shape
``(..., 4)`` / ``(..., 3, 3)``; float64; angles in radians.
"""

from __future__ import annotations

import numpy as np

from ..common.errors import BoneMapError


#: Rotation modes of Blender pose bones.


#: Rotation modes of Blender pose bones.
EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of ``(..., 4)`` quaternions (apply b, then a)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz,
                     aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit quaternions to ``(..., 3, 3)`` rotation matrices."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], axis=-2)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)`` rotation matrices to ``(..., 4)`` unit quaternions with ``w >= 0``."""
    m = np.asarray(m, dtype=np.float64)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Shepperd's method: build from the largest of 4 candidates for precision.
    cands = np.stack([1 + tr, 1 + 2 * m[..., 0, 0] - tr, 1 + 2 * m[..., 1, 1] - tr,
                      1 + 2 * m[..., 2, 2] - tr], axis=-1)
    k = np.argmax(cands, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cands, k[..., None], -1)[..., 0], 1e-300))
    q = np.empty(m.shape[:-2] + (4,))
    m21, m12, m02, m20, m10, m01 = (m[..., 2, 1], m[..., 1, 2], m[..., 0, 2], m[..., 2, 0],
                                    m[..., 1, 0], m[..., 0, 1])
    rows = [
        (s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s),
        ((m21 - m12) / s, s, (m01 + m10) / s, (m02 + m20) / s),
        ((m02 - m20) / s, (m01 + m10) / s, s, (m12 + m21) / s),
        ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, s),
    ]
    for i, row in enumerate(rows):
        sel = k == i
        for c in range(4):
            q[..., c] = np.where(sel, row[c], q[..., c]) if i else row[c]
    q *= 0.5
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` (radians, ``(...)``) about unit ``axis`` ``(..., 3)``."""
    half = 0.5 * np.asarray(angle)
    return np.concatenate([np.cos(half)[..., None], np.sin(half)[..., None] * axis], axis=-1)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` unit quaternions (w, x, y, z) -> ``(..., 4)`` (angle [rad], axis x, y, z),
    as ``PoseBone.rotation_axis_angle`` stores them; the axis of no rotation is +Y."""
    s = np.linalg.norm(q[..., 1:], axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])
    axis = np.where(s[..., None] > 1e-12, q[..., 1:] / np.maximum(s, 1e-300)[..., None], [0.0, 1.0, 0.0])
    return np.concatenate([angle[..., None], axis], axis=-1)


def quat_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking unit vectors ``u`` onto ``v`` (both ``(..., 3)``)."""
    u, v = np.broadcast_arrays(u, v)
    dot = np.einsum("...i,...i->...", u, v)
    q = np.concatenate([(1.0 + dot)[..., None], np.cross(u, v)], axis=-1)
    anti = dot < -1.0 + 1e-9
    if np.any(anti):  # opposite vectors: a half turn about any perpendicular axis
        ua = u[anti]
        ax = np.cross(ua, np.array([1.0, 0.0, 0.0]))
        small = np.linalg.norm(ax, axis=-1) < 1e-6
        ax[small] = np.cross(ua[small], np.array([0.0, 0.0, 1.0]))
        q[anti] = np.concatenate([np.zeros((len(ua), 1)), ax], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def rest_matrix(head, tail, roll: float) -> np.ndarray:
    """A bone's armature-space rest matrix from head, tail (armature units) and roll
    (radians), exactly as Blender computes ``Bone.matrix_local`` (``vec_roll_to_mat3``):
    the shortest rotation from +Y onto the bone, then the roll about the bone.
    Returns ``(4, 4)`` float64. Raises BoneMapError for a zero-length bone."""
    head = np.asarray(head, dtype=np.float64)
    vec = np.asarray(tail, dtype=np.float64) - head
    length = np.linalg.norm(vec)
    if not length > 0:
        raise BoneMapError(f"zero-length bone at {tuple(np.round(head, 6))}")
    x, y, z = vec / length
    theta = 1.0 + y
    theta_alt = x * x + z * z
    if theta > 6.1e-3 or theta_alt > 2.5e-4 ** 2:
        if theta <= 6.1e-3:  # precision near -Y, as Blender does
            theta = theta_alt * 0.5 + theta_alt * theta_alt * 0.125
        b = np.array([[1 - x * x / theta, x, -x * z / theta],
                      [-x, y, -z],
                      [-x * z / theta, z, 1 - z * z / theta]])
    else:  # aligned with -Y: a half turn about Z
        b = np.diag([-1.0, -1.0, 1.0])
    r = quat_to_matrix(quat_from_axis_angle(np.array([x, y, z]), roll))
    m = np.eye(4)
    m[:3, :3] = r @ b
    m[:3, 3] = head
    return m


def _order_axes(order: str) -> tuple[int, int, int, float]:
    i, j, k = ("XYZ".index(c) for c in order)
    parity = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    return i, j, k, parity


def matrix_to_euler(m: np.ndarray, order: str) -> np.ndarray:
    """``(..., 3, 3)`` rotations to ``(..., 3)`` Euler angles (radians, X/Y/Z slots as in
    ``PoseBone.rotation_euler``) for a Blender rotation ``order``; middle angle in ±90°."""
    i, j, k, s = _order_axes(order)
    cj = np.hypot(m[..., i, i], m[..., j, i])
    ok = cj > 1e-9
    a = np.where(ok, np.arctan2(s * m[..., k, j], m[..., k, k]),
                 np.arctan2(-s * m[..., j, k], m[..., j, j]))
    b = np.arctan2(-s * m[..., k, i], cj)
    c = np.where(ok, np.arctan2(s * m[..., j, i], m[..., i, i]), 0.0)
    out = np.empty(m.shape[:-2] + (3,))
    out[..., i], out[..., j], out[..., k] = a, b, c
    return out


def euler_to_matrix(e: np.ndarray, order: str) -> np.ndarray:
    """Inverse of :func:`matrix_to_euler`: ``(..., 3)`` radians to ``(..., 3, 3)``."""
    e = np.asarray(e, dtype=np.float64)
    out = np.broadcast_to(np.eye(3), e.shape[:-1] + (3, 3)).copy()
    for ch in order:  # later axes multiply from the left
        ax = "XYZ".index(ch)
        unit = np.zeros(3)
        unit[ax] = 1.0
        r = quat_to_matrix(quat_from_axis_angle(np.broadcast_to(unit, e.shape), e[..., ax]))
        out = r @ out
    return out


def continuous_euler(m: np.ndarray, order: str) -> np.ndarray:
    """Euler angles for a ``(T, N, 3, 3)`` rotation sequence that never jump. Returns
    ``(T, N, 3)`` radians.

    Each rotation has two Euler solutions, ``e = (a, b, c)`` with the middle angle in ±90°
    and ``(a+π, π-b, c+π)``, each up to 2π shifts. A smooth motion whose middle angle passes
    ±90° shows up in ``e`` as a half-turn jump of both outer angles between two frames: from
    there on the other solution continues it. Those switches are counted (vectorised), the
    chosen solution is then unwrapped along time (2π shifts), as Blender's ``compat`` does.
    """
    i, j, k, _ = _order_axes(order)
    e1 = matrix_to_euler(m, order)
    if len(e1) < 2:
        return e1
    e2 = e1.copy()
    e2[..., i] += np.pi
    e2[..., j] = np.pi - e2[..., j]
    e2[..., k] += np.pi
    wrap = lambda x: (x + np.pi) % (2 * np.pi) - np.pi  # noqa: E731
    da = np.abs(wrap(np.diff(e1[..., i], axis=0)))
    dc = np.abs(wrap(np.diff(e1[..., k], axis=0)))
    flip = (da > np.pi / 2) & (dc > np.pi / 2)
    state = np.concatenate([np.zeros((1,) + flip.shape[1:], bool),
                            (np.cumsum(flip, axis=0) % 2).astype(bool)])
    chosen = np.where(state[..., None], e2, e1)
    return np.unwrap(chosen, axis=0)


def make_continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs along axis 0 of ``(T, ..., 4)`` so consecutive frames never
    have a negative dot product (the same rotations, no interpolation through a flip)."""
    if len(q) < 2:
        return q
    dots = np.einsum("t...i,t...i->t...", q[1:], q[:-1])
    flips = np.concatenate([np.ones((1,) + dots.shape[1:]), np.where(dots < 0, -1.0, 1.0)])
    return q * np.cumprod(flips, axis=0)[..., None]
