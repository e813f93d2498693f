"""The project's one argparse subclass, for ``python -m ddcccae_core`` (``cli.py``) and
``addon/batch.py`` (``addon/headless/options.py``). Standard library only (it runs inside
Blender).

argparse's own ``error()`` prints the whole usage text and exits; here a usage mistake
raises :class:`UsageError` instead, and each program's ``main`` prints it as its one
``error:`` line (exit 2) in its own form: the command line as ``error: <command>: <message>
(see --help)``, batch.py as ``error: batch.py <command>: <message>``.
"""

from __future__ import annotations

import argparse

from .errors import GestureError
from .limits import NEGATIVE_NUMBER


class UsageError(GestureError):
    """A command line argparse refuses: the parser's ``prog`` (``batch.py generate``) and
    argparse's ``message``; ``str()`` is ``"<prog>: <message>"``."""

    def __init__(self, prog: str, message: str):
        super().__init__(f"{prog}: {message}")
        self.prog, self.message = prog, message


class Parser(argparse.ArgumentParser):
    """argparse with the project's contract: a usage mistake raises :class:`UsageError`
    (subparsers made by ``add_subparsers`` are Parsers too). A negative number is a value
    (``--amplitude -1e30`` is then refused by its range, not read as an option)."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._negative_number_matcher = NEGATIVE_NUMBER

    def error(self, message: str):
        raise UsageError(self.prog, message)
