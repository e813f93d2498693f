"""Small hostile rig and scene files that pass rig_files' structure checks (a valid header,
a valid top-level record chain, JSON with an ``asset``) but whose inner fields claim huge
sizes or lie about where they end: what Blender's importers trust."""

import base64
import json
import struct

FBX_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"


def fbx_record(name: bytes, props: bytes = b"", n_props: int = 0, children=None, *, at: int,
               end: int | None = None, props_len: int | None = None) -> bytes:
    """One FBX 7.4 node record (32-bit fields) starting at byte ``at`` of the file;
    ``children`` are functions of their start offset giving their bytes. ``end`` and
    ``props_len`` override the true values (the lies)."""
    head = 13 + len(name)
    body = props
    if children is not None:
        pos = at + head + len(props)
        for child in children:
            data = child(pos)
            body += data
            pos += len(data)
        body += b"\0" * 13  # the nested block's sentinel
    true_end = at + head + len(body)
    return struct.pack("<IIIB", true_end if end is None else end, n_props,
                       len(props) if props_len is None else props_len, len(name)) + name + body


def fbx_file(*top) -> bytes:
    """An FBX 7400 file of top-level records (functions of their offset) and the null record."""
    data = FBX_MAGIC + struct.pack("<I", 7400)
    for record in top:
        data += record(len(data))
    return data + b"\0" * 13


def fbx_huge_property_count() -> bytes:
    """A model record inside Objects that says it has 2**30 properties (the importer makes a
    list of that many first: 8 GB)."""
    return fbx_file(lambda at: fbx_record(b"Objects", children=[
        lambda a: fbx_record(b"Model", struct.pack("<cI", b"I", 1), n_props=2 ** 30, at=a)], at=at))


def fbx_huge_array() -> bytes:
    """A vertex array that says it holds 2**31 - 1 doubles, 4 GB of them compressed."""
    array = b"d" + struct.pack("<III", 2 ** 31 - 1, 1, 2 ** 32 - 1) + b"x\x9c" + bytes(64)
    return fbx_file(lambda at: fbx_record(b"Objects", children=[
        lambda a: fbx_record(b"Geometry", children=[
            lambda b: fbx_record(b"Vertices", array, n_props=1, at=b)], at=a)], at=at))


def fbx_nested_past_the_end() -> bytes:
    """A nested record whose end lies 1 GB past the end of the file (a cut file whose
    top level was mended): "failed to read complete nested block"."""
    return fbx_file(lambda at: fbx_record(b"Documents", children=[
        lambda a: fbx_record(b"Document", struct.pack("<cI", b"I", 1), n_props=1, children=[],
                             at=a, end=a + 2 ** 30)], at=at))


def fbx_cut_and_mended(real: bytes, fraction: float = 0.6) -> bytes:
    """A real binary FBX (7.5, 64-bit fields) cut at ``fraction`` of its length, with the
    top-level record it was cut in made to end at the cut and the null record after it: the
    top level is whole, what is nested in the last record is cut off."""
    assert real.startswith(FBX_MAGIC) and struct.unpack("<I", real[23:27])[0] >= 7500
    cut = int(len(real) * fraction)
    offset = 27
    while True:
        end = struct.unpack("<Q", real[offset:offset + 8])[0]
        if end > cut:
            break
        offset = end
    data = bytearray(real[:cut])
    data[offset:offset + 8] = struct.pack("<Q", cut)
    return bytes(data) + b"\0" * 25


def gltf_huge_accessor() -> bytes:
    """A glTF triangle whose positions are an accessor of 500 million vertices without a
    buffer view (all zeros, which the importer allocates: 6 GB, then copies)."""
    return json.dumps({
        "asset": {"version": "2.0"},
        "scenes": [{"nodes": [0]}], "scene": 0,
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "accessors": [{"componentType": 5126, "count": 500_000_000, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 1]}],
    }).encode()


def gltf_huge_buffer() -> bytes:
    """A glTF whose buffer says it is 1 TB long, and a buffer view and accessor to match,
    with 12 bytes of data."""
    data = "data:application/octet-stream;base64," + base64.b64encode(bytes(12)).decode()
    return json.dumps({
        "asset": {"version": "2.0"},
        "scenes": [{"nodes": [0]}], "scene": 0,
        "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}}]}],
        "buffers": [{"byteLength": 10 ** 12, "uri": data}],
        "bufferViews": [{"buffer": 0, "byteLength": 10 ** 12}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 80_000_000_000, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 1]}],
    }).encode()


def blend_block_claims_huge(real: bytes) -> bytes:
    """A real .blend (uncompressed; the 4.x header ``BLENDER-v4xx`` or 5.0's
    ``BLENDER17-01v05xx``) whose 20th data block says it is 1 TB long (2 GB in 4.x, whose
    lengths are 32-bit)."""
    assert real.startswith(b"BLENDER")
    new = real[7:9] == b"17"
    offset, fmt, head = (17, "<4siQqq", 32) if new else (12, "<4siQii", 24)
    seen = 0
    data = bytearray(real)
    while offset + head <= len(real):
        if new:
            code, sdna, old, length, nr = struct.unpack(fmt, real[offset:offset + head])
        else:
            code, length, old, sdna, nr = struct.unpack(fmt, real[offset:offset + head])
        if code == b"DATA":
            seen += 1
            if seen == 20:
                if new:
                    data[offset + 16:offset + 24] = struct.pack("<q", 2 ** 40)
                else:
                    data[offset + 4:offset + 8] = struct.pack("<i", 2 ** 31 - 1)
                return bytes(data)
        offset += head + length
    raise ValueError("fewer than 20 data blocks")
