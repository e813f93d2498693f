# SPDX-License-Identifier: GPL-3.0-or-later
"""What the extension needs beyond Blender itself, checked when it is enabled; and the
Gestures tab that says what is missing instead of a Python traceback.

Blender's own builds bring numpy; Debian's and Ubuntu's Blender use the system Python and do
not (``python3-numpy``). Blender's modules only here (no numpy): this runs before anything
that needs it is imported.
"""

import importlib
import re

import bpy

from .sidebar import sidebar_panels, wrapped_label

#: (module, oldest version, what to install on Debian/Ubuntu). numpy 1.20: the oldest with
#: ``numpy.lib.stride_tricks.sliding_window_view`` (the resampler); the tests run on the
#: numpy of the bpy wheels (1.26).
REQUIREMENTS = (("numpy", (1, 20), "python3-numpy"),)


def missing_requirements() -> list[str]:
    """One line per requirement that is missing or too old (empty: all there)."""
    out = []
    for name, oldest, package in REQUIREMENTS:
        want = ".".join(map(str, oldest))
        try:
            module = importlib.import_module(name)
        except ImportError:
            out.append(f"{name} is missing: install {name} {want} or newer for Blender's Python "
                       f"(Debian/Ubuntu: sudo apt install {package})")
            continue
        version = tuple(int(p) for p in re.findall(r"\d+", getattr(module, "__version__", "0"))[:2])
        if version < oldest:
            out.append(f"{name} {module.__version__} is older than {want}: update it for Blender's Python")
    return out


#: What :func:`register` found missing (the panel draws it).
MISSING: list[str] = []


def _draw(layout, context) -> None:
    layout.label(text="Cannot run here:", icon='ERROR')
    for line in MISSING:
        for part in line.split(": ", 1):
            wrapped_label(layout, context, part)


DDCCCAE_PT_requirements_view3d, DDCCCAE_PT_requirements_sequencer = CLASSES = sidebar_panels("requirements", "Gestures", _draw,
                         ("What D-DCCCAE Gestures needs and this Blender lacks",) * 2)


def register(missing: list[str]) -> None:
    """Show ``missing`` in the Gestures tab and once on the console (no traceback)."""
    MISSING[:] = missing
    for line in missing:
        print(f"D-DCCCAE Gestures: {line}")
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    MISSING.clear()
