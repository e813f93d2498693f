"""The maths of Keep Keyed Poses and Regenerate Range (ddcccae_core/matching/poses.py) on a real rig
skeleton (the Trinity BVH's rest pose as a RigRest) and real library motion: exact at the
keys, holds held, untouched away from them, smooth joins, windows within the speed bound."""

import numpy as np
import pytest

from ddcccae_core.matching import library, poses
from ddcccae_core.common import limits
from ddcccae_core.motion import retarget, rotations
from ddcccae_core.common.errors import GestureError, RangeError
from ddcccae_core.motion.skeleton import JOINT_INDEX, JOINTS

FPS = 30.0


def random_quats(n, rng, spread=0.3):
    q = np.concatenate([np.ones((n, 1)), rng.normal(0, spread, (n, 3))], axis=1)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def smooth_track(T, B, seed=0):
    """(T, B, 4) rotations that turn smoothly (a slow random walk of axis-angles)."""
    rng = np.random.default_rng(seed)
    out = np.empty((T, B, 4))
    for b in range(B):
        rv = np.cumsum(rng.normal(0, 0.01, (T, 3)), axis=0)
        angle = np.linalg.norm(rv, axis=1)
        out[:, b] = rotations.quat_from_axis_angle(rv / np.maximum(angle, 1e-12)[:, None], angle)
    return out


