"""The retargeting solver on synthetic rigs built from the Trinity skeleton's rest pose.

The check is independent of the solver: the solved local rotations are posed with a
separate forward kinematics (scipy rotations, Blender's pose formula), and the posed rig's
head-to-child-head directions are compared with the target joint-to-child directions.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ddcccae_core.motion import bvh as bvh_mod
from ddcccae_core.motion import retarget, rotations
from ddcccae_core.common.errors import BoneMapError, SkeletonError
from ddcccae_core.motion.skeleton import JOINT_INDEX, JOINTS
from tests.support import FIXTURES

# Model space (X left, Y up, Z forward) -> Blender's usual armature space (Z up, facing -Y).
BLENDER_AXES = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
RNG = np.random.default_rng(4)


def _trinity():
    rest = bvh_mod.trinity_rest()
    heads = bvh_mod.forward_kinematics(rest)[0]  # (57, 3) cm, model space, T-pose
    keep = [i for i, n in enumerate(rest.names) if n != "pCube4"]
    return rest, heads, keep


def trinity_rig(axes=np.eye(3), scale=1.0, drop=(), rolls="random", arm_drop_deg=0.0,
                stretch=None, modes=None, leg_basis=False, seed=0):
    """A rig with the Trinity hierarchy: bone heads at the joints (armature = axes @ model * scale),
    tails at the first child's head (leaves continue their parent's line). ``drop`` removes
    bones (their children re-parent upwards); ``arm_drop_deg`` lowers the arms (A-pose);
    ``stretch`` scales each bone's offset randomly (other proportions)."""
    rest, heads, keep = _trinity()
    names = [rest.names[i] for i in keep]
    parent_name = {rest.names[i]: (rest.names[rest.parents[i]] if rest.parents[i] >= 0 else None)
                   for i in keep}
    offsets = {n: heads[rest.names.index(n)] - (heads[rest.names.index(parent_name[n])]
                                                 if parent_name[n] else 0) for n in names}
    if stretch is not None:
        for n in names:
            if parent_name[n]:
                offsets[n] = offsets[n] * stretch.uniform(0.7, 1.4)
    if arm_drop_deg:  # rotate each arm about the forward axis at the shoulder joint
        for side, sign in (("Left", -1), ("Right", 1)):
            r = Rotation.from_rotvec([0, 0, np.radians(sign * arm_drop_deg)]).as_matrix()
            for n in names:
                if n.startswith(side) and n != f"{side}Shoulder" and "Up" not in n and "Leg" not in n \
                        and "Foot" not in n and "Toe" not in n:
                    offsets[n] = r @ offsets[n]
    pos = {}
    for n in names:
        pos[n] = offsets[n] + (pos[parent_name[n]] if parent_name[n] else 0)
    names = [n for n in names if n not in drop]

    def parent_of(n):
        p = parent_name[n]
        while p in drop:
            p = parent_name[p]
        return p

    children = {n: [c for c in names if parent_of(c) == n] for n in names}
    tails = []
    for n in names:
        kids = children[n]
        first = next((c for c in kids if np.linalg.norm(pos[c] - pos[n]) > 1e-6), None)
        if first is not None:
            tails.append(pos[first])
        else:
            p = parent_of(n)
            d = pos[n] - pos[p] if p else np.array([0, 10.0, 0])
            tails.append(pos[n] + 3.0 * d / np.linalg.norm(d))
    h = np.array([pos[n] for n in names]) @ axes.T * scale
    t = np.array(tails) @ axes.T * scale
    rng = np.random.default_rng(seed)  # per rig, so results do not depend on test order
    r = rng.uniform(-np.pi, np.pi, len(names)) if rolls == "random" else np.zeros(len(names))
    parents = [names.index(parent_of(n)) if parent_of(n) else -1 for n in names]
    basis = None
    if leg_basis:  # a non-rest pose on the legs, which must be kept as it is
        basis = np.broadcast_to(np.eye(4), (len(names), 4, 4)).copy()
        for i, n in enumerate(names):
            if "Leg" in n or "Foot" in n:
                basis[i, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
    rig = retarget.RigRest.from_heads_tails(names, parents, h, t, r, pose_basis=basis,
                                            rotation_modes=modes or ())
    return rig


def trinity_map(rig):
    return {j: j for j in JOINTS if j in rig.names}


def smooth_motion(n_frames=60, amplitude_deg=35.0, seed=0):
    """Trinity-skeleton motion: smooth random rotations on every upper-body joint -> (T, 45, 3)."""
    rest = bvh_mod.trinity_rest()
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, n_frames)[:, None]
    n_ch = rest.n_channels
    phases = rng.uniform(0, 2 * np.pi, (3, n_ch))
    freqs = rng.uniform(0.3, 1.5, (3, n_ch))
    motion = sum(np.sin(2 * np.pi * freqs[k] * t + phases[k]) for k in range(3)) / 3 * amplitude_deg
    motion[:, :3] = 0.0  # root position stays at the offset
    return _positions(rest, motion)


