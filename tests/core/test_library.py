"""Motion libraries on real captures: the BEAT take (Trinity joint names, 15 fps) and the
PyMO capture (another skeleton, 23 joints, 120 fps, inches)."""

import json
import shutil
import zipfile

import numpy as np
import pytest

from ddcccae_core.motion import bvh, skeleton
from ddcccae_core import cli
from ddcccae_core.matching import library
from ddcccae_core.matching.library import data, npz, sources
from ddcccae_core.motion import proportions
from ddcccae_core.common.errors import GestureError, LibraryError, OutputError
from ddcccae_core.motion.skeleton import JOINT_INDEX, JOINTS
from tests.rounding import U32
from tests.support import FIXTURES

BEAT = FIXTURES / "beat_scott" / "2_scott_0_1_1.bvh"
PYMO = FIXTURES / "pymo" / "AV_8Walk_Meredith_HVHA_Rep1.bvh"
BEAT_LICENCE = "CC BY-NC 4.0 (BEAT, Liu et al. 2022): non-commercial use only, with attribution"
PYMO_CARRIED = ["Spine", "Head"] + [f"{s}{j}" for s in ("Right", "Left")
                                    for j in ("Shoulder", "Arm", "ForeArm", "Hand")]


@pytest.fixture(scope="module")
def beat_positions():
    return bvh.upper_body_positions(bvh.read_bvh(BEAT))


@pytest.fixture(scope="module")
def mixed():
    """BEAT first (the reference body), then the PyMO capture; both mirrored."""
    return library.build([BEAT, PYMO], mirror=True, licence="test licence")


def _idx(names):
    return [JOINT_INDEX[j] for j in names]


def _rewrite(src, dst, *, manifest=None, arrays=None, drop=()):
    """Copy a library file, replacing its manifest (a dict) or some arrays, or dropping members."""
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            name = info.filename[:-4]
            if name in drop:
                continue
            if name == "manifest" and manifest is not None:
                data = npz._npy_bytes(np.frombuffer(json.dumps(manifest).encode(), dtype=np.uint8))
            elif arrays and name in arrays:
                data = npz._npy_bytes(arrays[name])
            else:
                data = zin.read(info)
            zout.writestr(info.filename, data)
    return dst


# ---------------------------------------------------------------------------------------
# The bundled library


def test_bundled_library_is_the_beat_take_and_its_mirror_and_matches_a_fresh_build(beat_positions):
    bundled = library.load()
    fresh = library.build([BEAT], mirror=True, licence=BEAT_LICENCE, derive=True)
    assert library.BUNDLED_LIBRARY.stat().st_size < 5 * 1024 * 1024
    for name in ("clip_starts", "joint_mask"):
        assert np.array_equal(getattr(bundled, name), getattr(fresh, name)), name
    # The bundled file was built on another machine, whose float64 forward kinematics (libm's
    # sin and cos) may differ in the last float64 bits: a float32 value then moves by at most
    # one float32 ulp. (Measured: bit-identical here, with and without numpy's AVX-512 loops.)
    for name in ("positions", "bone_lengths"):
        got, want = getattr(bundled, name), getattr(fresh, name)
        ulp = np.maximum(np.spacing(np.abs(got)), np.spacing(np.abs(want)))
        assert got.dtype == want.dtype == np.float32 and (np.abs(got - want) <= ulp).all(), name
    assert [s["name"] for s in bundled.manifest["sources"]] == ["2_scott_0_1_1.bvh"] * 2 + \
        ["2_scott_0_1_1.bvh (idle, derived)"] * 2
    assert [s.get("idle", False) for s in bundled.manifest["sources"]] == [False, False, True, True]
    assert [s["licence"] for s in bundled.manifest["sources"]] == [BEAT_LICENCE] * 4
    assert "CC BY-NC 4.0" in library.describe(bundled)
    # One source: it is the reference body, so its positions are stored exactly.
    assert bundled.n_clips == 4 and bundled.joint_mask.all()
    assert np.array_equal(fresh.clip(0), beat_positions)
    assert np.array_equal(fresh.clip(1), skeleton.mirror_positions(beat_positions))


def test_model_card_names_the_bundled_library_and_its_command():
    card = (library.BUNDLED_LIBRARY.parent / "MODEL_CARD.md").read_text(encoding="utf-8")
    assert "library.npz" in card and "library build tests/fixtures/beat_scott/2_scott_0_1_1.bvh --mirror --derive-idle" in card


# ---------------------------------------------------------------------------------------
# Files