def angle_deg(a, b):
    """Angle between rotations (degrees), from the chord (arccos near 1 loses digits)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    chord = np.minimum(np.linalg.norm(a - b, axis=-1), np.linalg.norm(a + b, axis=-1))
    return np.degrees(4 * np.arcsin(np.clip(chord / 2, 0, 1)))


def test_spans_group_equal_consecutive_keys_into_holds():
    rng = np.random.default_rng(1)
    q1, q2 = random_quats(2, rng)
    spans = poses.spans_of([10, 20, 25, 40], [q1, q2, -q2, q1])  # -q2 is the same rotation
    assert [(s.first, s.last) for s in spans] == [(10, 10), (20, 25), (40, 40)]


def test_smoothstep_and_slerp_ends():
    u = np.linspace(-0.5, 1.5, 41)
    s = poses.smoothstep(u)
    assert s[u <= 0].max() == 0 and s[u >= 1].min() == 1 and (np.diff(s) >= 0).all()
    rng = np.random.default_rng(2)
    a, b = random_quats(5, rng), random_quats(5, rng)
    np.testing.assert_array_equal(poses.slerp(a, b, np.ones(5)), np.where(np.einsum("ti,ti->t", a, b)[:, None] < 0, -b, b))
    np.testing.assert_allclose(np.abs(np.einsum("ti,ti->t", poses.slerp(a, b, np.zeros(5)), a)), 1, atol=1e-12)


def test_blend_is_exact_in_spans_untouched_outside_and_smooth_at_the_edges():
    T, B = 300, 3
    frames = 1.0 + np.arange(T)
    gen = smooth_track(T, B)
    rng = np.random.default_rng(3)
    target = random_quats(2, rng, spread=0.8)
    spans = {1: [poses.Span(100.0, 100.0, target[0]), poses.Span(200.0, 230.0, target[1])]}
    w = 12.0
    out = poses.blend(frames, gen, spans, {1: ([w, w], [w, w])})
    np.testing.assert_array_equal(out[:, [0, 2]], gen[:, [0, 2]])            # other bones untouched
    assert angle_deg(out[99, 1], target[0]) < 1e-9                           # frame 100 is row 99
    assert angle_deg(out[199:230, 1], target[1]).max() < 1e-9                 # through the hold
    far = (np.abs(frames - 100) > w) & ((frames < 200 - w) | (frames > 230 + w))
    np.testing.assert_allclose(np.abs(np.einsum("ti,ti->t", out[far, 1], gen[far, 1])), 1, atol=1e-12)
    # at a window's outer edge the blended motion leaves the generated one with its speed:
    # the step from the edge is the generated step to within the smoothstep's cubic start
    for edge in (100 - w, 100 + w, 200 - w, 230 + w):
        i = int(edge - 1)
        step_gen = angle_deg(gen[i, 1], gen[i + 1, 1])
        step_out = angle_deg(out[i, 1], out[i + 1, 1])
        assert abs(step_out - step_gen) < 0.02 * angle_deg(gen[i, 1], target[0 if edge < 150 else 1]) + 1e-6


def test_close_spans_are_bridged_straight_from_pose_to_pose():
    T = 120
    frames = np.arange(T, dtype=float)
    gen = smooth_track(T, 1, seed=4)
    rng = np.random.default_rng(5)
    a, b = random_quats(2, rng, spread=0.6)
    out = poses.blend(frames, gen, {0: [poses.Span(50.0, 50.0, a), poses.Span(56.0, 56.0, b)]},
                      {0: ([12.0, 12.0], [12.0, 12.0])})
    between = out[51:56, 0]
    # every frame between lies on the arc from a to b (the generated motion plays no part)
    total = angle_deg(a, b)
    assert np.allclose(angle_deg(between, a) + angle_deg(between, b), total, atol=1e-6)


def trinity_rig():
    """The Trinity skeleton's rest pose as a RigRest (one bone per joint, head at the joint,
    tail at its first child), with the bone map joint -> same name."""
    from ddcccae_core.motion import bvh
    skel = bvh.trinity_rest()
    names = list(skel.names)
    parents = np.asarray(skel.parents)
    heads = np.zeros((len(names), 3))
    for i, p in enumerate(parents):
        heads[i] = (heads[p] if p >= 0 else 0.0) + skel.offsets[i]
    tails = heads.copy()
    for i in range(len(names)):
        kids = [c for c in range(len(names)) if parents[c] == i]
        tails[i] = heads[kids[0]] if kids else heads[i] + (heads[i] - heads[max(parents[i], 0)]) * 0.3 + [0, 0.01, 0]
    rig = retarget.RigRest.from_heads_tails(names, parents, heads, tails)
    return rig, {j: j for j in JOINTS if j in names}


def test_forward_kinematics_of_the_rest_pose_is_the_rest_skeleton():
    rig, bone_map = trinity_rig()
    names = list(bone_map.values())
    rest = np.tile([1.0, 0, 0, 0], (1, len(names), 1))
    pos = poses.joint_positions(rig, bone_map, names, rest)
    heads = rig.heads
    hips = rig.parents[rig.index("Spine")]
    want = np.array([heads[rig.index(j)] - heads[hips] for j in JOINTS])
    axes = retarget.model_to_armature(rig, bone_map)
    np.testing.assert_allclose(pos[0], want @ axes, atol=1e-9)
    # a turned forearm moves the hand and the fingers, nothing above it
    turned = rest.copy()
    turned[0, names.index("RightForeArm")] = rotations.quat_from_axis_angle(np.array([1.0, 0, 0]), np.array(1.0))
    moved = np.linalg.norm(poses.joint_positions(rig, bone_map, names, turned)[0] - pos[0], axis=1) > 1e-9
    assert set(np.array(JOINTS)[moved]) == set(np.array(JOINTS)[poses.below(["RightForeArm"])])


def test_speed_bound_is_the_libraries_p99_in_arm_lengths():
    lib = library.load()
    bound = poses.speed_bound(lib.positions, lib.clip_starts, lib.joint_mask)
    hand = JOINT_INDEX["RightHand"]
    step = np.linalg.norm(np.diff(lib.positions.astype(np.float64), axis=0), axis=-1)[:, hand]
    keep = np.ones(len(step), bool)
    keep[np.asarray(lib.clip_starts)[1:-1] - 1] = False
    arm = poses.arm_length(lib.positions)
    assert bound[hand] == pytest.approx(np.percentile(step[keep], 99) * 20.0 / arm, rel=1e-12)
    assert 0.2 < bound[hand] < 20  # arm lengths per second: a person's hand
    assert np.isinf(bound[~lib.joint_mask]).all()


def test_windows_grow_until_no_joint_outruns_the_bound():
    rig, bone_map = trinity_rig()
    names = ["RightArm", "RightForeArm"]
    T = 200
    frames = np.arange(T, dtype=float)
    gen = np.tile([1.0, 0, 0, 0], (T, 2, 1))  # a still arm: only the blend moves it
    pose = rotations.quat_from_axis_angle(np.array([0.0, 0, 1]), np.array(1.5))
    spans = {1: [poses.Span(100.0, 100.0, pose)]}

    def positions_of(q):
        return poses.joint_positions(rig, bone_map, names, q)

    arm = poses.arm_length(positions_of(gen[:1]))
    fast = np.full(45, np.inf)
    choice = poses.choose_windows(frames, gen, spans, fps=FPS, bound=fast, positions_of=positions_of, arm=arm)
    assert choice.windows[1] == ([0.4 * FPS], [0.4 * FPS])  # no bound: the shortest
    v = choice.speeds[:, JOINT_INDEX["RightHand"]].max()
    slow = np.full(45, np.inf)
    slow[JOINT_INDEX["RightHand"]] = 0.6 * v  # the 0.4 s blend is too fast for this bound
    choice = poses.choose_windows(frames, gen, spans, fps=FPS, bound=slow, positions_of=positions_of, arm=arm)
    w_in, w_out = choice.windows[1]
    assert w_in[0] > 0.4 * FPS and w_out[0] > 0.4 * FPS
    assert choice.speeds[:, JOINT_INDEX["RightHand"]].max() <= 0.6 * v * (1 + 1e-9)
    assert angle_deg(choice.quats[100, 1], pose) < 1e-9


def test_crossfade_keeps_the_old_motion_at_and_outside_the_ends():
    T, B = 100, 4
    frames = 10.0 + np.arange(T)
    old, new = smooth_track(T, B, seed=6), smooth_track(T, B, seed=7)
    out = poses.crossfade(frames, old, new, 40.0, 80.0, 12.0)
    outside = (frames <= 40) | (frames >= 80)
    np.testing.assert_allclose(np.abs(np.einsum("tbi,tbi->tb", out[outside], old[outside])), 1, atol=1e-12)
    middle = (frames >= 52) & (frames <= 68)
    np.testing.assert_allclose(np.abs(np.einsum("tbi,tbi->tb", out[middle], new[middle])), 1, atol=1e-12)
    # the speed across the joins is the old motion's (the weight's slope is zero at both ends)
    for i in (int(40 - 10), int(80 - 10) - 1):
        assert abs(angle_deg(out[i, 0], out[i + 1, 0]) - angle_deg(old[i, 0], old[i + 1, 0])) < \
            0.05 * angle_deg(old[i + 1, 0], new[i + 1, 0]) + 1e-9


@pytest.mark.parametrize("text, words", [("", "empty"), ("  ", "empty"), ("90-30", "reversed"),
                                         ("30-31", "at least 3"), ("a-b", "A-B"), ("1.5-9", "A-B"),
                                         ("1-9999999", "-1048574 to 1048574")])
def test_frame_range_bad_input(text, words):
    with pytest.raises(RangeError, match=words):
        limits.frame_range(text)


def test_frame_range_reads_negative_and_spaced_frames():
    assert limits.frame_range(" -10 - 20 ") == (-10, 20)
    assert issubclass(RangeError, GestureError)


def test_the_search_is_pulled_towards_keyed_poses_and_unchanged_without_them():
    """Real speech, the bundled model and library: with keyed moments (library poses, so they
    are reachable) the matched motion passes nearer them; with none it is the same motion."""
    from ddcccae_core.speech import audio
    from ddcccae_core import matching
    from ddcccae_core.model import runtime
    from tests.support import ROOT
    model, lib = runtime.load_model(), library.load()
    samples, sr = audio.load_audio(ROOT / "examples" / "speech_librivox_kittens.ogg")
    speech = model.speech_features(samples, sr)
    opts = matching.MatchOptions(seed=3)
    free = matching.run(matching.make_generation(model, speech, library=lib, options=opts))
    same = matching.run(matching.make_generation(model, speech, library=lib, options=opts, poses=None))
    np.testing.assert_array_equal(free, same)
    rng = np.random.default_rng(0)
    frames = np.array([40, 120, 200])
    picks = rng.integers(0, lib.n_frames, len(frames))
    joints = np.tile(poses.below(["RightArm"]) & lib.joint_mask, (len(frames), 1))
    targets = poses.PoseTargets(frames, lib.positions[picks], joints, poses.arm_length(lib.positions))
    pulled = matching.run(matching.make_generation(model, speech, library=lib, options=opts, poses=targets))

    def gap(motion):
        return np.mean([np.linalg.norm(motion[f][m] - p[m], axis=-1).mean()
                        for f, p, m in zip(frames, targets.positions, joints)]) / targets.scale

    assert gap(pulled) < 0.8 * gap(free)
    # the take as a whole still moves as much as the speech makes it
    from ddcccae_core.research import metrics
    assert metrics.wrist_amplitude(pulled) == pytest.approx(metrics.wrist_amplitude(free), rel=0.25)


def test_limit_near_keeps_capture_speed_around_poses_only():
    lib = library.load()
    base = np.asarray(lib.positions[:600], np.float64)
    wobble = np.zeros_like(base)
    wobble[300:420] = 8.0 * np.sin(np.arange(120) / 2.0)[:, None, None]  # fast, frames 300-419
    motion = base + wobble
    vmax = np.full(45, 1.5)
    out = poses.limit_near(motion, [(330, 340)], vmax, margin=20).astype(np.float64)
    step = np.linalg.norm(np.diff(out, axis=0), axis=-1)
    own = np.linalg.norm(np.diff(motion, axis=0), axis=-1)
    assert step[310:360].max() <= 1.5 * (1 + 1e-5)                       # inside: capture speed
    np.testing.assert_allclose(out[:310], motion[:310], atol=1e-4)       # before: untouched
    np.testing.assert_allclose(out[480:], motion[480:], atol=1e-4)       # well after: the motion again
    assert step[360:480].max() <= 1.5 * own[300:480].max()  # no jump on the way back to it
    # a motion fast to the end: limited around the pose, faded back in, the rest its own
    wobble[300:] = 8.0 * np.sin(np.arange(300) / 2.0)[:, None, None]
    motion = base + wobble
    out = poses.limit_near(motion, [(330, 340)], vmax, margin=20).astype(np.float64)
    assert np.linalg.norm(np.diff(out, axis=0), axis=-1)[310:360].max() <= 1.5 * (1 + 1e-5)
    np.testing.assert_allclose(out[400:], motion[400:], atol=1e-4)
