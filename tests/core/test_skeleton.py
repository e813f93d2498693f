"""The 45-joint model skeleton against the real Trinity and BEAT hierarchies."""

import json

import numpy as np
import pytest

from ddcccae_core.motion import bvh, skeleton
from ddcccae_core.common.errors import SkeletonError
from tests.support import FIXTURES

TRINITY = FIXTURES / "trinity" / "gesticulator_output_trinity_skeleton.bvh"
BEAT = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"


@pytest.fixture(scope="module")
def trinity():
    return bvh.read_bvh(TRINITY)


def test_joint_names_are_the_papers_45_in_order():
    assert list(skeleton.JOINTS) == json.loads((FIXTURES / "trinity" / "upper_body_45.json").read_text())
    assert skeleton.N_JOINTS == 45 and len(set(skeleton.JOINTS)) == 45


@pytest.mark.parametrize("source", [TRINITY, skeleton.trinity_skeleton_path()], ids=["fixture", "bundled"])
def test_parents_match_the_trinity_hierarchy(source):
    b = bvh.read_bvh(source)
    for i, name in enumerate(skeleton.JOINTS):
        parent = b.names[b.parents[b.index(name)]]
        assert skeleton.PARENT_NAMES[name] == parent, name
        expected = skeleton.JOINT_INDEX.get(parent, -1)  # Hips is not a model joint
        assert skeleton.PARENTS[i] == expected, name
    assert skeleton.PARENTS.tolist().count(-1) == 1 and skeleton.PARENTS[skeleton.JOINT_INDEX["Spine"]] == -1
    assert all(p < i for i, p in enumerate(skeleton.PARENTS))  # parents precede children


def test_mirror_is_an_involution_swapping_left_and_right():
    m = skeleton.MIRROR
    assert np.array_equal(m[m], np.arange(45))
    for i, name in enumerate(skeleton.JOINTS):
        other = skeleton.JOINTS[m[i]]
        if name.startswith("Left"):
            assert other == "Right" + name[4:]
        elif name.startswith("Right"):
            assert other == "Left" + name[5:]
        else:
            assert other == name
    assert sum(m != np.arange(45)) == 38  # 19 joints per side move, the 7 midline joints stay


def test_mirror_positions(trinity):
    pos = bvh.upper_body_positions(trinity)
    mirrored = skeleton.mirror_positions(pos)
    assert mirrored.shape == pos.shape and mirrored.dtype == pos.dtype
    assert np.array_equal(skeleton.mirror_positions(mirrored), pos)
    left, right = skeleton.JOINT_INDEX["LeftHand"], skeleton.JOINT_INDEX["RightHand"]
    np.testing.assert_array_equal(mirrored[:, left, 0], -pos[:, right, 0])
    np.testing.assert_array_equal(mirrored[:, left, 1:], pos[:, right, 1:])
    # The Trinity rest pose is symmetric about X = 0: mirroring it changes nothing.
    rest = bvh.upper_body_positions(bvh.trinity_rest())
    np.testing.assert_allclose(skeleton.mirror_positions(rest), rest, atol=1e-4)
    with pytest.raises(SkeletonError, match=r"\(\.\.\., 45, 3\), got \(520, 44, 3\)"):
        skeleton.mirror_positions(pos[:, :44])


def test_beat_skeleton_has_all_45_joints():
    b = bvh.read_bvh(BEAT)
    idx = skeleton.joint_indices(b.names)
    assert [b.names[i] for i in idx] == list(skeleton.JOINTS)


def test_joint_indices_lists_every_missing_joint(trinity):
    names = [n for n in trinity.names if n not in ("Neck1", "LeftHandRing2")]
    with pytest.raises(SkeletonError, match=r"lacks 2 of the 45 upper-body joints: Neck1, LeftHandRing2$"):
        skeleton.joint_indices(names)