def _positions(rest, motion):
    moved = bvh_mod.BVH(rest.names, rest.parents, rest.offsets, rest.channels, rest.end_sites,
                        rest.frame_time, motion)
    return bvh_mod.upper_body_positions(moved, fps=moved.fps).astype(np.float64)


def posed_heads(rig, quats):
    """Independent forward kinematics: Blender's pose formula with scipy rotations.
    quats (T, B, 4) w-first local rotations -> (T, B, 3) armature-space posed heads."""
    T, B = quats.shape[:2]
    rot = Rotation.from_quat(quats.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix().reshape(T, B, 3, 3)
    basis = np.broadcast_to(np.eye(4), (T, B, 4, 4)).copy()
    basis[..., :3, :3] = rot
    if rig.pose_basis is not None:
        basis[..., :3, 3] = rig.pose_basis[:, :3, 3]
    world = np.empty((T, B, 4, 4))
    done = np.zeros(B, bool)
    while not done.all():
        for b in range(B):
            p = rig.parents[b]
            if done[b] or (p >= 0 and not done[p]):
                continue
            local = rig.matrices[b] if p < 0 else np.linalg.inv(rig.matrices[p]) @ rig.matrices[b]
            world[:, b] = (world[:, p] if p >= 0 else np.eye(4)) @ local @ basis[:, b]
            done[b] = True
    return world[..., :3, 3]


def chain_pairs(rig, bone_map):
    where = {j: rig.names.index(b) for j, b in bone_map.items()}
    pairs = []
    for j in where:
        c, _ = retarget.chain_target(j, where)
        if c is not None:
            pairs.append((j, c))
    return pairs


def angle_deg(a, b):
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.einsum("...i,...i->...", a, b), -1, 1)))


def direction_errors(rig, bone_map, positions, result, axes):
    heads = posed_heads(rig, result.quaternions)
    errs = []
    for j, c in chain_pairs(rig, bone_map):
        got = heads[:, rig.index(bone_map[c])] - heads[:, rig.index(bone_map[j])]
        want = (positions[:, JOINT_INDEX[c]] - positions[:, JOINT_INDEX[j]]) @ axes.T
        errs.append(angle_deg(got, want))
    return np.array(errs)  # (pairs, T)


def palm_normal_errors(rig, bone_map, positions, result, axes, side):
    heads = posed_heads(rig, result.quaternions)
    h = lambda j: heads[:, rig.index(bone_map[j])]  # noqa: E731
    p = lambda j: positions[:, JOINT_INDEX[j]] @ axes.T  # noqa: E731
    hand, mid, idx, pinky = (f"{side}Hand", f"{side}HandMiddle1", f"{side}HandIndex1", f"{side}HandPinky1")
    got = np.cross(h(mid) - h(hand), h(idx) - h(pinky))
    want = np.cross(p(mid) - p(hand), p(idx) - p(pinky))
    return angle_deg(got, want)


RIGS = {
    "model axes": dict(),
    "blender axes, scale 0.01": dict(axes=BLENDER_AXES, scale=0.01),
    "rotated 90 deg about up": dict(axes=Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix() @ BLENDER_AXES),
    "A-pose rest": dict(axes=BLENDER_AXES, arm_drop_deg=45.0),
    "other proportions": dict(axes=BLENDER_AXES, stretch=np.random.default_rng(1)),
    "fewer spine and neck bones": dict(axes=BLENDER_AXES, drop=("Spine1", "Spine3", "Neck1")),
}


