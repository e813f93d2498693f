"""Generated positions -> a BVH on the Trinity (GENEA 2020) skeleton, GENEA-compatible.

The model outputs joint positions ``(T, 45, 3)``; GENEA tools (and Blender's BVH importer)
want joint rotations on the Trinity hierarchy. The rotations come from the retarget solver
(:mod:`retarget`), run on the Trinity skeleton itself with every bone's rest frame equal to
the BVH axes: then a bone's solved ``basis`` rotation *is* the BVH joint's local rotation
(``G[j] = G[parent] @ R[j]`` in both conventions), written as Euler angles in the
skeleton's own channel order (``Zrotation Xrotation Yrotation``, i.e. ``R = Rz·Rx·Ry``).

As everywhere in the retargeting, directions are reproduced, not lengths: the file keeps
the Trinity bone lengths, so the positions it gives back point every bone the way the
input does. The root (Hips) stays at its rest offset with no rotation (the model's motion
is Hips-relative); the legs and the ``pCube4`` artefact keep their rest pose.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from . import bvh as bvh_io
from ..common.errors import SkeletonError
from .retarget import RigRest, solve
from .rotations import matrix_to_euler, quat_to_matrix
from .skeleton import JOINTS, N_JOINTS
from ..common.limits import MODEL_FPS

#: BVH channel order (as written in CHANNELS) -> Blender's Euler order string, which names
#: the axis applied first: "Zrotation Xrotation Yrotation" means R = Rz·Rx·Ry, Blender 'YXZ'.
def _blender_order(channels: list[str]) -> str:
    return "".join(c[0] for c in channels if c.endswith("rotation"))[::-1]


def trinity_rig() -> tuple[bvh_io.BVH, RigRest]:
    """The bundled Trinity skeleton and the same skeleton as a :class:`RigRest` whose bone
    rest frames are the BVH axes (heads at the rest joint positions, cm)."""
    rest = bvh_io.trinity_rest()
    heads = bvh_io.forward_kinematics(rest)[0]  # (J, 3) rest positions
    matrices = np.repeat(np.eye(4)[None], rest.n_joints, axis=0)
    matrices[:, :3, 3] = heads
    lengths = np.ones(rest.n_joints)  # unused by the solver (directions only)
    rig = RigRest(tuple(rest.names), rest.parents, matrices, lengths)
    return rest, rig


def positions_to_bvh(positions, fps: float = MODEL_FPS) -> bvh_io.BVH:
    """Positions ``(T, 45, 3)`` (model space = BVH axes, Hips-relative, any unit) -> a
    :class:`bvh.BVH` of the Trinity skeleton with ``T`` frames at ``fps`` (default 20)."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[1:] != (N_JOINTS, 3):
        raise SkeletonError(f"positions must be (T, {N_JOINTS}, 3), got {positions.shape}")
    if not fps > 0:
        raise SkeletonError(f"fps must be positive, got {fps}")
    rest, rig = trinity_rig()
    result = solve(positions, rig, {j: j for j in JOINTS}, model_axes=np.eye(3))
    rot = quat_to_matrix(result.quaternions)  # (T, J, 3, 3) local rotations
    T = len(positions)
    motion = np.zeros((T, rest.n_channels))
    starts = rest.channel_start()
    for j, chans in enumerate(rest.channels):
        col = int(starts[j])
        if not chans:
            continue
        rot_chans = [c for c in chans if c.endswith("rotation")]
        if rot_chans:
            eul = np.degrees(matrix_to_euler(rot[:, j], _blender_order(rot_chans)))  # X, Y, Z slots
        for k, c in enumerate(chans):
            if c.endswith("position"):
                motion[:, col + k] = rest.motion[0, col + k]  # the root stays where it rests
            else:
                motion[:, col + k] = eul[:, "XYZ".index(c[0])]
    return replace(rest, motion=motion, frame_time=1.0 / fps, source="<generated>")


def write_positions_bvh(path, positions, fps: float = MODEL_FPS) -> Path:
    """Write :func:`positions_to_bvh` to ``path``; returns the path."""
    return bvh_io.write_bvh(Path(path), positions_to_bvh(positions, fps))
