"""Checks of rig and scene files before Blender's importers see them (standard library only).

Blender's FBX importer trusts the length fields of a binary FBX: a 3 kB file of the FBX magic
and random bytes made it allocate 8 GB. These checks read only the structure a file's
format promises and refuse what breaks it, with one :class:`RigFileError` naming the file:

* **FBX** (binary): the 23-byte magic ``Kaydara FBX Binary  \\x00\\x1a\\x00``, a version
  from 7000 to 7700, then the chain of top-level node records: each record's end offset
  must lie past its own header and inside the file, its property list inside the record,
  and the chain must end in the null record. ASCII FBX (``; FBX`` ...) is refused: Blender's
  importer reads binary FBX only.
* **glTF**: a ``.gltf`` file must be UTF-8 JSON holding an ``asset`` object with a ``version``;
  a ``.glb`` must have the magic ``glTF``, version 2, a total length equal to the file's, and
  chunks (the first JSON) that fit inside it.
* **.blend**: the magic ``BLENDER`` (or a gzip or zstd compressed file, which Blender opens).

``docs/limits.md`` lists the bounds.
"""

from __future__ import annotations

import struct
from pathlib import Path
from urllib.parse import unquote

from ..common.errors import GestureError
from ..common.files import parse_json

FBX_MAGIC = b"Kaydara FBX Binary  \x00\x1a\x00"
FBX_VERSIONS = (7000, 7700)
#: Top-level records read at most (a real file has a dozen: header, objects, connections ...)
MAX_TOP_RECORDS = 100_000
#: The largest JSON part of a glTF read to check it (the geometry lives in binary buffers).
MAX_GLTF_JSON = 256 * 1024 * 1024


class RigFileError(GestureError):
    """A rig or scene file whose structure is broken; the message names the file."""


def check_fbx(path) -> int:
    """Check a binary FBX's header and its top-level record chain; return its version."""
    path = Path(path)
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(27)
        if head.lstrip().startswith(b";") or head.lstrip().startswith(b"FBXHeaderExtension"):
            raise RigFileError(f"{path}: an ASCII FBX; Blender imports binary FBX only "
                               "(export it again as binary FBX)")
        if len(head) < 27 or not head.startswith(FBX_MAGIC):
            raise RigFileError(f"{path}: not an FBX file (no 'Kaydara FBX Binary' header)")
        version = struct.unpack("<I", head[23:27])[0]
        if not FBX_VERSIONS[0] <= version <= FBX_VERSIONS[1]:
            raise RigFileError(f"{path}: FBX version {version} is not one Blender reads "
                               f"({FBX_VERSIONS[0]}-{FBX_VERSIONS[1]})")
        wide = version >= 7500  # 64-bit offsets from 7.5 on
        fmt, header = ("<QQQB", 25) if wide else ("<IIIB", 13)
        offset = 27
        for _ in range(MAX_TOP_RECORDS):
            fh.seek(offset)
            raw = fh.read(header)
            if len(raw) < header:
                raise RigFileError(f"{path}: cut off at byte {offset} (a node record's header is incomplete)")
            end, n_props, props_len, name_len = struct.unpack(fmt, raw)
            if end == 0 and n_props == 0 and props_len == 0 and name_len == 0:
                return version  # the null record ends the top level
            first = offset + header + name_len
            if not first <= end <= size:
                raise RigFileError(f"{path}: broken at byte {offset}: a node record ends at byte {end}, "
                                   f"outside the file ({size} bytes)" if end > size else
                                   f"{path}: broken at byte {offset}: a node record ends before its own header")
            if first + props_len > end:
                raise RigFileError(f"{path}: broken at byte {offset}: a property list of {props_len} bytes "
                                   "does not fit in its record")
            offset = end
        raise RigFileError(f"{path}: more than {MAX_TOP_RECORDS} top-level FBX records: not a rig file")


def check_gltf(path) -> None:
    """Check a ``.gltf`` (JSON) or ``.glb`` (binary container) file's structure."""
    path = Path(path)
    size = path.stat().st_size
    if path.suffix.lower() == ".glb":
        with path.open("rb") as fh:
            head = fh.read(20)
            if len(head) < 20 or head[:4] != b"glTF":
                raise RigFileError(f"{path}: not a GLB file (no 'glTF' header)")
            version, length, chunk_len, chunk_type = struct.unpack("<IIII", head[4:20])
            if version != 2:
                raise RigFileError(f"{path}: GLB version {version}; Blender reads glTF 2")
            if length != size:
                raise RigFileError(f"{path}: its header says {length} bytes, the file has {size} (cut off or padded)")
            if chunk_type != 0x4E4F534A or 20 + chunk_len > size or chunk_len > MAX_GLTF_JSON:
                raise RigFileError(f"{path}: broken GLB (its first chunk is not JSON that fits in the file)")
            text = fh.read(chunk_len)
    else:
        if size > MAX_GLTF_JSON:
            raise RigFileError(f"{path}: {size} bytes of glTF JSON, more than {MAX_GLTF_JSON}")
        text = path.read_bytes()
    try:
        data = parse_json(text.decode("utf-8"), path, RigFileError)
    except UnicodeDecodeError:
        raise RigFileError(f"{path}: not glTF (its JSON is not UTF-8)") from None
    asset = data.get("asset") if isinstance(data, dict) else None
    if not isinstance(asset, dict) or "version" not in asset:
        raise RigFileError(f"{path}: not glTF (no 'asset' with a 'version')")


def check_blend(path) -> None:
    """Check that a file is a .blend Blender can open (plain, gzip or zstd compressed)."""
    path = Path(path)
    with path.open("rb") as fh:
        head = fh.read(7)
    if not (head.startswith(b"BLENDER") or head[:2] == b"\x1f\x8b" or head[:4] == b"\x28\xb5\x2f\xfd"):
        raise RigFileError(f"{path}: not a .blend file (no 'BLENDER' header)")


def check_rig_file(path) -> None:
    """The check for a rig file by its suffix: .fbx, .gltf/.glb (a .bvh is read by the
    project's own reader, which checks itself)."""
    ext = Path(path).suffix.lower()
    if ext == ".fbx":
        check_fbx(path)
    elif ext in (".gltf", ".glb"):
        check_gltf(path)


def import_size(path) -> int:
    """The bytes Blender's importer reads for a rig or scene file: the file, and for a
    ``.gltf`` the files its buffers and images name beside it (what a memory bound for the
    import scales with)."""
    path = Path(path)
    size = path.stat().st_size
    if path.suffix.lower() != ".gltf" or size > MAX_GLTF_JSON:
        return size
    try:
        data = parse_json(path.read_bytes().decode("utf-8"), path, RigFileError)
    except (UnicodeDecodeError, RigFileError, OSError):
        return size
    if not isinstance(data, dict):
        return size
    uris = {item.get("uri") for key in ("buffers", "images") if isinstance(data.get(key), list)
            for item in data[key] if isinstance(item, dict)}
    for uri in uris:
        if isinstance(uri, str) and uri and not uri.startswith("data:") and ":" not in uri.split("/")[0]:
            other = path.parent / unquote(uri)
            if other.is_file():
                size += other.stat().st_size
    return size
