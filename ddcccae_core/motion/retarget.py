"""Retarget the model's 45 joint positions onto any humanoid rig (numpy only, no bpy).

The model outputs joint *positions*; rigs are driven by bone *rotations*. This module turns
``(T, 45, 3)`` positions into per-bone local rotations ``(T, B, 4)`` for a rig given as plain
arrays (:class:`RigRest`), using directions only, never lengths:

* For each mapped bone, in hierarchy order, the **swing** turns the bone's rest direction
  (its head towards the head of the bone mapped to the *next mapped joint down the chain*)
  onto the target direction (that joint towards the next mapped joint), in the parent's
  posed frame. A rig with fewer spine or neck bones than the skeleton simply skips joints.
* The **twist** about that direction comes from a third point where the skeleton gives
  one: the palm line (index base to pinky base) for each hand, of which the forearm takes
  :data:`FOREARM_TWIST` (pronation happens along the forearm), and the shoulder line (left
  arm to right arm) for the spine bones, shared equally between them so the spine turns
  evenly. Shares are taken of the angle unwrapped in time, so they never jump.
* *Companion* bones turn with a mapped bone by the same armature-space rotation (a hand made
  of sibling palm bones); *mapped parents* solve control rigs whose FK controls follow each
  other through constraint-driven helper bones (:func:`with_mapped_parents`).
* A mapped bone with no mapped joint below it but a skeleton child (a hand without finger
  bones) swings its own Y axis (head to tail) onto the joint-to-child direction. A mapped
  leaf of the skeleton (Head, the third finger joints) keeps its rest pose relative to its
  parent: the positions say nothing about it.

Spaces. *Model space* is BVH axes: X to the character's left, Y up, Z forward, any unit.
*Armature space* is the rig's own (``Bone.matrix_local``): Blender-made rigs are Z-up and
face -Y; FBX/glTF imports are usually Y-up inside an object rotated by 90°, often with
scale 0.01 or 100 on the object. Because only directions are used, units and every
object-level scale or rotation drop out. The one rotation that matters, model axes to
armature axes, is read from the rig's rest pose (:func:`model_to_armature`): left = right
arm to left arm, up = lowest spine bone to the neck/head; when that frame is within 25° of
an axis-aligned one it is snapped to it (rigs are built axis-aligned; a rest spine that
leans forward must not tilt the motion). Callers may pass their own ``model_axes``.

Pose convention (Blender's): a pose bone's armature-space matrix is
``P[b] = P[parent] @ inv(rest[parent]) @ rest[b] @ basis[b]``; the solver writes the
rotation part of ``basis`` for the mapped bones and keeps every other bone's ``basis`` as
given (``RigRest.pose_basis``, default identity) — unmapped bones are never touched.

Quaternions are ``(w, x, y, z)``, as ``PoseBone.rotation_quaternion``. Output is continuous
in time (no sign flips); bones in an Euler rotation mode also get continuous Euler angles
(no 360° jumps, the equivalent solution nearest the previous frame is chosen). Degenerate
frames (coincident joints, a palm line along the hand) keep the previous frame's direction
or twist (the rest one before the first good frame): the output is never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..common.errors import BoneMapError, SkeletonError


#: Rotation modes of Blender pose bones.
from .rotations import (
    EULER_ORDERS,
    continuous_euler,
    make_continuous,
    matrix_to_quat,
    quat_between,
    quat_from_axis_angle,
    quat_mul,
    quat_to_axis_angle,
    quat_to_matrix,
    rest_matrix,
)
from .skeleton import JOINT_INDEX, JOINTS, N_JOINTS, PARENT_NAMES


ROTATION_MODES = ("QUATERNION", "AXIS_ANGLE") + EULER_ORDERS


#: Directions shorter than this (relative to the motion's size) count as degenerate.
_EPS_REL = 1e-6


#: A rest frame within this angle of an axis-aligned frame is snapped to it.
_SNAP_DEG = 25.0


def _chain_children() -> dict[str, tuple[str, ...]]:
    """Each joint's child joints in the order tried as its "next joint down the chain"."""
    out = {"Spine": ("Spine1",), "Spine1": ("Spine2",), "Spine2": ("Spine3",),
           "Spine3": ("Neck",), "Neck": ("Neck1",), "Neck1": ("Head",), "Head": ()}
    for side in ("Right", "Left"):
        out[f"{side}Shoulder"] = (f"{side}Arm",)
        out[f"{side}Arm"] = (f"{side}ForeArm",)
        out[f"{side}ForeArm"] = (f"{side}Hand",)
        # The hand points at the middle finger's base; ring/index stand in when it is absent.
        out[f"{side}Hand"] = tuple(f"{side}Hand{f}1" for f in ("Middle", "Ring", "Index"))
        for finger in ("Thumb", "Index", "Middle", "Ring", "Pinky"):
            out[f"{side}Hand{finger}1"] = (f"{side}Hand{finger}2",)
            out[f"{side}Hand{finger}2"] = (f"{side}Hand{finger}3",)
            out[f"{side}Hand{finger}3"] = ()
    return out