@pytest.mark.parametrize("variant", list(RIGS))
def test_posed_rig_reproduces_target_directions(variant):
    kw = RIGS[variant]
    rig = trinity_rig(**kw)
    bone_map = trinity_map(rig)
    positions = smooth_motion()
    result = retarget.solve(positions, rig, bone_map)
    axes = kw.get("axes", np.eye(3))
    np.testing.assert_allclose(result.model_axes, axes, atol=1e-12)
    errs = direction_errors(rig, bone_map, positions, result, axes)
    assert errs.shape[0] >= 30  # 45 joints minus the 11 leaves (Head, finger tips), fewer if dropped
    assert errs.max() < 1e-3, f"worst pair {chain_pairs(rig, bone_map)[errs.max(1).argmax()]}"
    assert np.isfinite(result.quaternions).all()
    for side in ("Left", "Right"):
        assert np.median(palm_normal_errors(rig, bone_map, positions, result, axes, side)) < 10.0


def test_fewer_bones_report_unmapped_joints_and_aim_past_them():
    rig = trinity_rig(axes=BLENDER_AXES, drop=("Spine1", "Spine3", "Neck1"))
    result = retarget.solve(smooth_motion(20), rig, trinity_map(rig))
    assert result.unmapped_joints == ("Spine1", "Spine3", "Neck1")
    where = {j: 0 for j in trinity_map(rig)}
    assert retarget.chain_target("Spine2", where) == ("Neck", "Spine3")
    assert retarget.chain_target("Neck", where) == ("Head", "Neck1")


