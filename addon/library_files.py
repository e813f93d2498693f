# SPDX-License-Identifier: GPL-3.0-or-later
"""Where the user's motion libraries live, and how a library option becomes a library.

User libraries are ``.npz`` files (``ddcccae_core.matching.library``'s format) in the extension's user
folder, ``extension_path_user(<extension>, path="libraries")``, beside the user's bone-map
presets: they survive updating or removing the extension. The file's stem is the library's
name in the panel and on the command line.

A *library option* (``GenerateOptions.library``, ``batch.py --library``, the panel) is
``''`` (the bundled BEAT library), a path to an ``.npz`` (``//`` = next to the .blend), or
the name of a user library. :func:`resolve` turns it into a file and :func:`load_library`
into a :class:`ddcccae_core.matching.library.MotionLibrary`; both raise ``LibraryError`` naming what
was asked for and what exists.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import bpy

from ..ddcccae_core.matching import library
from ..ddcccae_core.common.errors import LibraryError
from . import extension

#: Sub-folder of the extension's user folder that holds the user's libraries.
USER_LIBRARY_DIR = "libraries"
SUFFIX = ".npz"
#: Library names become file names: letters, digits, space, '.', '_', '-'; at most 64.
_NAME = re.compile(r"[\w][\w .\-]{0,63}")


def user_library_dir(create: bool = False) -> Path:
    """The folder of the user's libraries (see the module docstring)."""
    return extension.user_folder(USER_LIBRARY_DIR, create=create)


@dataclass(frozen=True)
class LibraryEntry:
    """One user library file: ``name`` (the file stem) and its ``path``."""

    name: str
    path: Path


def user_libraries() -> list[LibraryEntry]:
    """The user's libraries, sorted by name (case-insensitive). Only ``*.npz`` files count;
    temporary files of a save in progress (hidden, ``.name.*.tmp.npz``) do not."""
    folder = user_library_dir()
    if not folder.is_dir():
        return []
    found = [LibraryEntry(p.stem, p) for p in folder.iterdir()
             if p.suffix.lower() == SUFFIX and p.is_file() and not p.name.startswith(".")]
    return sorted(found, key=lambda e: e.name.lower())


def check_name(name: str) -> str:
    """A valid library name (stripped), else LibraryError saying what is allowed."""
    text = name.strip() if isinstance(name, str) else ""
    if text.lower().endswith(SUFFIX):
        text = text[:-len(SUFFIX)]
    if not _NAME.fullmatch(text):
        raise LibraryError(f"library name {name!r}: use 1 to 64 letters, digits, spaces, '.', '_' "
                           "or '-', starting with a letter or digit")
    return text


def user_library_path(name: str) -> Path:
    """Where the user library ``name`` is (or would be) stored."""
    return user_library_dir() / f"{check_name(name)}{SUFFIX}"


def resolve(value: str) -> Path | None:
    """The library file a library option names (None: the bundled library).

    A path that exists wins; else the name of a user library (with or without ``.npz``).
    LibraryError when neither exists, listing the user's libraries."""
    if not isinstance(value, str):
        raise LibraryError(f"library must be a path or a library name, got {value!r}")
    if not value.strip():
        return None
    path = Path(bpy.path.abspath(value)).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        raise LibraryError(f"library {value!r} is a folder; give a library .npz file "
                           "(build one from BVH files in Gestures > Motion Library)")
    if os.sep not in value and "/" not in value:
        try:
            candidate = user_library_path(value)
        except LibraryError:
            candidate = None
        if candidate is not None and candidate.is_file():
            return candidate
    have = ", ".join(e.name for e in user_libraries()) or "none"
    raise LibraryError(f"no motion library {value!r}: not a file, nor one of your libraries "
                       f"(have: {have}; '' is the bundled library)")


_CACHE: dict = {}


def load_library(value: str) -> library.MotionLibrary:
    """The MotionLibrary a library option names (see :func:`resolve`), checked by
    ``library.load`` (never unpickles; LibraryError naming the file). The last one loaded is
    kept while its file is unchanged (size and modification time)."""
    path = resolve(value)
    target = path if path is not None else Path(library.BUNDLED_LIBRARY)
    try:
        st = target.stat()
        key = (str(target), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None
    if key is not None and key in _CACHE:
        return _CACHE[key]
    loaded = library.load(path)
    _CACHE.clear()
    if key is not None:
        _CACHE[key] = loaded
    return loaded


def library_label(value: str) -> str:
    """How messages name a library option: 'the bundled library', a user library's name,
    or the file name."""
    if not value:
        return "the bundled library"
    try:
        path = resolve(value)
    except LibraryError:
        return repr(value)
    if path is not None and path.parent == user_library_dir():
        return f"library '{path.stem}'"
    return f"library {path.name if path else value}"


def remove_user_library(name: str) -> Path:
    """Delete the user library ``name`` (only files in the user library folder); returns
    the removed path. LibraryError if there is no such library."""
    path = user_library_path(name)
    if not path.is_file():
        have = ", ".join(e.name for e in user_libraries()) or "none"
        raise LibraryError(f"no user library named {name!r} (have: {have})")
    try:
        path.unlink()
    except OSError as err:
        raise LibraryError(f"cannot remove {path}: {err.strerror or err}") from None
    _CACHE.clear()
    return path