def test_save_load_round_trip_is_exact_and_deterministic(mixed, tmp_path):
    a = library.save(mixed, tmp_path / "a.npz")
    b = library.save(mixed, tmp_path / "b.npz")
    assert a.read_bytes() == b.read_bytes()
    back = library.load(a)
    for name in ("positions", "clip_starts", "joint_mask", "bone_lengths"):
        got, want = getattr(back, name), getattr(mixed, name)
        assert got.dtype == want.dtype and np.array_equal(got, want), name
    assert back.manifest == mixed.manifest
    with zipfile.ZipFile(a) as zf:
        assert sorted(zf.namelist()) == sorted(f"{n}.npy" for n in data._ARRAYS if n != "speech")
    with np.load(a, allow_pickle=False) as npz:  # plain arrays any numpy reads
        assert npz["positions"].dtype == np.float32 and npz["manifest"].dtype == np.uint8
        assert json.loads(npz["manifest"].tobytes())["format"] == library.FORMAT


def test_manifest_describes_every_clip(mixed):
    m = mixed.manifest
    assert (m["format"], m["format_version"], m["fps"]) == (library.FORMAT, 1, 20.0)
    assert m["joints"] == list(JOINTS)
    assert m["frames"] == mixed.n_frames == 2 * 1275 + 2 * 178  # 957 @ 15 fps, 1064 @ 120 fps
    assert m["clips"] == mixed.n_clips == 4
    assert m["seconds"] == pytest.approx(mixed.seconds)
    names = [s["name"] for s in m["sources"]]
    assert names == [BEAT.name, BEAT.name, PYMO.name, PYMO.name]
    assert [s["mirrored"] for s in m["sources"]] == [False, True, False, True]
    assert [s["frames"] for s in m["sources"]] == np.diff(mixed.clip_starts).tolist()
    assert all(s["licence"] == "test licence" for s in m["sources"])
    beat, pymo = m["sources"][0], m["sources"][2]
    assert (beat["source_fps"], beat["source_frames"], beat["path"]) == (15.0, 957, str(BEAT))
    assert (pymo["source_fps"], pymo["source_frames"]) == (120.0, 1064)
    assert beat["joints_carried"] == 45 and pymo["joints_carried"] == len(PYMO_CARRIED)
    assert sorted(pymo["bones"]) == sorted(PYMO_CARRIED + ["RightHandThumb1", "LeftHandThumb1"])
    assert pymo["joints_on_parent"] == ["RightHandThumb1", "LeftHandThumb1"]
    assert m["reference"]["source"] == BEAT.name
    assert m["joints_carried"] == PYMO_CARRIED  # the joints every clip carries, in model order
    text = library.describe(mixed)
    assert "4 clips (2 mirrored)" in text and PYMO.name in text and "Spine1" in text


# ---------------------------------------------------------------------------------------
# Mirroring, proportions, filled joints


def test_mirror_doubles_the_clips_and_really_mirrors(mixed):
    plain = library.build([BEAT, PYMO], licence="test licence")
    assert plain.n_clips * 2 == mixed.n_clips and plain.n_frames * 2 == mixed.n_frames
    for c in range(plain.n_clips):
        original, mirrored = mixed.clip(2 * c), mixed.clip(2 * c + 1)
        assert np.array_equal(original, plain.clip(c))
        assert np.array_equal(mirrored, skeleton.mirror_positions(original))
        # really a mirror image: the right wrist's X is the left wrist's, negated
        r, l = JOINT_INDEX["RightHand"], JOINT_INDEX["LeftHand"]
        assert np.allclose(mirrored[:, r, 0], -original[:, l, 0]) and not np.allclose(mirrored, original)


def test_reproportioning_keeps_directions_and_sets_the_reference_lengths(mixed):
    beat = bvh.upper_body_positions(bvh.read_bvh(BEAT))
    beat_lengths = proportions.bone_lengths(beat)
    # One side measures the float32 positions, the other the positions before that rounding:
    # each bone end differs by at most U32·|position|, then the length is cast to float32.
    # (A 3.9 cm bone far from the Hips differs by 0.8e-6 of its length.)
    rounding = U32 * (np.abs(beat_lengths) + 2 * np.abs(beat).max())
    assert (np.abs(mixed.bone_lengths - beat_lengths) <= rounding).all()
    raw, mask, _ = library.source_positions(PYMO)
    clip = mixed.clip(2).astype(np.float64)
    carried = _idx(PYMO_CARRIED)
    got = proportions.bone_lengths(clip)[carried]
    assert np.allclose(got, mixed.bone_lengths[carried], rtol=1e-4)
    # PyMO is in inches with a short arm: its forearm really changed length
    pymo_forearm = proportions.bone_lengths(np.nan_to_num(raw))[JOINT_INDEX["LeftHand"]]
    assert abs(pymo_forearm - mixed.bone_lengths[JOINT_INDEX["LeftHand"]]) > 10
    # bone directions of the carried chain (Spine, arms) are the source's
    for j in _idx(["Spine"] + [f"{s}{k}" for s in ("Right", "Left") for k in ("Arm", "ForeArm", "Hand")]):
        parent = skeleton.PARENTS[j]
        src = raw[:, j] - (raw[:, parent] if parent >= 0 else 0)
        out = clip[:, j] - (clip[:, parent] if parent >= 0 else 0)
        cos = np.sum(src * out, axis=1) / np.linalg.norm(src, axis=1) / np.linalg.norm(out, axis=1)
        assert cos.min() > 1 - 1e-6, JOINTS[j]