#: Joint -> the joints that continue its chain (first = the skeleton's own child).
CHAIN_CHILDREN: dict[str, tuple[str, ...]] = _chain_children()


#: The spine joints that share the shoulder-line twist, bottom to top.
SPINE_JOINTS = ("Spine", "Spine1", "Spine2", "Spine3")


#: Share of the hand's turn about the forearm axis (pronation) taken by the forearm bone;
#: the hand keeps the rest. Half and half keeps a skinned wrist from collapsing.
FOREARM_TWIST = 0.5


@dataclass(frozen=True)
class RigRest:
    """A rig's rest pose as plain arrays (what ``addon.armature.read_rig`` returns).

    names: ``(B,)`` bone names, unique. parents: ``(B,)`` index of each bone's parent, -1 for
    roots. matrices: ``(B, 4, 4)`` armature-space rest matrices (``Bone.matrix_local``: Y is
    head to tail, translation is the head). lengths: ``(B,)`` bone lengths, armature units.
    rotation_modes: ``(B,)`` pose-bone rotation modes (``QUATERNION``, ``AXIS_ANGLE``, an
    Euler order). pose_basis: ``(B, 4, 4)`` current ``PoseBone.matrix_basis``, kept for every
    bone the solver does not drive (None = identity, the rest pose).
    """

    names: tuple[str, ...]
    parents: np.ndarray
    matrices: np.ndarray
    lengths: np.ndarray
    rotation_modes: tuple[str, ...] = ()
    pose_basis: np.ndarray | None = None
    order: np.ndarray = field(init=False, repr=False)  # bone indices, parents first

    def __post_init__(self):
        names = tuple(self.names)
        n = len(names)
        object.__setattr__(self, "names", names)
        dup = sorted({x for x in names if names.count(x) > 1})
        if dup:
            raise BoneMapError(f"rig has duplicate bone names: {', '.join(dup)}")
        parents = np.asarray(self.parents, dtype=np.int64).reshape(-1)
        mats = np.asarray(self.matrices, dtype=np.float64)
        lengths = np.asarray(self.lengths, dtype=np.float64).reshape(-1)
        if parents.shape != (n,) or mats.shape != (n, 4, 4) or lengths.shape != (n,):
            raise BoneMapError(f"rig arrays disagree: {n} names, parents {parents.shape}, "
                               f"matrices {mats.shape}, lengths {lengths.shape}")
        if not np.all(np.isfinite(mats)):
            raise BoneMapError("rig rest matrices contain NaN or Inf")
        if np.any((parents < -1) | (parents >= n)):
            raise BoneMapError("rig parent index out of range")
        modes = tuple(self.rotation_modes) or ("QUATERNION",) * n
        if len(modes) != n:
            raise BoneMapError(f"{len(modes)} rotation modes for {n} bones")
        bad = [f"{nm} ({md})" for nm, md in zip(names, modes) if md not in ROTATION_MODES]
        if bad:
            raise BoneMapError(f"unknown rotation mode: {', '.join(bad)}")
        basis = (np.broadcast_to(np.eye(4), (n, 4, 4)).copy() if self.pose_basis is None
                 else np.asarray(self.pose_basis, dtype=np.float64))
        if basis.shape != (n, 4, 4):
            raise BoneMapError(f"pose_basis has shape {basis.shape}, expected {(n, 4, 4)}")
        depth = np.zeros(n, np.int64)
        for b in range(n):  # depth by walking up; a cycle would never end
            p, d = parents[b], 0
            while p >= 0:
                d += 1
                p = parents[p]
                if d > n:
                    raise BoneMapError(f"bone hierarchy has a cycle through {names[b]!r}")
            depth[b] = d
        order = np.argsort(depth, kind="stable")
        for name, value in (("parents", parents), ("matrices", mats), ("lengths", lengths),
                            ("rotation_modes", modes), ("pose_basis", basis), ("order", order)):
            object.__setattr__(self, name, value)

    @classmethod
    def from_heads_tails(cls, names, parents, heads, tails, rolls=None, *,
                         rotation_modes=(), pose_basis=None) -> "RigRest":
        """Build from edit-bone data: heads/tails ``(B, 3)`` in armature space, rolls ``(B,)``
        radians (Blender's convention, see :func:`rest_matrix`)."""
        heads = np.asarray(heads, dtype=np.float64)
        tails = np.asarray(tails, dtype=np.float64)
        rolls = np.zeros(len(heads)) if rolls is None else np.asarray(rolls, dtype=np.float64)
        mats = []
        for name, h, t, r in zip(names, heads, tails, rolls):
            try:
                mats.append(rest_matrix(h, t, r))
            except BoneMapError:
                raise BoneMapError(f"bone {name!r} has zero length (head = tail = "
                                   f"{tuple(np.round(h, 6))})") from None
        return cls(tuple(names), parents, np.array(mats).reshape(-1, 4, 4),
                   np.linalg.norm(tails - heads, axis=-1), rotation_modes, pose_basis)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise BoneMapError(f"rig has no bone named {name!r}") from None

    @property
    def heads(self) -> np.ndarray:
        """``(B, 3)`` rest heads in armature space."""
        return self.matrices[:, :3, 3]


