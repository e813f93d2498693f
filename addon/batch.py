# SPDX-License-Identifier: GPL-3.0-or-later
"""The batch command line, as users run it (``--help`` lists the commands; the code is in
addon/headless/)::

    blender -b [scene.blend] -P addon/batch.py -- generate --audio speech.wav --rig RIG --out out.blend
    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR

A script run with ``-P`` or ``python`` is not inside a package, and the add-on's modules use
relative imports: so this loads the repository as the extension package first.
"""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = "ddcccae_gestures"


def load_extension():
    """The repository as the extension package (relative imports need a package)."""
    if PACKAGE in sys.modules:
        return sys.modules[PACKAGE]
    spec = importlib.util.spec_from_file_location(PACKAGE, ROOT / "__init__.py",
                                                  submodule_search_locations=[str(ROOT)])
    module = importlib.util.module_from_spec(spec)
    sys.modules[PACKAGE] = module
    spec.loader.exec_module(module)
    return module


if __name__ == "__main__":
    load_extension()
    from ddcccae_gestures.addon.headless.main import run  # the package loaded above

    run()
