"""The Trinity (GENEA 2020) skeleton and its 45 upper-body joints in model order.

The model's motion stream is the global positions of these 45 joints, relative to the
Hips position of the same frame, in BVH axes (Y up, X to the character's left, Z forward),
in the corpus's units (centimetres for Trinity and BEAT), at 20 fps: ``(T, 45, 3)``.

The full 57-joint hierarchy with its rest offsets ships as ``data/trinity_skeleton.bvh``
(:func:`trinity_skeleton_path`; parsed by ``bvh.trinity_rest()``); the 45 joints below,
their parents and the left/right mirroring map are plain data here so that nothing needs
to parse a file to know them.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

from .. import DATA_DIR
from ..common.errors import FeatureError, SkeletonError

_FINGERS = ("Thumb", "Index", "Middle", "Ring", "Pinky")


def _side(side: str) -> list[str]:
    names = [f"{side}Shoulder", f"{side}Arm", f"{side}ForeArm", f"{side}Hand"]
    for finger in _FINGERS:
        names += [f"{side}Hand{finger}{i}" for i in (1, 2, 3)]
    return names


#: The 45 upper-body joints in model order (paper §3.1; ``upper_body_45.json``).
JOINTS: tuple[str, ...] = tuple(
    ["Spine", "Spine1", "Spine2", "Spine3", "Neck", "Neck1", "Head"] + _side("Right") + _side("Left")
)
N_JOINTS = len(JOINTS)  # 45
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINTS)}


def _parent_name(name: str) -> str:
    chain = {"Spine": "Hips", "Spine1": "Spine", "Spine2": "Spine1", "Spine3": "Spine2",
             "Neck": "Spine3", "Neck1": "Neck", "Head": "Neck1"}
    if name in chain:
        return chain[name]
    side = "Right" if name.startswith("Right") else "Left"
    rest = name[len(side):]
    if rest == "Shoulder":
        return "Spine3"
    if rest in ("Arm", "ForeArm", "Hand"):
        return side + {"Arm": "Shoulder", "ForeArm": "Arm", "Hand": "ForeArm"}[rest]
    digit = int(rest[-1])
    return f"{side}Hand" if digit == 1 else f"{side}{rest[:-1]}{digit - 1}"


#: Parent of each joint in the Trinity hierarchy (Spine's parent is the Hips root).
PARENT_NAMES: dict[str, str] = {name: _parent_name(name) for name in JOINTS}

#: Index into JOINTS of each joint's parent, -1 for Spine (whose parent, Hips, is the origin).
PARENTS: np.ndarray = np.array(
    [JOINT_INDEX.get(PARENT_NAMES[name], -1) for name in JOINTS], dtype=np.int64
)


def _mirror_name(name: str) -> str:
    if name.startswith("Right"):
        return "Left" + name[len("Right"):]
    if name.startswith("Left"):
        return "Right" + name[len("Left"):]
    return name


#: MIRROR[i] is the index of joint i's left/right counterpart (itself on the midline).
MIRROR: np.ndarray = np.array([JOINT_INDEX[_mirror_name(n)] for n in JOINTS], dtype=np.int64)

#: Axis flipped by left/right mirroring in BVH/model space (X points to the character's left).
MIRROR_AXIS = 0



def mirror_positions(positions: np.ndarray) -> np.ndarray:
    """Left/right mirror of joint positions.

    positions: ``(..., 45, 3)`` model-space positions (Hips-relative, X = left/right axis).
    Returns the same shape: joints swapped with their counterparts and X negated.
    """
    positions = np.asarray(positions)
    if positions.shape[-2:] != (N_JOINTS, 3):
        raise SkeletonError(f"expected positions of shape (..., {N_JOINTS}, 3), got {positions.shape}")
    out = positions[..., MIRROR, :].copy()
    out[..., MIRROR_AXIS] *= -1
    return out


def joint_indices(names: list[str] | tuple[str, ...]) -> np.ndarray:
    """Indices of the 45 model joints inside another skeleton's joint list.

    names: the joint names of a parsed BVH (any order, any extra joints).
    Returns ``(45,)`` int64 indices into ``names``; raises SkeletonError naming every
    model joint that is missing.
    """
    where = {n: i for i, n in enumerate(names)}
    missing = [j for j in JOINTS if j not in where]
    if missing:
        raise SkeletonError(
            f"skeleton lacks {len(missing)} of the {N_JOINTS} upper-body joints: {', '.join(missing)}"
        )
    return np.array([where[j] for j in JOINTS], dtype=np.int64)


@lru_cache(maxsize=1)
def trinity_skeleton_path() -> Path:
    """Path of the bundled Trinity skeleton BVH (57 joints, rest offsets in cm)."""
    return DATA_DIR / "trinity_skeleton.bvh"


#: The two joints whose speed :func:`wrist_speed` adds (the matching's activity measure and
#: the evaluation's).
WRIST_JOINTS = ("RightHand", "LeftHand")


def wrist_speed(positions) -> np.ndarray:
    """``(T-1,)`` speed of both wrists, the two wrists' speeds added, cm per frame (positions
    ``(T, 45, 3)`` model space, cm, T >= 2): the BEAT speaker's is 5.5 while he talks."""
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (N_JOINTS, 3) or p.shape[0] < 2:
        raise FeatureError(f"positions: expected shape (T >= 2, {N_JOINTS}, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise FeatureError(f"positions: non-finite position (NaN/Inf) at frame {int(np.argwhere(~np.isfinite(p))[0, 0])}")
    w = p[:, [JOINT_INDEX[j] for j in WRIST_JOINTS]]
    return np.sqrt((np.diff(w, axis=0) ** 2).sum(axis=2)).sum(axis=1)
