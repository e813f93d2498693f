"""Generated positions -> Trinity-skeleton BVH (ddcccae_core.motion.bvh_export), checked on real capture."""

import numpy as np
import pytest

from ddcccae_core.motion import bvh, bvh_export, skeleton
from ddcccae_core.common.errors import SkeletonError
from tests.support import FIXTURES

BEAT = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"


# Where a joint has several children (Spine3: neck and shoulders; Hand: five fingers) one
# rigid joint rotation can point only its chain child exactly (Neck, HandMiddle1, with the
# shoulder line / palm plane for the twist); its other children follow the Trinity rest
# geometry, which differs from the input skeleton's. Compare the pairs a rotation decides.
_BRANCH_CHILDREN = {j for j in skeleton.JOINTS
                    if j.endswith(("Shoulder", "Thumb1", "Index1", "Ring1", "Pinky1"))}
CHILDREN = np.array([i for i, j in enumerate(skeleton.JOINTS) if i > 0 and j not in _BRANCH_CHILDREN])


def _bone_directions(pos):
    """Unit joint-to-child directions (T, P, 3) for the parent/child pairs in CHILDREN."""
    child = CHILDREN
    parent = skeleton.PARENTS[child]
    vec = pos[:, child] - pos[:, parent]
    return vec / np.linalg.norm(vec, axis=-1, keepdims=True)


def _angles_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.einsum("...i,...i->...", a, b), -1, 1)))


@pytest.fixture(scope="module")
def beat_positions():
    return bvh.upper_body_positions(bvh.read_bvh(BEAT), fps=20.0)[:200]  # 10 s of real capture


def test_written_bvh_reproduces_every_bone_direction(beat_positions, tmp_path):
    path = bvh_export.write_positions_bvh(tmp_path / "out.bvh", beat_positions)
    back = bvh.read_bvh(path)
    assert back.names == bvh.trinity_rest().names  # the Trinity hierarchy, 57 joints
    assert back.fps == 20.0 and back.n_frames == len(beat_positions)
    again = bvh.upper_body_positions(back, fps=20.0)
    err = _angles_deg(_bone_directions(again), _bone_directions(beat_positions))
    assert np.median(err) < 0.5
    assert np.percentile(err, 95) < 1.0
    assert err.max() < 3.0


def test_root_and_legs_stay_at_rest(beat_positions):
    out = bvh_export.positions_to_bvh(beat_positions)
    rest = bvh.trinity_rest()
    start = out.channel_start()
    for name in ("Hips", "RightUpLeg", "LeftFoot", "pCube4"):
        j = out.names.index(name)
        cols = slice(start[j], start[j] + len(out.channels[j]))
        np.testing.assert_allclose(out.motion[:, cols], np.broadcast_to(rest.motion[0, cols], out.motion[:, cols].shape))


def test_bad_positions_are_refused():
    with pytest.raises(SkeletonError, match=r"\(T, 45, 3\)"):
        bvh_export.positions_to_bvh(np.zeros((10, 44, 3)))
    with pytest.raises(SkeletonError, match="fps"):
        bvh_export.positions_to_bvh(np.zeros((10, 45, 3)), fps=0)