def test_real_beat_capture_is_reproduced():
    capture = bvh_mod.read_bvh(FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh")
    positions = bvh_mod.upper_body_positions(capture, fps=15.0)[::4]  # every 4th frame: fast
    rig = trinity_rig(axes=BLENDER_AXES, scale=0.01, drop=("Spine1",))
    bone_map = trinity_map(rig)
    result = retarget.solve(positions, rig, bone_map)
    errs = direction_errors(rig, bone_map, positions, result, BLENDER_AXES)
    assert np.percentile(errs, 95) < 1e-3 and errs.max() < 0.01
    for side in ("Left", "Right"):
        assert np.median(palm_normal_errors(rig, bone_map, positions, result, BLENDER_AXES, side)) < 10.0


def test_bones_outside_the_map_keep_their_pose():
    rig = trinity_rig(axes=BLENDER_AXES, leg_basis=True)
    bone_map = {j: j for j in JOINTS if "Hand" not in j or j.endswith("Hand")}  # no fingers
    result = retarget.solve(smooth_motion(10), rig, bone_map)
    undriven = [i for i, n in enumerate(rig.names) if n not in bone_map.values()]
    assert set(result.driven_names()) == set(bone_map.values())
    want = Rotation.from_matrix(rig.pose_basis[undriven, :3, :3]).as_quat()[:, [3, 0, 1, 2]]
    got = result.quaternions[:, undriven]
    # same rotation (up to sign) on every frame
    assert np.allclose(np.abs(np.einsum("tbi,bi->tb", got, want)), 1.0, atol=1e-12)
    legs = [i for i in undriven if "Leg" in rig.names[i]]
    assert legs and not np.allclose(rig.pose_basis[legs, :3, :3], np.eye(3))


def test_hand_without_finger_bones_aims_its_own_axis():
    rig = trinity_rig(axes=BLENDER_AXES, rolls="zero")
    bone_map = {j: j for j in JOINTS if "Hand" not in j or j.endswith("Hand")}
    positions = smooth_motion(15)
    result = retarget.solve(positions, rig, bone_map)
    # The hand bone's posed Y axis (its tail direction) points at the middle finger's base.
    b = rig.index("LeftHand")
    chain = [b]
    while rig.parents[chain[-1]] >= 0:
        chain.append(rig.parents[chain[-1]])
    world = np.broadcast_to(np.eye(3), (len(positions), 3, 3)).copy()
    for i in reversed(chain):
        p = rig.parents[i]
        local = rig.matrices[i, :3, :3] if p < 0 else rig.matrices[p, :3, :3].T @ rig.matrices[i, :3, :3]
        q = Rotation.from_quat(result.quaternions[:, i][:, [1, 2, 3, 0]]).as_matrix()
        world = world @ local @ q
    want = (positions[:, JOINT_INDEX["LeftHandMiddle1"]] - positions[:, JOINT_INDEX["LeftHand"]]) @ BLENDER_AXES.T
    assert angle_deg(world[:, :, 1], want).max() < 1e-4


def test_degenerate_frames_keep_the_previous_direction_and_never_nan():
    rig = trinity_rig(axes=BLENDER_AXES)
    positions = smooth_motion(30)
    arm, fa = JOINT_INDEX["LeftArm"], JOINT_INDEX["LeftForeArm"]
    positions[10:20, fa] = positions[10:20, arm]  # coincident joints: no direction
    positions[:3, JOINT_INDEX["RightHandIndex2"]] = positions[:3, JOINT_INDEX["RightHandIndex1"]]
    positions[5, JOINT_INDEX["LeftHandPinky1"]] = positions[5, JOINT_INDEX["LeftHandIndex1"]]  # no palm line
    result = retarget.solve(positions, rig, trinity_map(rig))
    q = result.quaternions
    assert np.isfinite(q).all() and np.isfinite(result.eulers).all()
    b = rig.index("LeftArm")
    assert np.allclose(q[10:20, b], q[9, b], atol=1e-12)
    assert not np.allclose(q[20, b], q[9, b], atol=1e-3)
    # before the first good frame: the rest pose (identity)
    assert np.allclose(q[:3, rig.index("RightHandIndex1")], [1, 0, 0, 0], atol=1e-12)
    all_same = np.zeros((4, 45, 3))
    result = retarget.solve(all_same, rig, trinity_map(rig), model_axes=BLENDER_AXES)
    assert np.allclose(result.quaternions[:, result.driven], [1, 0, 0, 0])


def test_quaternions_and_eulers_are_continuous_through_full_turns():
    modes = {"LeftForeArm": "XYZ", "LeftHand": "ZXY", "RightHand": "YZX", "RightArm": "XZY",
             "Spine": "ZYX", "Neck": "YXZ"}
    rig0 = trinity_rig(axes=BLENDER_AXES)
    rig = trinity_rig(axes=BLENDER_AXES, modes=tuple(modes.get(n, "QUATERNION") for n in rig0.names))
    rest = bvh_mod.trinity_rest()
    n = 400
    motion = np.zeros((n, rest.n_channels))
    starts = rest.channel_start()
    spin = np.linspace(0, 3 * 360, n)  # three full turns
    for name, ch in (("LeftHand", 1), ("RightHand", 0), ("Neck", 0), ("Spine", 2), ("LeftForeArm", 2)):
        motion[:, starts[rest.index(name)] + ch] = spin if name.endswith("Hand") else 0.08 * spin
    motion[:, starts[rest.index("RightArm")] + 0] = 60 * np.sin(np.linspace(0, 12, n))
    positions = _positions(rest, motion)
    result = retarget.solve(positions, rig, trinity_map(rig))
    q = result.quaternions
    dots = np.einsum("tbi,tbi->tb", q[1:], q[:-1])
    assert dots.min() > 0.9
    for name, order in modes.items():
        b = rig.index(name)
        e = result.eulers[:, b]
        step = np.degrees(np.abs(np.diff(e, axis=0))).max(axis=1)
        assert step.max() < 90.0, name  # never a 180 or 360 degree flip
        # away from gimbal lock (middle angle within 10 degrees of +-90) the angles move smoothly
        far = np.abs(np.cos(e[1:, "XYZ".index(order[1])])) > np.sin(np.radians(10))
        assert far.mean() > 0.8 and step[far].max() < 20.0, name
        m = rotations.euler_to_matrix(e, order)
        np.testing.assert_allclose(m, rotations.quat_to_matrix(q[:, b]), atol=1e-9)
        kind, values = result.channel(name)
        assert kind == "rotation_euler" and values.shape == (n, 3)
    # the left hand turned three times about the forearm axis (1080 degrees); the forearm
    # takes half of that (FOREARM_TWIST): each bone's rotation path is about 540 degrees
    def path(name):
        qb = q[:, rig.index(name)]
        return np.degrees(2 * np.arccos(np.clip(np.abs(np.einsum("ti,ti->t", qb[1:], qb[:-1])), 0, 1))).sum()
    assert retarget.FOREARM_TWIST == 0.5
    assert 500 < path("LeftHand") < 580 and 500 < path("LeftForeArm") < 700


@pytest.mark.parametrize("order", rotations.EULER_ORDERS)
def test_euler_conversion_matches_scipy(order):
    e = RNG.uniform(-3, 3, (200, 3))
    e[:, "XYZ".index(order[1])] = RNG.uniform(-1.5, 1.5, 200)
    m = rotations.euler_to_matrix(e, order)
    ref = Rotation.from_euler(order.lower(), e[:, ["XYZ".index(c) for c in order]]).as_matrix()
    np.testing.assert_allclose(m, ref, atol=1e-12)
    back = rotations.matrix_to_euler(m, order)
    np.testing.assert_allclose(rotations.euler_to_matrix(back, order), m, atol=1e-9)
    # gimbal lock: middle angle at 90 degrees still round-trips
    e[:, "XYZ".index(order[1])] = np.pi / 2
    m = rotations.euler_to_matrix(e, order)
    np.testing.assert_allclose(rotations.euler_to_matrix(rotations.matrix_to_euler(m, order), order), m, atol=1e-6)


def test_quaternion_matrix_round_trip_and_axis_angle_channel():
    q = Rotation.random(500, random_state=3).as_quat()[:, [3, 0, 1, 2]]
    m = rotations.quat_to_matrix(q)
    np.testing.assert_allclose(m, Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix(), atol=1e-12)
    back = rotations.matrix_to_quat(m)
    np.testing.assert_allclose(np.abs(np.einsum("ti,ti->t", back, q)), 1.0, atol=1e-12)
    modes = ["AXIS_ANGLE" if n == "LeftArm" else "QUATERNION" for n in trinity_rig().names]
    rig = trinity_rig(modes=tuple(modes))
    result = retarget.solve(smooth_motion(5), rig, trinity_map(rig))
    kind, aa = result.channel("LeftArm")
    assert kind == "rotation_axis_angle"
    rv = aa[:, :1] * aa[:, 1:]
    np.testing.assert_allclose(Rotation.from_rotvec(rv).as_matrix(),
                               rotations.quat_to_matrix(result.quaternions[:, rig.index("LeftArm")]), atol=1e-9)
    # The rest pose keys as angle 0 about +Y (Blender's default axis), not a NaN axis.
    np.testing.assert_array_equal(rotations.quat_to_axis_angle(np.array([1.0, 0, 0, 0])), [0, 0, 1, 0])
    back = rotations.quat_from_axis_angle(aa[:, 1:], aa[:, 0])
    np.testing.assert_allclose(np.abs(np.einsum("ti,ti->t", back, result.quaternions[:, rig.index("LeftArm")])), 1.0,
                               atol=1e-12)


def test_model_axes_snap_despite_a_leaning_rest_spine():
    rig = trinity_rig(axes=BLENDER_AXES)
    heads = rig.heads.copy()
    lean = Rotation.from_rotvec([np.radians(12), 0, 0]).as_matrix()
    tails = heads + rig.matrices[:, :3, 1] * rig.lengths[:, None]
    base = heads[rig.index("Spine")]
    heads, tails = (heads - base) @ lean.T + base, (tails - base) @ lean.T + base
    leaning = retarget.RigRest.from_heads_tails(rig.names, rig.parents, heads, tails)
    np.testing.assert_allclose(retarget.model_to_armature(leaning, trinity_map(leaning)), BLENDER_AXES)


def _bad():
    rig = trinity_rig(axes=BLENDER_AXES)
    return rig, trinity_map(rig)


def test_bad_positions_get_one_clear_error():
    rig, m = _bad()
    pos = smooth_motion(5)
    pos[3, JOINT_INDEX["LeftHand"], 1] = np.nan
    with pytest.raises(SkeletonError, match="frame 3, joint LeftHand"):
        retarget.solve(pos, rig, m)
    with pytest.raises(SkeletonError, match=r"\(T, 45, 3\)"):
        retarget.solve(np.zeros((5, 44, 3)), rig, m)
    with pytest.raises(SkeletonError, match="T >= 1"):
        retarget.solve(np.zeros((0, 45, 3)), rig, m)


def test_bad_bone_maps_get_one_clear_error():
    rig, m = _bad()
    pos = smooth_motion(3)
    with pytest.raises(BoneMapError, match="none of the 45 joints"):
        retarget.solve(pos, rig, {})
    with pytest.raises(BoneMapError, match=r"LeftHand -> 'mixamorig:LeftHand'"):
        retarget.solve(pos, rig, {**m, "LeftHand": "mixamorig:LeftHand"})
    with pytest.raises(BoneMapError, match=r"'Spine2' \(Spine1, Spine2\)"):
        retarget.solve(pos, rig, {**m, "Spine1": "Spine2"})
    with pytest.raises(BoneMapError, match="unknown joints: 'Pelvis'"):
        retarget.solve(pos, rig, {**m, "Pelvis": "Hips"})
    with pytest.raises(BoneMapError, match="is not below"):
        retarget.solve(pos, rig, {**m, "LeftHandIndex2": "RightHandIndex2",
                                  "RightHandIndex2": "LeftHandIndex2"})
    with pytest.raises(BoneMapError, match="cannot tell the rig's left and up"):
        retarget.solve(pos, rig, {"Spine": "Spine", "Spine1": "Spine1"})
    # an explicit model_axes makes that map usable
    res = retarget.solve(pos, rig, {"Spine": "Spine", "Spine1": "Spine1"}, model_axes=BLENDER_AXES)
    assert res.driven.sum() == 2


def test_bad_rigs_get_one_clear_error():
    rig = trinity_rig()
    heads = rig.heads
    tails = heads + rig.matrices[:, :3, 1] * rig.lengths[:, None]
    bad_tails = tails.copy()
    bad_tails[rig.index("LeftForeArm")] = heads[rig.index("LeftForeArm")]
    with pytest.raises(BoneMapError, match="bone 'LeftForeArm' has zero length"):
        retarget.RigRest.from_heads_tails(rig.names, rig.parents, heads, bad_tails)
    lengths = rig.lengths.copy()
    lengths[rig.index("RightArm")] = 0.0
    flat = retarget.RigRest(rig.names, rig.parents, rig.matrices, lengths)
    with pytest.raises(BoneMapError, match=r"'RightArm' \(joint RightArm\) has zero length"):
        retarget.solve(smooth_motion(3), flat, trinity_map(rig))
    names = list(rig.names)
    names[3] = names[2]
    with pytest.raises(BoneMapError, match="duplicate bone names: Spine1"):
        retarget.RigRest(names, rig.parents, rig.matrices, rig.lengths)
    parents = rig.parents.copy()
    parents[rig.index("Hips")] = rig.index("Spine")
    with pytest.raises(BoneMapError, match="cycle"):
        retarget.RigRest(rig.names, parents, rig.matrices, rig.lengths)
    with pytest.raises(BoneMapError, match="unknown rotation mode: Hips \\(EULER\\)"):
        retarget.RigRest(rig.names, rig.parents, rig.matrices, rig.lengths,
                         ("EULER",) + ("QUATERNION",) * (len(names) - 1))
    same = heads.copy()
    same[rig.index("LeftArm")] = heads[rig.index("LeftShoulder")]
    moved = retarget.RigRest.from_heads_tails(rig.names, rig.parents, same,
                                              same + rig.matrices[:, :3, 1] * rig.lengths[:, None])
    with pytest.raises(BoneMapError, match="same rest head"):
        retarget.solve(smooth_motion(3), moved, trinity_map(rig))


@pytest.mark.parametrize("order", rotations.EULER_ORDERS)
def test_euler_stays_continuous_when_the_middle_angle_passes_90_degrees(order):
    t = np.linspace(0, 1, 500)
    mid = "XYZ".index(order[1])
    rotvec = np.zeros((500, 3))
    rotvec[:, mid] = 4 * np.pi * t  # two full turns about the middle axis
    wobble = np.zeros((500, 3))
    wobble[:, "XYZ".index(order[0])] = 0.3 * np.sin(6 * t)
    m = Rotation.from_rotvec(rotvec).as_matrix() @ Rotation.from_rotvec(wobble).as_matrix()
    e = rotations.continuous_euler(m[:, None], order)[:, 0]
    assert np.degrees(np.abs(np.diff(e, axis=0))).max() < 10.0
    np.testing.assert_allclose(rotations.euler_to_matrix(e, order), m, atol=1e-9)
    assert np.degrees(np.ptp(e[:, mid])) > 700  # the middle angle really went round


def test_forearm_takes_half_of_the_pronation():
    rest = bvh_mod.trinity_rest()
    n = 40
    motion = np.zeros((n, rest.n_channels))
    theta = np.linspace(0, 150, n)  # turn the left hand about the forearm axis (X in BVH)
    motion[:, rest.channel_start()[rest.index("LeftHand")] + 1] = theta
    positions = _positions(rest, motion)
    rig = trinity_rig(axes=BLENDER_AXES)
    result = retarget.solve(positions, rig, trinity_map(rig))
    got = {}
    for name in ("LeftForeArm", "LeftHand"):
        q = result.quaternions[:, rig.index(name)]
        got[name] = np.degrees(2 * np.arccos(np.clip(np.abs(q[:, 0]), 0, 1)))
    np.testing.assert_allclose(got["LeftForeArm"], theta * retarget.FOREARM_TWIST, atol=1e-4)  # float32 positions
    np.testing.assert_allclose(got["LeftHand"], theta * (1 - retarget.FOREARM_TWIST), atol=1e-4)
    errs = direction_errors(rig, trinity_map(rig), positions, result, BLENDER_AXES)
    assert errs.max() < 1e-3
    assert np.median(palm_normal_errors(rig, trinity_map(rig), positions, result, BLENDER_AXES, "Left")) < 1e-3


def _sibling_palm_rig():
    """Trinity rig whose hands are three sibling palm bones under the forearm (as the
    RobotExpressive hands): index+thumb on PalmA, middle on PalmB (mapped), ring+pinky on PalmC."""
    base = trinity_rig(axes=BLENDER_AXES, seed=3)
    names, parents = list(base.names), list(base.parents)
    mats, lengths = list(base.matrices), list(base.lengths)
    for side in ("Left", "Right"):
        hand = names.index(f"{side}Hand")
        for tag, fingers in (("A", ("Thumb", "Index")), ("C", ("Ring", "Pinky"))):
            names.append(f"{side}Palm{tag}")
            parents.append(parents[hand])
            mats.append(base.matrices[hand])
            lengths.append(base.lengths[hand])
            for f in fingers:
                parents[names.index(f"{side}Hand{f}1")] = len(names) - 1
    return retarget.RigRest(names, parents, np.array(mats), np.array(lengths))


def test_companion_bones_turn_with_the_mapped_bone():
    rig = _sibling_palm_rig()
    bone_map = trinity_map(rig)
    positions = smooth_motion(20, amplitude_deg=60.0, seed=2)
    companions = {f"{s}Hand": (f"{s}PalmA", f"{s}PalmC") for s in ("Left", "Right")}
    alone = retarget.solve(positions, rig, bone_map)
    together = retarget.solve(positions, rig, bone_map, companions=companions)
    for side in ("Left", "Right"):
        assert np.median(palm_normal_errors(rig, bone_map, positions, alone, BLENDER_AXES, side)) > 5
        assert np.median(palm_normal_errors(rig, bone_map, positions, together, BLENDER_AXES, side)) < 1e-3
    assert direction_errors(rig, bone_map, positions, together, BLENDER_AXES).max() < 1e-3
    assert {"LeftPalmA", "RightPalmC"} <= set(together.driven_names())
    with pytest.raises(BoneMapError, match="which the bone map does not use"):
        retarget.solve(positions, rig, {**bone_map}, companions={"LeftPalmA": ("LeftPalmC",)})
    with pytest.raises(BoneMapError, match="both mapped"):
        retarget.solve(positions, rig, bone_map, companions={"LeftHand": ("LeftForeArm",)})


def test_mapped_parents_chain_controls_through_helper_bones():
    """FK controls parented to static helpers (as in Rigify's generated rig) are refused on
    their own hierarchy and solved along the mapped chain with mapped_parents=True."""
    rig = trinity_rig(axes=BLENDER_AXES)
    names, parents = list(rig.names), rig.parents.copy()
    mats, lengths = list(rig.matrices), list(rig.lengths)
    for name in ("LeftForeArm", "RightForeArm", "Neck"):
        b = names.index(name)
        names.append(f"MCH-{name}")
        parents = np.append(parents, rig.index("Hips"))
        mats.append(rig.matrices[b])
        lengths.append(rig.lengths[b])
        parents[b] = len(names) - 1
    helper_rig = retarget.RigRest(names, parents, np.array(mats), np.array(lengths))
    bone_map = trinity_map(rig)
    with pytest.raises(BoneMapError, match="is not below"):
        retarget.solve(smooth_motion(4), helper_rig, bone_map)
    chained = retarget.with_mapped_parents(helper_rig, bone_map)
    assert chained.names[chained.parents[chained.index("LeftForeArm")]] == "LeftArm"
    assert chained.names[chained.parents[chained.index("Neck")]] == "Spine3"
    a = retarget.solve(smooth_motion(10), helper_rig, bone_map, mapped_parents=True)
    b = retarget.solve(smooth_motion(10), rig, bone_map)
    np.testing.assert_allclose(a.quaternions[:, :len(rig.names)], b.quaternions, atol=1e-12)