def test_pymo_alone_keeps_its_own_body_and_masks_what_it_lacks():
    lib = library.build([PYMO])
    raw, mask, _ = library.source_positions(PYMO)
    assert lib.n_frames == 178 and lib.manifest["sources"][0]["unit_scale"] == 1.0
    # inches are not detected; `library info` says the body is implausible for centimetres
    text = library.describe(lib)
    assert "19.2 cm; an adult's is 45-70 cm" in text and "RightHand fingers (15)" in text
    assert "an adult's" not in library.describe(library.load())
    assert [j for j, m in zip(JOINTS, lib.joint_mask) if m] == PYMO_CARRIED
    carried = _idx(PYMO_CARRIED)
    assert np.allclose(lib.positions[:, carried], raw[:, carried], atol=1e-4)  # its own body: unchanged
    assert np.all(np.isfinite(lib.positions))
    # filled spine and neck lie between the carried Spine and Head; fingers near the hand
    p = lib.positions.astype(np.float64)
    spine, head = p[:, JOINT_INDEX["Spine"]], p[:, JOINT_INDEX["Head"]]
    span = np.linalg.norm(head - spine, axis=1)
    for j in ("Spine1", "Spine2", "Spine3", "Neck", "Neck1"):
        x = p[:, JOINT_INDEX[j]]
        assert np.all(np.linalg.norm(x - spine, axis=1) < span) and np.all(np.linalg.norm(x - head, axis=1) < span)
    for side in ("Right", "Left"):
        hand = p[:, JOINT_INDEX[f"{side}Hand"]]
        forearm = np.linalg.norm(hand - p[:, JOINT_INDEX[f"{side}ForeArm"]], axis=1)
        for f in ("Thumb", "Index", "Pinky"):
            tip = p[:, JOINT_INDEX[f"{side}Hand{f}3"]]
            assert np.all(np.linalg.norm(tip - hand, axis=1) < forearm)


def test_filled_joints_follow_the_body_on_the_beat_take(beat_positions):
    """Drop what PyMO lacks from the BEAT take: carried joints stay exact, filled ones stay
    within a hand's length of the capture, and the mask says which are which."""
    mask = np.zeros(45, dtype=bool)
    mask[_idx(PYMO_CARRIED)] = True
    holed = beat_positions.copy()
    holed[:, ~mask] = np.nan
    lib = library.from_clips([holed], names=["holed"], joint_mask=mask)
    assert np.array_equal(lib.joint_mask, mask)
    assert np.array_equal(lib.positions[:, mask], beat_positions[:, mask])
    err = np.linalg.norm(lib.positions - beat_positions, axis=-1)[:, ~mask]
    # cm: the Trinity rest spine and fingers on BEAT's body (measured: median <= 11.6, max 20.6;
    # the fingers' curl and the hand's twist are unknown from positions)
    assert np.median(err, axis=0).max() < 13.0 and err.max() < 25.0
    assert err.max(axis=0).min() > 0.0  # really filled, not copied


def test_metres_are_taken_to_centimetres(beat_positions):
    lib = library.from_clips([beat_positions / 100.0], names=["metres"])
    assert lib.manifest["sources"][0]["unit_scale"] == 100.0
    assert np.allclose(lib.positions, beat_positions, atol=1e-3)


def test_mixed_libraries_share_one_body_whatever_the_order():
    lib = library.build([PYMO, BEAT])
    pymo_lengths = proportions.bone_lengths(np.nan_to_num(library.source_positions(PYMO)[0]))
    arm = _idx(["LeftArm", "LeftForeArm", "LeftHand"])
    assert np.allclose(lib.bone_lengths[arm], pymo_lengths[arm], rtol=1e-5)
    beat_in_lib = lib.clip(1).astype(np.float64)
    assert np.allclose(proportions.bone_lengths(beat_in_lib)[arm], lib.bone_lengths[arm], rtol=1e-4)


def test_joint_map_by_name_and_unknown_name():
    lib = library.build([PYMO], joint_map="trinity")
    assert lib.manifest["sources"][0]["joint_map"] == "Trinity / GENEA 2020"
    with pytest.raises(LibraryError, match="no joint map named 'nope'.*Mixamo"):
        library.build([PYMO], joint_map="nope")


