"""Rig and scene file checks (ddcccae_core/motion/rig_files.py): real files pass, broken ones are one
error naming the file, and a hostile FBX is refused from its structure in milliseconds."""

import os
import resource
import struct
import time

import pytest

from ddcccae_core.motion import rig_files
from tests.support import FIXTURES, GENEA2020_FBX

GLTF = FIXTURES / "rigs" / "genea2023_model" / "GENEA_Model.gltf"
GLB = FIXTURES / "rigs" / "RobotExpressive.glb"


def test_the_shipped_rigs_pass():
    assert rig_files.check_fbx(GENEA2020_FBX) == 7500
    rig_files.check_gltf(GLTF)
    rig_files.check_gltf(GLB)


def _hostile(path):
    """The FBX magic, version 7400 and 3000 random bytes: Blender's importer took 8 GB on it."""
    path.write_bytes(rig_files.FBX_MAGIC + struct.pack("<I", 7400) + os.urandom(3000))
    return path


def test_a_hostile_fbx_is_refused_fast_and_small(tmp_path):
    path = _hostile(tmp_path / "evil.fbx")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    for _ in range(20):  # random bytes: each try a new file; every one must be refused
        path.write_bytes(rig_files.FBX_MAGIC + struct.pack("<I", 7400) + os.urandom(3000))
        with pytest.raises(rig_files.RigFileError, match=str(path)):
            rig_files.check_fbx(path)
    assert time.perf_counter() - t0 < 5.0  # generous: it reads a few dozen bytes per file
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 100_000  # kB


@pytest.mark.parametrize("make, message", [
    (lambda real: real[: len(real) // 2], "outside the file"),                  # cut mid-way
    (lambda real: real[:27], "cut off at byte 27"),
    (lambda real: b"; FBX 7.4.0 project file\n; ----\n", "an ASCII FBX"),
    (lambda real: os.urandom(4000), "not an FBX file"),
    (lambda real: rig_files.FBX_MAGIC + struct.pack("<I", 6100) + real[27:], "FBX version 6100"),
    (lambda real: b"", "not an FBX file"),
])
def test_broken_fbx_files_are_one_clear_error(tmp_path, make, message):
    path = tmp_path / "rig.fbx"
    path.write_bytes(make(GENEA2020_FBX.read_bytes()))
    with pytest.raises(rig_files.RigFileError, match=message) as err:
        rig_files.check_fbx(path)
    assert str(err.value).startswith(str(path)) and "\n" not in str(err.value)


@pytest.mark.parametrize("name, data, message", [
    ("r.glb", lambda: GLB.read_bytes()[:5000], "header says .* bytes, the file has 5000"),
    ("r.glb", lambda: b"glTF" + struct.pack("<IIII", 1, 20, 0, 0), "GLB version 1"),
    ("r.glb", lambda: os.urandom(100), "not a GLB file"),
    ("r.gltf", lambda: b"{ nope", "not valid JSON"),
    ("r.gltf", lambda: b'{"asset": ' * 100 + b"{}" + b"}" * 100, "JSON nested 101 deep"),  # common/files bounds
    ("r.gltf", lambda: b'{"asset": {"version": "2.0"}, "n": 1' + b"0" * 400 + b"}", "integer .* out of range"),
    ("r.gltf", lambda: b'{"scenes": []}', "no 'asset'"),
])
def test_broken_gltf_files_are_one_clear_error(tmp_path, name, data, message):
    path = tmp_path / name
    path.write_bytes(data())
    with pytest.raises(rig_files.RigFileError, match=message):
        rig_files.check_gltf(path)


def test_blend_magic(tmp_path):
    good = tmp_path / "a.blend"
    good.write_bytes(b"BLENDER-v402" + b"\0" * 100)
    rig_files.check_blend(good)
    bad = tmp_path / "b.blend"
    bad.write_bytes(os.urandom(200))
    with pytest.raises(rig_files.RigFileError, match="not a .blend file"):
        rig_files.check_blend(bad)


def test_import_size_counts_what_the_importer_reads(tmp_path):
    """The bound on an import's memory scales with this: a .gltf with its buffer and image
    files, not with a data: URI, a missing file or a URL; any other file its own size."""
    assert rig_files.import_size(GENEA2020_FBX) == GENEA2020_FBX.stat().st_size
    assert rig_files.import_size(GLB) == GLB.stat().st_size
    beside = sum((GLTF.parent / n).stat().st_size for n in ("GENEA_Model.gltf", "GENEA_Model.bin", "Albedo.png"))
    assert rig_files.import_size(GLTF) == beside
    (tmp_path / "a b.bin").write_bytes(bytes(1000))
    gltf = tmp_path / "x.gltf"
    gltf.write_text('{"asset": {"version": "2.0"}, "buffers": [{"uri": "a%20b.bin"}, {"uri": "missing.bin"}, '
                    '{"uri": "data:application/octet-stream;base64,AAAA"}, {"uri": "https://example.org/c.bin"}], '
                    '"images": [{"uri": "a%20b.bin"}]}')
    assert rig_files.import_size(gltf) == gltf.stat().st_size + 1000
    gltf.write_text("[1, 2]")
    assert rig_files.import_size(gltf) == 6