@dataclass(frozen=True)
class RetargetResult:
    """Solved rotations for every bone of the rig.

    quaternions: ``(T, B, 4)`` float64 local rotations (w, x, y, z), the rotation part of
    ``PoseBone.matrix_basis``; undriven bones carry their ``pose_basis`` rotation unchanged.
    eulers: ``(T, B, 3)`` radians, continuous, filled for driven bones in an Euler mode (zeros
    elsewhere). driven: ``(B,)`` bool, the bones to key. unmapped_joints: model joints the
    map does not place on this rig. model_axes: ``(3, 3)`` model-to-armature rotation used.
    """

    names: tuple[str, ...]
    quaternions: np.ndarray
    eulers: np.ndarray
    driven: np.ndarray
    rotation_modes: tuple[str, ...]
    unmapped_joints: tuple[str, ...]
    model_axes: np.ndarray
    joint_of_bone: dict[str, str]

    def driven_names(self) -> list[str]:
        return [n for n, d in zip(self.names, self.driven) if d]

    def channel(self, bone: str) -> tuple[str, np.ndarray]:
        """What to key on one bone: (``'rotation_quaternion'``, ``(T, 4)``),
        (``'rotation_euler'``, ``(T, 3)``) or (``'rotation_axis_angle'``, ``(T, 4)`` angle
        first), following the bone's rotation mode."""
        b = self.names.index(bone)
        mode = self.rotation_modes[b]
        if mode in EULER_ORDERS:
            return "rotation_euler", self.eulers[:, b]
        q = self.quaternions[:, b]
        if mode == "AXIS_ANGLE":
            return "rotation_axis_angle", quat_to_axis_angle(q)
        return "rotation_quaternion", q


def _unit_or_fill(v: np.ndarray, fallback: np.ndarray, eps: float) -> np.ndarray:
    """Normalise ``(T, 3)`` rows; rows shorter than ``eps`` take the previous good row
    (``fallback`` ``(3,)`` or ``(T, 3)`` before the first good one)."""
    n = np.linalg.norm(v, axis=-1)
    good = n > eps
    out = v / np.where(good, n, 1.0)[:, None]
    if good.all():
        return out
    idx = np.where(good, np.arange(len(v)), -1)
    idx = np.maximum.accumulate(idx)
    fb = np.broadcast_to(fallback, v.shape)
    return np.where((idx >= 0)[:, None], out[np.maximum(idx, 0)], fb)