def _renamed_pymo(tmp_path, rename, name="renamed.bvh"):
    import re

    text = PYMO.read_text()
    text = re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", lambda m: m.group(1) + rename(m.group(2)), text, flags=re.M)
    path = tmp_path / name
    path.write_text(text)
    return path


def test_a_mixamo_named_skeleton_is_detected_through_its_preset(tmp_path):
    path = _renamed_pymo(tmp_path, lambda n: f"mixamorig:{n}")
    lib = library.build([path])
    source = lib.manifest["sources"][0]
    assert source["joint_map"] == "Mixamo" and source["bones"]["LeftForeArm"] == "mixamorig:LeftForeArm"
    plain = library.build([PYMO])
    assert np.array_equal(lib.positions, plain.positions)  # same motion, other names


def test_a_users_bone_map_file_maps_other_names(tmp_path):
    names = {"Spine": "chest", "Head": "head"}
    for side, s in (("Left", "l"), ("Right", "r")):
        names.update({f"{side}Shoulder": f"clavicle_{s}", f"{side}Arm": f"upperarm_{s}",
                      f"{side}ForeArm": f"lowerarm_{s}", f"{side}Hand": f"hand_{s}"})
    path = _renamed_pymo(tmp_path, lambda n: names.get(n, n))
    # Unreal-style names: the bundled Unreal preset maps all but "chest" (its spine is spine_01..)
    detected = library.build([path])
    assert detected.manifest["sources"][0]["joint_map"] == "Unreal mannequin"
    assert not detected.joint_mask[JOINT_INDEX["Spine"]] and detected.joint_mask[JOINT_INDEX["Head"]]
    bone_map = tmp_path / "my_rig.json"
    bone_map.write_text(json.dumps({"format": 1, "name": "My rig", "joints": {k: [v] for k, v in names.items()}}))
    lib = library.build([path], joint_map=str(bone_map))
    assert lib.manifest["sources"][0]["joint_map"] == "My rig"
    assert [j for j, m in zip(JOINTS, lib.joint_mask) if m] == PYMO_CARRIED
    assert np.array_equal(lib.positions[:, lib.joint_mask], library.build([PYMO]).positions[:, lib.joint_mask])


def test_a_skeleton_no_preset_knows_is_refused_with_a_hint(tmp_path, capsys):
    path = _renamed_pymo(tmp_path, lambda n: "bone_" + n[::-1], name="odd.bvh")
    with pytest.raises(LibraryError, match=r"odd\.bvh: no bone map preset matches .*a joint map"):
        library.build([path])
    assert cli.main(["library", "build", str(path), "--out", str(tmp_path / "lib.npz")]) == 2
    assert capsys.readouterr().err.startswith(f"error: {path}: no bone map preset matches")


def test_progress_and_cancel(tmp_path):
    seen = []
    library.build([BEAT, PYMO], progress=seen.append)
    assert seen == [0.5, 1.0]
    calls = []

    def cancel():
        calls.append(1)
        return len(calls) > 1

    with pytest.raises(library.LibraryCancelled):
        library.build([BEAT, PYMO], cancel=cancel)


