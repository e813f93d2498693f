"""Writing outputs without damaging what was there.

Every output the project writes (``.npy``, ``.bvh``, ``.blend``, ``.mp4``, study files,
tables, libraries) goes through :func:`atomic_path`: the writer fills a temporary file in the
destination's own folder (same file system, so the final rename is atomic), and only a
complete file is moved onto the destination with :func:`os.replace`. A failed or interrupted
write (an exception, Ctrl-C, a full disk, a file-size limit) removes the temporary file and
leaves whatever was at the destination byte for byte as it was.

:func:`write_bytes`, :func:`write_text` and :func:`write_npy` (exactly the given path: numpy
would append ``.npy``) are the common cases; :func:`writing` wraps :func:`atomic_path` for
any other writer and turns its OSError (disk full, a file-size limit) into one OutputError.

:func:`check_output_path` validates a destination before any work starts (folder exists and
is writable, the path is not a folder, it is none of the inputs, its suffix is one the writer
produces), so that a run that would fail at its end fails at its start instead. Writability is
proved by creating (and removing) a file in the folder: ``os.access`` says yes to root even in
``/proc`` or on a read-only mount.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import tempfile
import tomllib
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

from . import limits
from .errors import OutputError


def _temporary_name(path: Path) -> Path:
    # Hidden, unique per process and call, and with the destination's suffix so that writers
    # which pick the format from the name (numpy, Blender's movie writer) still do.
    return path.with_name(f".{path.stem}.{os.getpid()}.{secrets.token_hex(4)}.tmp{path.suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on a normal exit move it onto ``path``.

    On any exception (KeyboardInterrupt included) the temporary file is removed and the
    exception propagates; ``path`` is untouched. The writer must create the temporary file
    itself (it does not exist when yielded).
    """
    path = Path(path)
    tmp = _temporary_name(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # an output folder is made by its first file
    try:
        yield tmp
        if not tmp.exists():
            raise OutputError(f"{path}: nothing was written")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`); returns the path."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            tmp.write_bytes(data)
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err.strerror or err}") from None
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return write_bytes(path, text.encode("utf-8"))


def write_npy(path: str | os.PathLike, array) -> Path:
    """Write one array as ``.npy`` to exactly ``path``, atomically; returns the path.

    Through an open file: given a name, ``np.save`` appends ``.npy`` to one that lacks it
    (``out.txt`` became ``out.txt.npy``). No pickles (``allow_pickle=False``).
    """
    import numpy as np  # here, so that this module stays standard-library at import

    path = Path(path)
    try:
        with atomic_path(path) as tmp, open(tmp, "xb") as fh:
            np.save(fh, np.asarray(array), allow_pickle=False)
    except OSError as err:
        # numpy reports a short write without an errno ("N requested and M written")
        reason = err.strerror or f"the write stopped short, disk full or a file-size limit ({err})"
        raise OutputError(f"cannot write {path}: {reason}") from None
    return path


@contextmanager
def writing(path: str | os.PathLike) -> Iterator[Path]:
    """:func:`atomic_path` for writers that raise OSError: yields the temporary path and
    turns a failed write (disk full, file-size limit, a folder that vanished) into one
    OutputError naming ``path``."""
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            yield tmp
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err.strerror or err}") from None


class Claim:
    """An exclusive claim on a piece of work between processes, on one machine or several
    sharing a folder (NFS, Lustre, GPFS take ``flock``): ``claim = Claim.take(path)`` gives
    a held claim or None when another process holds it. The kernel releases it when the
    last process holding its file descriptor ends, however it ends (SIGKILL, a node that
    reboots releases its NFS locks on recovery), so a claim is never stale. A child process
    started with ``pass_fds=[claim.fd]`` holds it too, until it ends. :meth:`release` removes
    the file and lets go. Where ``fcntl`` is missing (Windows) every claim is granted."""

    def __init__(self, path: Path, fd: int | None):
        self.path, self.fd = path, fd

    @classmethod
    def take(cls, path: str | os.PathLike) -> "Claim | None":
        path = Path(path)
        try:
            import fcntl
        except ImportError:
            return cls(path, None)
        path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return None
            # The holder before us may have removed the file (release) after we opened it:
            # then our lock is on a file nobody else will open; take the one at the path.
            try:
                if os.stat(path).st_ino == os.fstat(fd).st_ino:
                    return cls(path, fd)
            except FileNotFoundError:
                pass
            os.close(fd)

    def release(self) -> None:
        if self.fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)  # still held: nobody takes the removed file's lock
        finally:
            os.close(self.fd)
            self.fd = None


def _probe(folder: Path, what: str, shown: Path) -> None:
    # os.access says yes to root everywhere, even in /proc or on a read-only mount: only
    # creating a file proves that the outputs can be written.
    try:
        fd, name = tempfile.mkstemp(dir=folder, prefix=".ddcccae-probe-")
    except OSError as err:
        raise OutputError(f"{what} {shown}: cannot write in {folder} ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(name)


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists: where a missing output folder would be made."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve() or (a.exists() and b.exists() and os.path.samefile(a, b))
    except OSError:
        return False


def check_output_path(path: str | os.PathLike, *, what: str = "output",
                      suffixes: Iterable[str] | None = None,
                      inputs: Iterable[str | os.PathLike | None] = (),
                      create_parent: bool = False) -> Path:
    """Check a destination before anything is computed or written; return it as a Path.

    what: how the message names it (``--out``, ``-o`` ...). suffixes: the allowed suffixes
    (lower case, with the dot), None for any. inputs: paths the run reads, which the output
    must not be. create_parent: a missing parent folder is fine (its nearest existing ancestor
    is checked instead); the write makes it (:func:`atomic_path`), so a run refused later
    leaves no empty folder.
    Raises OutputError with one line naming the path and the reason.
    """
    if path is None or str(path) == "":
        raise OutputError(f"{what}: no path given")
    path = Path(path)
    if suffixes is not None:
        allowed = tuple(suffixes)
        if path.suffix.lower() not in allowed:
            raise OutputError(f"{what} {path}: the file name must end in {' or '.join(allowed)}")
    if path.is_dir():
        raise OutputError(f"{what} {path} is a directory")
    if path.exists() and not path.is_file():
        raise OutputError(f"{what} {path} is not a regular file")
    for other in inputs:
        if other is not None and _same_file(path, Path(other)):
            raise OutputError(f"{what} {path} is also an input; choose another output path")
    parent = path.parent
    if not parent.exists():
        if not create_parent:
            raise OutputError(f"{what} {path}: the folder {parent} does not exist")
        parent = _nearest_existing(parent)
    if not parent.is_dir():
        raise OutputError(f"{what} {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {path}: the folder {parent} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{what} {path} exists and is not writable")
    _probe(parent, what, path)
    return path


def check_output_dir(path: str | os.PathLike, *, what: str = "--out") -> Path:
    """Check an output folder before any work; return it as a Path. A missing folder is not
    made here: the first file written into it makes it (:func:`atomic_path`), so a run refused
    after this check leaves no empty folder behind. Its nearest existing ancestor must be a
    writable folder (tested by creating a file there)."""
    if path is None or str(path) == "":
        raise OutputError(f"{what}: no folder given")
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{what} {path} is a file, not a folder")
    folder = _nearest_existing(path)
    if not folder.is_dir():
        raise OutputError(f"{what} {path}: cannot create the folder ({folder} is not a folder)")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {path}: " + ("the folder is not writable" if folder == path
                                                  else f"cannot create the folder ({folder} is not writable)"))
    _probe(folder, what, path)
    return path


def _read_text(path: Path, what: str, error: type[Exception], kind: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{path} is a folder, not a {what} ({kind})") from None
    except OSError as err:
        raise error(f"{path}: cannot read the {what} ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise error(f"{path}: not a UTF-8 text file ({err})") from None


def read_toml(path: str | os.PathLike, what: str, error: type[Exception]) -> dict:
    """A TOML file's data (a plan, a training preset); every problem raises one ``error``
    (a :class:`GestureError` subclass) naming the file and ``what`` it should be."""
    path = Path(path)
    try:
        return tomllib.loads(_read_text(path, what, error, "TOML"))
    except tomllib.TOMLDecodeError as err:
        raise error(f"{path}: not valid TOML ({err})") from None


class _JSONBound(ValueError):
    """A number or nesting past :mod:`limits`' JSON bounds (raised inside the parser)."""


def _json_int(text: str) -> int:
    digits = text.lstrip("-")
    if len(digits) > 16 or abs(int(text)) > limits.JSON_MAX_INT:  # before int() meets 4,300 digits
        shown = text if len(text) <= 24 else f"{text[:12]}…({len(digits)} digits)"
        raise _JSONBound(f"the integer {shown} is out of range (at most ±2^53 = {limits.JSON_MAX_INT})")
    return int(text)


def _json_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        shown = text if len(text) <= 24 else f"{text[:12]}…({len(text)} characters)"
        raise _JSONBound(f"the number {shown} is out of range (it overflows a 64-bit float)")
    return value


def _json_constant(text: str):
    raise _JSONBound(f"{text} is not a JSON number (NaN and Infinity are not allowed)")


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"', re.S)


def _json_depth(text: str) -> int:
    """The deepest nesting of ``[`` / ``{`` in JSON ``text``, strings left out (no recursion)."""
    import numpy as np  # here, so that this module stays standard-library at import

    brackets = re.sub(r"[^\[\]{}]", "", _JSON_STRING.sub("", text)).encode("ascii")
    if not brackets:
        return 0
    steps = np.frombuffer(brackets, np.uint8)
    return int(np.cumsum(np.where((steps == ord("[")) | (steps == ord("{")), 1, -1)).max())


def parse_json(text: str, source, error: type[Exception]):
    """JSON ``text``'s data, from ``source`` (a path or a name for messages), within the bounds
    of :mod:`limits` (size, depth, integers of 16 digits and ±2^53, finite floats): every
    problem raises one ``error`` (a :class:`GestureError` subclass) naming the source, before
    Python's parser recurses past its limit or a huge integer becomes an int or a float."""
    if len(text) > limits.JSON_MAX_BYTES:
        raise error(f"{source}: {len(text)} characters of JSON is more than the "
                    f"{limits.JSON_MAX_BYTES // 2**20} MiB this program reads (docs/limits.md)")
    depth = _json_depth(text)
    if depth > limits.JSON_MAX_DEPTH:
        raise error(f"{source}: JSON nested {depth} deep, more than the {limits.JSON_MAX_DEPTH} this program "
                    "reads (docs/limits.md)")
    try:
        return json.loads(text, parse_int=_json_int, parse_float=_json_float, parse_constant=_json_constant)
    except _JSONBound as err:
        raise error(f"{source}: {err} (docs/limits.md)") from None
    except json.JSONDecodeError as err:
        raise error(f"{source}: not valid JSON (line {err.lineno} column {err.colno}: {err.msg})") from None
    except RecursionError:  # unbalanced brackets the depth count cannot see (inside a broken string)
        raise error(f"{source}: JSON nested too deep") from None


def read_json(path: str | os.PathLike, what: str, error: type[Exception]):
    """A JSON file's data (a job list, a key, results, HEMVIP sessions): like :func:`read_toml`,
    within :func:`parse_json`'s bounds (a file over the size bound is not read)."""
    path = Path(path)
    try:
        size = path.stat().st_size if path.is_file() else 0
    except OSError:
        size = 0  # _read_text says why
    if size > limits.JSON_MAX_BYTES:
        raise error(f"{path}: {size} bytes is more than the {limits.JSON_MAX_BYTES // 2**20} MiB of JSON this "
                    f"program reads (docs/limits.md)")
    return parse_json(_read_text(path, what, error, "JSON"), path, error)