def _fill_angle(angle: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Forward-fill ``(T,)`` angles where ``good`` is False (0 before the first good one)."""
    if good.all():
        return angle
    idx = np.maximum.accumulate(np.where(good, np.arange(len(angle)), -1))
    return np.where(idx >= 0, angle[np.maximum(idx, 0)], 0.0)


def _first_mapped(joints, where: dict[str, int]) -> str | None:
    for j in joints:
        if j in where:
            return j
    return None


def chain_target(joint: str, mapped) -> tuple[str | None, str | None]:
    """The joint whose mapped bone's head the bone of ``joint`` points at (the next mapped
    joint down the chain), and the skeleton child used when none is mapped.
    Returns (mapped chain joint or None, skeleton child joint or None)."""
    frontier = list(CHAIN_CHILDREN[joint])
    first_child = frontier[0] if frontier else None
    while frontier:
        hit = _first_mapped(frontier, mapped)
        if hit is not None:
            return hit, first_child
        nxt = CHAIN_CHILDREN[frontier[0]]  # follow the skeleton's own line downwards
        frontier = list(nxt)
    return None, first_child


def _shoulder_line(mapped) -> tuple[str, str] | None:
    for part in ("Arm", "Shoulder", "ForeArm"):
        if f"Left{part}" in mapped and f"Right{part}" in mapped:
            return f"Right{part}", f"Left{part}"
    return None


def _palm_line(side: str, mapped) -> tuple[str, str] | None:
    a = _first_mapped((f"{side}HandIndex1", f"{side}HandMiddle1"), mapped)
    b = _first_mapped((f"{side}HandPinky1", f"{side}HandRing1"), mapped)
    return (b, a) if a and b else None  # pinky side -> index side


def model_to_armature(rig: RigRest, bone_map: dict[str, str]) -> np.ndarray:
    """The ``(3, 3)`` rotation taking model-space vectors (X left, Y up, Z forward) to the
    rig's armature space, read from its rest pose: left from the right to the left arm
    (shoulders / forearms / hands if needed), up from the lowest mapped spine joint to the
    highest mapped neck/head joint, snapped to the nearest axis-aligned frame within 25°."""
    heads = rig.heads
    h = {j: heads[rig.index(b)] for j, b in bone_map.items()}
    left = None
    for part in ("Arm", "Shoulder", "ForeArm", "Hand"):
        if f"Left{part}" in h and f"Right{part}" in h:
            v = h[f"Left{part}"] - h[f"Right{part}"]
            if np.linalg.norm(v) > 1e-12:
                left = v
                break
    low = _first_mapped(SPINE_JOINTS + ("Neck",), h)
    high = _first_mapped(("Head", "Neck1", "Neck", "Spine3", "Spine2"), h)
    up = None
    if low and high and low != high:
        up = h[high] - h[low]
    if left is None or up is None or np.linalg.norm(up) < 1e-12:
        raise BoneMapError(
            "cannot tell the rig's left and up from its rest pose: map both arms (or shoulders) "
            "and at least two of the spine/neck/head joints, or pass model_axes")
    x = left / np.linalg.norm(left)
    y = up - x * (up @ x)
    if np.linalg.norm(y) < 1e-9 * np.linalg.norm(up):
        raise BoneMapError("the rig's spine is parallel to its shoulder line in the rest pose")
    y /= np.linalg.norm(y)
    frame = np.stack([x, y, np.cross(x, y)], axis=1)  # columns: model X, Y, Z in armature
    snapped = np.zeros((3, 3))
    for c in range(3):
        a = np.argmax(np.abs(frame[:, c]))
        snapped[a, c] = np.sign(frame[a, c])
    if abs(np.linalg.det(snapped) - 1) < 1e-9:
        cos = (np.trace(snapped.T @ frame) - 1) / 2
        if np.degrees(np.arccos(np.clip(cos, -1, 1))) <= _SNAP_DEG:
            return snapped
    return frame


def check_positions(positions) -> np.ndarray:
    """Validate ``(T, 45, 3)`` model-space positions; returns float64. SkeletonError names
    the first non-finite frame and joint."""
    pos = np.asarray(positions)
    if pos.ndim != 3 or pos.shape[1:] != (N_JOINTS, 3) or pos.shape[0] < 1:
        raise SkeletonError(f"expected joint positions of shape (T, {N_JOINTS}, 3) with T >= 1, "
                            f"got {pos.shape}")
    pos = pos.astype(np.float64, copy=False)
    bad = ~np.isfinite(pos).all(-1)
    if bad.any():
        t, j = map(int, np.argwhere(bad)[0])
        raise SkeletonError(f"joint positions contain NaN/Inf ({int(bad.sum())} values), first at "
                            f"frame {t}, joint {JOINTS[j]}")
    return pos


def check_bone_map(rig: RigRest, bone_map: dict[str, str]) -> dict[str, int]:
    """Validate a resolved joint -> bone map against the rig; returns joint -> bone index.
    BoneMapError names unknown joints, missing bones, bones used twice, zero-length bones
    and rest poses where a bone's head coincides with the next mapped one."""
    if not bone_map:
        raise BoneMapError("the bone map places none of the 45 joints on this rig")
    unknown = [j for j in bone_map if j not in JOINT_INDEX]
    if unknown:
        raise BoneMapError(f"bone map names unknown joints: {', '.join(map(repr, unknown))}")
    missing = [f"{j} -> {b!r}" for j, b in bone_map.items() if b not in rig.names]
    if missing:
        raise BoneMapError(f"bone map names bones this rig does not have: {', '.join(missing)}")
    used: dict[str, list[str]] = {}
    for j, b in bone_map.items():
        used.setdefault(b, []).append(j)
    twice = [f"{b!r} ({', '.join(js)})" for b, js in used.items() if len(js) > 1]
    if twice:
        raise BoneMapError(f"bone map uses a bone for more than one joint: {'; '.join(twice)}")
    where = {j: rig.index(b) for j, b in bone_map.items()}
    scale = max(float(np.ptp(rig.heads, axis=0).max()), 1e-300)
    for j, b in where.items():
        if not rig.lengths[b] > 1e-9 * scale:
            raise BoneMapError(f"bone {rig.names[b]!r} (joint {j}) has zero length")
    for j, b in where.items():
        c, _ = chain_target(j, where)
        if c is not None and np.linalg.norm(rig.heads[where[c]] - rig.heads[b]) <= 1e-9 * scale:
            raise BoneMapError(f"bones {rig.names[b]!r} ({j}) and {rig.names[where[c]]!r} ({c}) "
                               f"have the same rest head: no direction to aim along")
    # A mapped bone must sit above the bone of its chain target in the rig's hierarchy,
    # otherwise rotating it cannot move that bone.
    for j, b in where.items():
        c, _ = chain_target(j, where)
        if c is None:
            continue
        p = rig.parents[where[c]]
        while p >= 0 and p != b:
            p = rig.parents[p]
        if p != b:
            raise BoneMapError(f"bone {rig.names[where[c]]!r} ({c}) is not below "
                               f"{rig.names[b]!r} ({j}) in the rig's hierarchy (a control rig "
                               f"whose controls follow through helper bones needs its preset's "
                               f"mapped_parents)")
    return where


