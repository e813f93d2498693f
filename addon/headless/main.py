# SPDX-License-Identifier: GPL-3.0-or-later
"""The batch command's sub-commands and its one exit path: every error is one ``error:``
line (exit 2 for a mistake in the input, 1 for work that failed), and what the run made is
removed at every exit (the exit statuses: addon/headless/options.py)."""

from __future__ import annotations

import os
import sys

from ...ddcccae_core.common.errors import GestureError
from .process import RUN, note_blender_tempdir, say, watch_signals


def commands() -> dict:
    """The sub-commands by name. Imported once the signals are watched (numpy and the study
    code take a while to import): Ctrl-C at any moment after the start is one line."""
    from .generate import cmd_generate
    from .import_check import cmd_check_import
    from .scene import cmd_scene
    from .stimuli import cmd_render_job, cmd_stimuli

    return {"generate": cmd_generate, "scene": cmd_scene, "stimuli": cmd_stimuli, "render-job": cmd_render_job,
            "check-import": cmd_check_import}


def _argv() -> list[str]:
    argv = sys.argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def _one_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status."""
    try:
        watch_signals()
        note_blender_tempdir()  # inside Blender's own binary: its folder exists already
        from .options import build_parser

        args = build_parser().parse_args(_argv() if argv is None else argv)
        return commands()[args.command](args)
    except KeyboardInterrupt:  # only before the watcher runs, or when main() is called in a thread
        say("interrupted", err=True)
        return 130
    except Exception as err:
        if os.environ.get("DDCCCAE_DEBUG"):
            raise
        say(f"error: {_one_line(err)}", err=True)
        return 2 if isinstance(err, GestureError) else 1  # a usage mistake (cli_parser.UsageError) is one too
    finally:
        RUN.cleanup()


def run() -> None:
    """:func:`main` on the command line, and leave with its status."""
    status = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if "bpy" in sys.modules:
        os._exit(status)  # also inside `blender -b -P`, where sys.exit would not end Blender
    sys.exit(status)