def test_folders_are_searched_recursively_and_a_licence_file_beside_is_noted(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    shutil.copy(PYMO, tmp_path / "a" / "b" / "walk.BVH")
    shutil.copy(PYMO, tmp_path / "a" / "walk.bvh")
    (tmp_path / "a" / "b" / "LICENSE").write_text("\nMIT License\n\nCopyright ...\n")
    lib = library.build([tmp_path])
    sources = lib.manifest["sources"]
    assert [s["path"] for s in sources] == [str(tmp_path / "a" / "b" / "walk.BVH"), str(tmp_path / "a" / "walk.bvh")]
    assert sources[0]["licence"] == "MIT License" and sources[0]["licence_file"].endswith("LICENSE")
    assert sources[1]["licence"] == ""


# ---------------------------------------------------------------------------------------
# Bad input


def test_empty_library_is_refused(beat_positions):
    with pytest.raises(LibraryError, match="no clips"):
        library.from_clips([], names=[])
    with pytest.raises(LibraryError, match="no frames"):
        library.from_clips([beat_positions[:0]], names=["empty"])


def test_a_source_without_the_arm_joints_is_refused(tmp_path, beat_positions):
    mask = np.ones(45, dtype=bool)
    mask[JOINT_INDEX["LeftForeArm"]] = False
    with pytest.raises(LibraryError, match="empty-arm: the skeleton lacks the arm joints LeftForeArm"):
        library.from_clips([beat_positions], names=["empty-arm"], joint_mask=mask)
    text = PYMO.read_text().replace("LeftHand\n", "LeftPaw\n").replace("LeftForeArm\n", "LeftElbow\n")
    armless = tmp_path / "armless.bvh"
    armless.write_text(text)
    with pytest.raises(LibraryError, match=r"armless\.bvh: the skeleton lacks the arm joints LeftForeArm, LeftHand"):
        library.build([armless])


def test_non_finite_positions_are_refused(beat_positions, tmp_path):
    bad = beat_positions.copy()
    bad[10, JOINT_INDEX["RightHand"], 1] = np.inf
    with pytest.raises(LibraryError, match="bad: positions contain NaN or infinite"):
        library.from_clips([bad], names=["bad"])
    # NaN in a joint the mask leaves out is fine: it is filled in
    mask = np.ones(45, dtype=bool)
    mask[JOINT_INDEX["RightHandPinky3"]] = False
    bad[:, JOINT_INDEX["RightHandPinky3"]] = np.nan
    bad[10, JOINT_INDEX["RightHand"], 1] = 0.0
    assert np.all(np.isfinite(library.from_clips([bad], names=["ok"], joint_mask=mask).positions))
    # and in a file
    good = library.save(library.from_clips([beat_positions], names=["x"]), tmp_path / "good.npz")
    nan = beat_positions.copy()
    nan[3, 3, 0] = np.nan
    path = _rewrite(good, tmp_path / "nan.npz", arrays={"positions": nan})
    with pytest.raises(LibraryError, match=f"{path}: library positions contain NaN"):
        library.load(path)


def test_a_source_shorter_than_one_frame_is_refused(tmp_path):
    text = PYMO.read_text()
    head = text[: text.index("Frames:")]
    empty = tmp_path / "empty.bvh"
    empty.write_text(head + "Frames: 0\nFrame Time: 0.008333\n")
    with pytest.raises(LibraryError, match=r"empty\.bvh: no motion frames"):
        library.build([empty])


def test_other_format_version_joint_set_and_format_name_are_refused(mixed, tmp_path):
    good = library.save(mixed, tmp_path / "good.npz")
    cases = {
        "version": (dict(mixed.manifest, format_version=3), "library format version 3"),
        # version 2 that says it holds speech but has no speech array
        "speech": (dict(mixed.manifest, format_version=2, speech={"features": "mfcc", "dims": 39}),
                   "no 'speech' array"),
        "joints": (dict(mixed.manifest, joints=list(JOINTS) + ["Hips"]), "another joint set \\(46 joints\\)"),
        "format": (dict(mixed.manifest, format="something-else"), "not a motion library"),
        "fps": (dict(mixed.manifest, fps=30.0), "30.0 fps"),
    }
    for name, (manifest, message) in cases.items():
        path = _rewrite(good, tmp_path / f"{name}.npz", manifest=manifest)
        with pytest.raises(LibraryError, match=f"{path}: .*{message}"):
            library.load(path)


def test_a_library_of_another_joint_set_shape_is_refused(mixed, tmp_path):
    """Arrays that disagree with the manifest are refused from their headers, before reading."""
    good = library.save(mixed, tmp_path / "good.npz")
    path = _rewrite(good, tmp_path / "57.npz", arrays={"positions": np.zeros((mixed.n_frames, 57, 3), np.float32)})
    with pytest.raises(LibraryError, match=r"array 'positions' is \(\d+, 57, 3\)"):
        library.load(path)
    path = _rewrite(good, tmp_path / "f64.npz", arrays={"positions": mixed.positions.astype(np.float64)})
    with pytest.raises(LibraryError, match="'positions' is .* float64"):
        library.load(path)
    path = _rewrite(good, tmp_path / "nomask.npz", drop=("joint_mask",))
    with pytest.raises(LibraryError, match="no 'joint_mask' array"):
        library.load(path)


def test_a_file_cannot_make_the_loader_allocate_what_its_manifest_does_not_say(mixed, tmp_path, monkeypatch):
    good = library.save(mixed, tmp_path / "good.npz")
    huge = dict(mixed.manifest, frames=library.MAX_FRAMES + 1)
    path = _rewrite(good, tmp_path / "huge.npz", manifest=huge)
    with pytest.raises(LibraryError, match="out of range"):
        library.load(path)
    # a positions header claiming a billion frames is refused without reading (or allocating) it
    with zipfile.ZipFile(good) as zf:
        raw = zf.read("positions.npy")
    header = np.lib.format.header_data_from_array_1_0(mixed.positions)
    header["shape"] = (10**9, 45, 3)
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    forged = buf.getvalue() + raw[len(buf.getvalue()):]
    path = tmp_path / "forged.npz"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(path, "w") as zout:
        for info in zin.infolist():
            zout.writestr(info.filename, forged if info.filename == "positions.npy" else zin.read(info))
    read = []
    real = npz._read_member
    monkeypatch.setattr(npz, "_read_member", lambda zf, name: read.append(name) or real(zf, name))
    with pytest.raises(LibraryError, match=f"{path}: array 'positions' .*\\(1000000000, 45, 3\\)"):
        library.load(path)
    assert read == ["manifest"]


def test_truncated_and_garbage_files_are_refused(mixed, tmp_path):
    good = library.save(mixed, tmp_path / "good.npz").read_bytes()
    for cut in (len(good) // 2, len(good) - 10, 30):
        path = tmp_path / f"cut{cut}.npz"
        path.write_bytes(good[:cut])
        with pytest.raises(LibraryError, match=f"{path}: "):
            library.load(path)
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"PK\x03\x04" + bytes(range(256)) * 10)
    with pytest.raises(LibraryError, match=f"{garbage}: not a readable motion library"):
        library.load(garbage)
    weights = library.BUNDLED_LIBRARY.parent / "weights.npz"  # an .npz that is not a library
    with pytest.raises(LibraryError, match=f"{weights}: not a motion library"):
        library.load(weights)


def test_missing_paths_folders_and_non_bvh_sources_are_refused(tmp_path):
    with pytest.raises(LibraryError, match=f"{tmp_path} is a folder"):
        library.load(tmp_path)
    with pytest.raises(LibraryError, match="nope.npz: no such library file"):
        library.load(tmp_path / "nope.npz")
    with pytest.raises(LibraryError, match="nope.bvh: no such BVH file or folder"):
        library.build([tmp_path / "nope.bvh"])
    with pytest.raises(LibraryError, match=f"{tmp_path}: no BVH files in this folder"):
        library.build([tmp_path])
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(LibraryError, match="notes.txt: not a BVH file"):
        library.build([tmp_path / "notes.txt"])
    with pytest.raises(LibraryError, match="no library sources"):
        library.build([])


def test_a_failed_save_leaves_the_old_file_as_it_was(mixed, tmp_path, monkeypatch):
    out = tmp_path / "lib.npz"
    out.write_bytes(b"the user's old library")

    def boom(array):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(npz, "_write_npy", lambda fh, array: boom(array))
    with pytest.raises(OutputError, match="No space left"):
        library.save(mixed, out)
    assert out.read_bytes() == b"the user's old library"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.npz"]  # no temporary left


# ---------------------------------------------------------------------------------------
# Command line


def test_cli_build_and_info(tmp_path, capsys):
    out = tmp_path / "lib.npz"
    assert cli.main(["library", "build", str(BEAT), str(PYMO.parent), "--out", str(out), "--mirror",
                     "--licence", "CC BY-NC 4.0 / MIT"]) == 0
    assert f"wrote {out} (2906 frames" in capsys.readouterr().out
    lib = library.load(out)
    assert lib.n_clips == 4 and lib.manifest["sources"][2]["licence"] == "CC BY-NC 4.0 / MIT"
    assert cli.main(["library", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "2906 frames at 20 fps = 145.3 s in 4 clips (2 mirrored)" in text
    assert "joints carried: 10 of 45" in text and "CC BY-NC 4.0 / MIT" in text
    assert cli.main(["library", "info"]) == 0  # the bundled library
    assert "3750 frames" in capsys.readouterr().out
    assert cli.main(["library", "build", str(PYMO), "--out", str(out), "--joint-map", "Mixamo"]) == 0
    assert library.load(out).manifest["sources"][0]["joint_map"] == "Mixamo"


@pytest.mark.parametrize("case", ["no_bvh", "missing", "out_is_input", "out_folder_missing", "out_parent_is_file",
                                  "out_is_folder", "out_suffix", "armless", "bad_map"])
def test_cli_bad_input_is_one_line_exit_2_and_the_old_output_stays(tmp_path, capsys, case):
    out = tmp_path / "lib.npz"
    out.write_bytes(b"old library")
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "file").write_text("x")
    armless = tmp_path / "armless.bvh"
    armless.write_text(PYMO.read_text().replace("RightArm\n", "RightWing\n"))
    copy = tmp_path / "take.bvh"
    shutil.copy(BEAT, copy)
    args = {
        "no_bvh": [str(empty), "--out", str(out)],
        "missing": [str(tmp_path / "gone.bvh"), "--out", str(out)],
        "out_is_input": [str(copy), "--out", str(copy)],
        "out_folder_missing": [str(BEAT), "--out", str(tmp_path / "no" / "lib.npz")],
        "out_parent_is_file": [str(BEAT), "--out", str(tmp_path / "file" / "lib.npz")],
        "out_is_folder": [str(BEAT), "--out", str(empty)],
        "out_suffix": [str(BEAT), "--out", str(tmp_path / "lib.json")],
        "armless": [str(armless), "--out", str(out)],
        "bad_map": [str(BEAT), "--out", str(out), "--joint-map", "nope"],
    }[case]
    before = copy.read_bytes()
    assert cli.main(["library", "build", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert out.read_bytes() == b"old library" and copy.read_bytes() == before
    assert not (tmp_path / "no").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["armless.bvh", "empty", "file", "lib.npz", "take.bvh"]


def test_cli_info_on_a_bad_file_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    assert cli.main(["library", "info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {bad}: ") and err.count("\n") == 1


def test_options_are_checked_before_any_file_is_read(monkeypatch, beat_positions):
    monkeypatch.setattr(sources, "source_positions", lambda *a, **k: pytest.fail("read a source"))
    with pytest.raises(LibraryError, match="no joint map named"):
        library.build([BEAT], joint_map="nope")
    with pytest.raises(LibraryError, match="more than the 4000"):
        library.build([BEAT], licence="x" * 4001)
    with pytest.raises(LibraryError, match="a licence must be text"):
        library.from_clips([beat_positions], names=["a"], licences=[3])


def test_the_library_does_not_change_the_callers_arrays(beat_positions):
    clip = beat_positions.copy()
    lib = library.MotionLibrary(clip, np.array([0, len(clip)]), np.ones(45, dtype=bool), {})
    assert clip.flags.writeable and not lib.positions.flags.writeable
    assert np.allclose(lib.bone_lengths, proportions.bone_lengths(clip))
    with pytest.raises(LibraryError, match="int64"):
        library.MotionLibrary(clip, np.array([0, len(clip)], dtype=np.int32), np.ones(45, dtype=bool), {})
    with pytest.raises(LibraryError, match="strictly"):
        library.MotionLibrary(clip, np.array([0, 0, len(clip)]), np.ones(45, dtype=bool), {})


def test_library_error_is_a_gesture_error():
    assert issubclass(library.LibraryCancelled, LibraryError) and issubclass(LibraryError, GestureError)


def test_idle_sources_are_marked_and_a_stranger_is_refused(tmp_path, capsys):
    out = tmp_path / "lib.npz"
    assert cli.main(["library", "build", str(BEAT), str(PYMO), "--idle", str(PYMO), "--out", str(out)]) == 0
    lib = library.load(out)
    assert [s.get("idle", False) for s in lib.manifest["sources"]] == [False, True]
    capsys.readouterr()
    assert cli.main(["library", "info", str(out)]) == 0
    assert "1 idle" in capsys.readouterr().out
    out.write_bytes(b"old")
    assert cli.main(["library", "build", str(BEAT), "--idle", str(PYMO), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "--idle" in err[0] and "not one of" in err[0]
    assert out.read_bytes() == b"old"


def test_derived_idle_motion_is_the_captures_rest_pose_drifting_slowly(beat_positions):
    idle = library.derive_idle(beat_positions)
    assert idle.shape == (600, 45, 3) and np.isfinite(idle).all()
    hands = [skeleton.JOINT_INDEX["RightHand"], skeleton.JOINT_INDEX["LeftHand"]]
    step = np.linalg.norm(np.diff(idle[:, hands], axis=0), axis=-1).sum(axis=1)  # both wrists, cm/frame
    assert 0.02 < step.mean() < 0.6          # moves, slowly (the speaker talking: 5.5)
    # the hands hang: the capture's own lowest calm pose, lower than in 80 % of its frames
    # (measured: 91 %; the median frame holds them 19 cm higher)
    assert idle[:, hands, 1].mean() < np.percentile(beat_positions[:, hands, 1].mean(axis=1), 20)


def test_speech_beside_a_source_is_stored_and_version_1_still_loads(tmp_path, capsys):
    folder = tmp_path / "take"
    folder.mkdir()
    shutil.copy(BEAT, folder / BEAT.name)
    shutil.copy(BEAT.with_suffix(".wav"), folder / "2_scott_0_1_1.wav")
    shutil.copy(PYMO, folder / PYMO.name)  # no audio beside it: no speech, not an error
    out = tmp_path / "speech.npz"
    assert cli.main(["library", "build", str(folder), "--mirror", "--speech", "--out", str(out)]) == 0
    lib = library.load(out)
    assert lib.manifest["format_version"] == 2 and lib.manifest["speech"]["dims"] == 39
    assert [s["speech"] for s in lib.manifest["sources"]] == [True, True, False, False]
    has = lib.speech_frames()
    assert lib.speech.shape == (lib.n_frames, 39) and has.sum() == 2 * 1275
    # the clip's own speech, row for row: the take's MFCC, and its mirror keeps it
    from ddcccae_core.speech import audio, features
    x, sr = audio.load_audio(BEAT.with_suffix(".wav"))
    m = features.mfcc(x, sr)
    np.testing.assert_array_equal(lib.speech[:len(m)][:1275], m[:1275])
    np.testing.assert_array_equal(lib.speech[1275:2550], lib.speech[:1275])
    assert not lib.speech[~has].any()
    assert library.load().manifest["format_version"] == 1 and library.load().speech is None  # version 1 loads


def test_audio_of_another_length_is_refused_when_the_library_is_built(tmp_path, capsys):
    import soundfile

    folder = tmp_path / "take"
    folder.mkdir()
    shutil.copy(BEAT, folder / BEAT.name)
    soundfile.write(str(folder / "2_scott_0_1_1.wav"), np.zeros(16000 * 62, np.float32), 16000)  # 1.75 s short
    out = tmp_path / "speech.npz"
    assert cli.main(["library", "build", str(folder), "--speech", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2_scott_0_1_1.wav" in err[0] and "not the same take" in err[0]
    assert not out.exists()
    # without --speech the audio is not read at all
    assert cli.main(["library", "build", str(folder), "--out", str(out)]) == 0

def test_without_frames_splits_the_clip_and_its_mirror_and_keeps_the_manifest_consistent(tmp_path):
    lib = library.load()  # the BEAT take, its mirror, derived idle motion and its mirror
    out = library.without_frames(lib, [(0, 200, 400)], reason="test")
    # The take and its mirror lose the same 200 frames, each split in two; idle clips stay.
    assert out.n_frames == lib.n_frames - 400 and out.n_clips == lib.n_clips + 2
    src = out.manifest["sources"]
    assert [(s["mirrored"], s.get("excerpt"), s.get("idle", False)) for s in src] == [
        (False, [0, 200], False), (False, [400, 1275], False), (True, [0, 200], False), (True, [400, 1275], False),
        (False, None, True), (True, None, True)]
    np.testing.assert_array_equal(out.clip(0), lib.clip(0)[:200])
    np.testing.assert_array_equal(out.clip(1), lib.clip(0)[400:])
    np.testing.assert_array_equal(out.clip(3), lib.clip(1)[400:])
    np.testing.assert_array_equal(out.clip(4), lib.clip(2))
    assert [s["frames"] for s in src] == np.diff(out.clip_starts).tolist()
    assert out.manifest["frames"] == out.n_frames and out.manifest["clips"] == out.n_clips
    assert out.manifest["excluded"] == [{"name": "2_scott_0_1_1.bvh", "mirrored": m, "frames": [200, 400],
                                         "reason": "test"} for m in (False, True)]
    np.testing.assert_array_equal(out.bone_lengths, lib.bone_lengths)
    again = library.load(library.save(out, tmp_path / "cut.npz"))  # a valid library file
    np.testing.assert_array_equal(again.positions, out.positions)
    assert again.manifest == out.manifest
    # Excluding again from an excerpt counts frames of the original clip; the mirror follows.
    twice = library.without_frames(out, [(1, 0, 100)])
    assert [s.get("excerpt") for s in twice.manifest["sources"][:4]] == [[0, 200], [500, 1275], [0, 200], [500, 1275]]
    assert twice.manifest["excluded"][-1] == {"name": "2_scott_0_1_1.bvh", "mirrored": True, "frames": [400, 500]}
    # mirror=False leaves the mirror whole; a range past a clip's end is clamped.
    one = library.without_frames(lib, [(1, 1200, 5000)], mirror=False)
    assert np.diff(one.clip_starts).tolist() == [1275, 1200, 600, 600]
    assert library.without_frames(lib, []) is lib
    with pytest.raises(LibraryError, match="empty"):
        library.without_frames(lib, [(c, 0, 2000) for c in range(lib.n_clips)])
    with pytest.raises(LibraryError, match="clip 9 out of range"):
        library.without_frames(lib, [(9, 0, 10)])


def test_frames_near_finds_the_capture_and_not_another_take(beat_positions):
    lib = library.load()
    seg = beat_positions[300:340]
    lf, qf = library.frames_near(lib, seg)
    clips = lib.clip_index()[lf]
    assert set(clips.tolist()) == {0}                        # the mirror is another pose, the idle clips too
    exact = lf[lf - qf == 300]
    assert len(exact) == 40                                   # every frame finds itself (distance 0)
    trinity = library.build([FIXTURES / "trinity" / "gesticulator_output_trinity_skeleton.bvh"])
    assert len(library.frames_near(trinity, seg)[0]) == 0
    # the 1 cm tolerance is a real threshold: 2 cm of noise on every joint is not the capture
    rng = np.random.default_rng(0)
    noisy = seg + rng.normal(0, 2.0, seg.shape).astype(np.float32)
    assert len(library.frames_near(lib, noisy)[0]) == 0
    assert len(library.frames_near(lib, noisy, tolerance_cm=5.0)[0]) > 0