def with_mapped_parents(rig: RigRest, bone_map: dict[str, str]) -> RigRest:
    """The rig with each mapped bone re-parented to the bone of its nearest mapped ancestor
    joint (the lowest mapped bone keeps its own parent).

    For control rigs whose FK controls are chained through constraint-driven helper bones
    rather than parented to each other (Rigify's generated rig: ``spine_fk.003`` sits under
    ``MCH-spine.003``, which copies the chest): with its FK switches set so the helpers
    follow, each control moves exactly as if parented to the previous one. Rest matrices
    are unchanged; only the chain the solver propagates through differs.
    """
    where = {j: rig.index(b) for j, b in bone_map.items() if j in JOINT_INDEX}
    parents = rig.parents.copy()
    for j, b in where.items():
        p = PARENT_NAMES[j]
        while p in JOINT_INDEX and p not in where:
            p = PARENT_NAMES[p]
        if p in where:
            parents[b] = where[p]
    return RigRest(rig.names, parents, rig.matrices, rig.lengths, rig.rotation_modes, rig.pose_basis)


def solve(positions, rig: RigRest, bone_map: dict[str, str], *,
          model_axes: np.ndarray | None = None, mapped_parents: bool = False,
          companions: dict[str, tuple[str, ...]] | None = None) -> RetargetResult:
    """Per-bone local rotations that make the rig follow joint positions.

    positions: ``(T, 45, 3)`` model space (BVH axes, any unit, any frame rate; resample
    before calling). rig: the rest pose. bone_map: joint name -> bone name, already
    resolved for this rig (see ``bonemap.resolve``); partial maps are fine.
    model_axes: ``(3, 3)`` model-to-armature rotation (default :func:`model_to_armature`).
    mapped_parents: propagate through the mapped chain (:func:`with_mapped_parents`), for
    control rigs whose bone map preset says so.
    companions: mapped bone -> other bones that turn with it, by the same armature-space
    rotation (RobotExpressive's three sibling palm bones follow the one mapped to the hand).
    Returns a :class:`RetargetResult`. Raises SkeletonError / BoneMapError on bad input.
    """
    pos = check_positions(positions)
    if mapped_parents:
        rig = with_mapped_parents(rig, {j: b for j, b in bone_map.items() if b in rig.names})
    where = check_bone_map(rig, bone_map)
    axes = model_to_armature(rig, bone_map) if model_axes is None else np.asarray(model_axes, float)
    if axes.shape != (3, 3) or not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6):
        raise BoneMapError(f"model_axes must be a 3x3 rotation, got {axes.shape}")
    T, B = len(pos), len(rig.names)
    target = pos @ axes.T  # (T, 45, 3) in armature axes; units do not matter
    eps = _EPS_REL * max(float(np.abs(target).max()), 1e-300)

    mats, basis, parents = rig.matrices, rig.pose_basis, rig.parents
    driven = np.zeros(B, bool)
    driven[list(where.values())] = True
    bone_joint = {b: j for j, b in where.items()}
    follower_of: dict[int, int] = {}  # companion bone -> the mapped bone it turns with
    for leader, others in (companions or {}).items():
        lb = rig.index(leader)
        if lb not in bone_joint:
            raise BoneMapError(f"companion bones follow {leader!r}, which the bone map does not use")
        for other in others:
            k = rig.index(other)
            if driven[k] or k in follower_of:
                raise BoneMapError(f"bone {other!r} is both mapped (or a companion) and a companion of {leader!r}")
            follower_of[k] = lb
            driven[k] = True

    # Reference pose: driven bones at rest, every other bone at its pose_basis.
    ref_basis = basis.copy()
    ref_basis[driven] = np.eye(4)
    rel = np.empty((B, 4, 4))  # inv(rest[parent]) @ rest[b]
    ref = np.empty((B, 4, 4))  # armature-space posed matrices of the reference pose
    for b in rig.order:
        p = parents[b]
        rel[b] = mats[b] if p < 0 else np.linalg.inv(mats[p]) @ mats[b]
        ref[b] = (ref[p] if p >= 0 else np.eye(4)) @ rel[b] @ ref_basis[b]
    ref_heads = ref[:, :3, 3]
    ref_lin_inv = np.linalg.inv(ref[:, :3, :3])

    def in_bone(b, vec):  # armature vector of the reference pose -> bone b's local frame
        v = ref_lin_inv[b] @ vec
        return v / max(np.linalg.norm(v), 1e-300)

    # Which bones need per-frame matrices: driven bones and everything between them.
    dynamic = driven.copy()
    for b in rig.order:
        if parents[b] >= 0 and dynamic[parents[b]]:
            dynamic[b] = True
    needed = np.zeros(B, bool)
    for b in np.flatnonzero(driven):
        p = parents[b]
        while p >= 0 and not needed[p]:
            needed[p] = True
            p = parents[p]
    needed |= driven

    # Twist references: (joint a, joint b) whose difference the bone's twist aligns.
    spine_bones = [j for j in SPINE_JOINTS if j in where]
    shoulder = _shoulder_line(where)
    twist_of: dict[str, tuple[tuple[str, str], float]] = {}
    if shoulder:
        for i, j in enumerate(spine_bones):
            twist_of[j] = (shoulder, 1.0 / (len(spine_bones) - i))
    for side in ("Right", "Left"):
        palm = _palm_line(side, where)
        if palm and f"{side}Hand" in where:
            twist_of[f"{side}Hand"] = (palm, 1.0)
            if f"{side}ForeArm" in where:
                twist_of[f"{side}ForeArm"] = (palm, FOREARM_TWIST)

    # Depth order, a companion after the bone it follows.
    depth = np.zeros(B, np.int64)
    for b in rig.order:
        depth[b] = depth[parents[b]] + 1 if parents[b] >= 0 else 0
    for k, lb in follower_of.items():
        if depth[k] < depth[lb]:
            raise BoneMapError(f"companion bone {rig.names[k]!r} sits above {rig.names[lb]!r} in the hierarchy")
    order = sorted(range(B), key=lambda b: (depth[b], b in follower_of, b))

    quats = np.broadcast_to(matrix_to_quat(basis[:, :3, :3]), (T, B, 4)).copy()
    posed: dict[int, np.ndarray] = {}  # bone -> (T, 3, 3) or (3, 3) armature rotation
    unrotated: dict[int, np.ndarray] = {}  # driven bone -> its frame with an identity basis
    for b in order:
        if not needed[b]:
            continue
        p = parents[b]
        parent_rot = posed[p] if p >= 0 else np.eye(3)
        r0 = parent_rot @ rel[b, :3, :3]  # the bone's frame with an identity basis
        if not driven[b]:
            posed[b] = r0 @ basis[b, :3, :3] if dynamic[b] else ref[b, :3, :3]
            continue
        if b in follower_of:  # turn by the leader's armature-space rotation: r0_k^T D r0_k
            lb = follower_of[b]
            r0 = np.broadcast_to(r0, (T, 3, 3))
            delta = posed[lb] @ np.swapaxes(unrotated[lb], -1, -2)
            qk = matrix_to_quat(np.swapaxes(r0, -1, -2) @ delta @ r0)
            qk = make_continuous(qk)
            quats[:, b] = qk
            posed[b] = r0 @ quat_to_matrix(qk)
            continue
        j = bone_joint[b]
        r0 = np.broadcast_to(r0, (T, 3, 3))
        unrotated[b] = r0
        c, child = chain_target(j, where)
        if c is not None:
            u = in_bone(b, ref_heads[where[c]] - ref_heads[b])
            d_arm = target[:, JOINT_INDEX[c]] - target[:, JOINT_INDEX[j]]
        elif child is not None:  # no bone below: aim the bone's own axis (head -> tail)
            u = np.array([0.0, 1.0, 0.0])
            d_arm = target[:, JOINT_INDEX[child]] - target[:, JOINT_INDEX[j]]
        else:  # a leaf of the skeleton: nothing to aim at, keep rest relative to parent
            quats[:, b] = (1.0, 0.0, 0.0, 0.0)
            posed[b] = r0
            continue
        d_local = np.einsum("tji,tj->ti", r0, d_arm)  # r0^T @ d
        d_local = _unit_or_fill(d_local, u, eps)
        q = quat_between(u, d_local)
        if j in twist_of:
            (ja, jb), weight = twist_of[j]
            r_rest = in_bone(b, ref_heads[where[jb]] - ref_heads[where[ja]])
            r_loc = np.einsum("tji,tj->ti", r0, target[:, JOINT_INDEX[jb]] - target[:, JOINT_INDEX[ja]])
            v = np.einsum("tij,j->ti", quat_to_matrix(q), r_rest)  # rest reference after swing
            vp = v - d_local * np.einsum("ti,ti->t", v, d_local)[:, None]
            rp = r_loc - d_local * np.einsum("ti,ti->t", r_loc, d_local)[:, None]
            good = (np.linalg.norm(vp, axis=-1) > 1e-6) & (np.linalg.norm(rp, axis=-1) > eps)
            angle = np.arctan2(np.einsum("ti,ti->t", np.cross(vp, rp), d_local),
                               np.einsum("ti,ti->t", vp, rp))
            # Unwrapped in time before a share is taken: half of a ±180° wrap would be a jump.
            angle = np.unwrap(_fill_angle(angle, good)) * weight
            q = quat_mul(quat_from_axis_angle(d_local, angle), q)
        q = make_continuous(q / np.linalg.norm(q, axis=-1, keepdims=True))
        if q[0, 0] < 0:
            q = -q
        quats[:, b] = q
        posed[b] = r0 @ quat_to_matrix(q)

    eulers = np.zeros((T, B, 3))
    for order in EULER_ORDERS:
        sel = [b for b in np.flatnonzero(driven) if rig.rotation_modes[b] == order]
        if sel:
            eulers[:, sel] = continuous_euler(quat_to_matrix(quats[:, sel]), order)
    unmapped = tuple(j for j in JOINTS if j not in where)
    return RetargetResult(rig.names, quats, eulers, driven, rig.rotation_modes, unmapped, axes,
                          {rig.names[b]: j for j, b in where.items()})
