"""A library's ``.npz`` file: written atomically, read with ``allow_pickle=False`` and every
member's header checked against the format's bounds before its data is read.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ...common.errors import LibraryError
from ...common.files import parse_json
from ...motion.skeleton import JOINTS, N_JOINTS
from .data import (
    BUNDLED_LIBRARY,
    FORMAT,
    FPS,
    MAX_FRAMES,
    MAX_MANIFEST_BYTES,
    READ_VERSIONS,
    SPEECH_DIMS,
    MotionLibrary,
)


def _write_npy(fh, array: np.ndarray) -> None:
    np.lib.format.write_array(fh, np.ascontiguousarray(array), allow_pickle=False)


def _npy_bytes(array: np.ndarray) -> bytes:
    """One array as the bytes of a ``.npy`` file."""
    import io

    buf = io.BytesIO()
    _write_npy(buf, array)
    return buf.getvalue()


def save(library: MotionLibrary, path) -> Path:
    """Write ``library`` to ``path`` (``.npz``): plain arrays ``positions`` float32,
    ``clip_starts`` int64, ``joint_mask`` bool, ``bone_lengths`` float32 and ``manifest``
    (UTF-8 JSON as uint8). Atomic: a failed write leaves an existing file as it was.
    OutputError for a path that cannot be written."""
    from ...common.errors import OutputError
    from ...common.files import atomic_path, check_output_path

    path = check_output_path(path, what="library", suffixes=(".npz",))
    manifest = json.dumps(library.manifest, ensure_ascii=False, indent=1).encode("utf-8")
    members = {"manifest": np.frombuffer(manifest, dtype=np.uint8),
               "positions": library.positions, "clip_starts": library.clip_starts,
               "joint_mask": library.joint_mask, "bone_lengths": library.bone_lengths}
    if library.speech is not None:
        members["speech"] = library.speech
    try:
        with atomic_path(path) as tmp:
            # Stored, not deflated: the positions barely compress and loading stays a plain read.
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
                for name, array in members.items():
                    # A fixed time stamp: the same library gives the same bytes.
                    info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                    # Streamed into the archive: no second copy of the positions in memory.
                    with zf.open(info, "w", force_zip64=array.nbytes > 2**31 - 2**24) as fh:
                        _write_npy(fh, array)
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err.strerror or err}") from None
    return path


def _member_header(zf: zipfile.ZipFile, name: str, where: str):
    """(shape, dtype) of ``name.npy`` from its header alone, without reading the data."""
    try:
        info = zf.getinfo(f"{name}.npy")
    except KeyError:
        raise LibraryError(f"{where}: not a motion library (no {name!r} array)") from None
    with zf.open(info) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
        else:
            raise LibraryError(f"{where}: array {name!r} has an unknown .npy version {version}")
        header_size = fh.tell()
    if fortran or dtype.hasobject:
        raise LibraryError(f"{where}: array {name!r} is not a plain C-ordered array")
    expected = header_size + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if info.file_size != expected:
        raise LibraryError(f"{where}: array {name!r} is truncated or padded "
                           f"({info.file_size} bytes for {shape} {dtype})")
    return tuple(shape), dtype


def _read_member(zf: zipfile.ZipFile, name: str) -> np.ndarray:
    with zf.open(f"{name}.npy") as fh:
        return np.lib.format.read_array(fh, allow_pickle=False)


def load(path=None) -> MotionLibrary:
    """Read a library written by :func:`save`; None = the bundled library.

    Never unpickles. Checks the format name and version, the joint set, and every array's
    shape and dtype against the manifest before reading it (a file cannot make the loader
    allocate more than its manifest's frame count, itself at most MAX_FRAMES). LibraryError
    naming the file for anything missing, corrupt, truncated or mismatched.
    """
    path = BUNDLED_LIBRARY if path is None else Path(path)
    where = str(path)
    if path.is_dir():
        raise LibraryError(f"{where} is a folder, not a library file (.npz)")
    if not path.exists():
        raise LibraryError(f"{where}: no such library file")
    try:
        with zipfile.ZipFile(path) as zf:
            return _load_zip(zf, where)
    except LibraryError:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError) as err:
        raise LibraryError(f"{where}: not a readable motion library (corrupt or truncated .npz: "
                           f"{err})") from None


def _load_zip(zf: zipfile.ZipFile, where: str) -> MotionLibrary:
    shape, dtype = _member_header(zf, "manifest", where)
    if dtype != np.uint8 or len(shape) != 1 or shape[0] > MAX_MANIFEST_BYTES:
        raise LibraryError(f"{where}: the manifest must be at most {MAX_MANIFEST_BYTES} bytes of "
                           f"uint8 JSON, got {shape} {dtype}")
    try:
        manifest = parse_json(_read_member(zf, "manifest").tobytes().decode("utf-8"), f"{where}: the manifest",
                              LibraryError)
    except UnicodeDecodeError as err:
        raise LibraryError(f"{where}: the manifest is not valid JSON ({err})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        found = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise LibraryError(f"{where}: not a motion library (format {found!r}, expected {FORMAT!r})")
    version = manifest.get("format_version")
    if version not in READ_VERSIONS:
        raise LibraryError(f"{where}: library format version {version!r}; this version of the "
                           f"add-on reads versions {', '.join(map(str, READ_VERSIONS))} (rebuild the library)")
    if manifest.get("joints") != list(JOINTS):
        joints = manifest.get("joints")
        count = len(joints) if isinstance(joints, list) else "?"
        raise LibraryError(f"{where}: built for another joint set ({count} joints); this model "
                           f"uses the {N_JOINTS} Trinity upper-body joints (rebuild the library)")
    if manifest.get("fps") != FPS:
        raise LibraryError(f"{where}: library at {manifest.get('fps')!r} fps, expected {FPS:g}")
    frames, clips, sources = manifest.get("frames"), manifest.get("clips"), manifest.get("sources")
    if not (isinstance(frames, int) and 0 < frames <= MAX_FRAMES and isinstance(clips, int)
            and 0 < clips <= frames and isinstance(sources, list) and len(sources) == clips):
        raise LibraryError(f"{where}: the manifest's frame/clip counts are missing or out of range "
                           f"(frames {frames!r}, clips {clips!r}, at most {MAX_FRAMES} frames)")
    expected = {"positions": ((frames, N_JOINTS, 3), np.float32),
                "clip_starts": ((clips + 1,), np.int64),
                "joint_mask": ((N_JOINTS,), np.bool_),
                "bone_lengths": ((N_JOINTS,), np.float32)}
    for name, (shape, dtype) in expected.items():
        got_shape, got_dtype = _member_header(zf, name, where)
        if got_shape != shape or got_dtype != np.dtype(dtype).newbyteorder("="):
            raise LibraryError(f"{where}: array {name!r} is {got_shape} {got_dtype}, the manifest "
                               f"says {shape} {np.dtype(dtype)}")
    if version >= 2 and "speech" in manifest:
        got_shape, got_dtype = _member_header(zf, "speech", where)
        if got_shape != (frames, SPEECH_DIMS) or got_dtype != np.dtype(np.float32).newbyteorder("="):
            raise LibraryError(f"{where}: array 'speech' is {got_shape} {got_dtype}, the manifest "
                               f"says ({frames}, {SPEECH_DIMS}) float32")
        expected["speech"] = ((frames, SPEECH_DIMS), np.float32)
    arrays = {name: _read_member(zf, name) for name in expected}
    try:
        library = MotionLibrary(arrays["positions"], arrays["clip_starts"], arrays["joint_mask"],
                                manifest, arrays["bone_lengths"], arrays.get("speech"))
    except LibraryError as err:
        raise LibraryError(f"{where}: {err}") from None
    lengths = np.diff(library.clip_starts)
    for c, source in enumerate(sources):
        if not isinstance(source, dict) or source.get("frames") != int(lengths[c]):
            raise LibraryError(f"{where}: manifest entry {c} does not match clip {c} "
                               f"({int(lengths[c])} frames)")
    return library
