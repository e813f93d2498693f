"""What the bpy build under test can do: ``from tests.blender.build_options import AUDASPACE, needs_audio``."""

import bpy
import pytest

#: The PyPI 4.2 wheel is built without Audaspace: it cannot hold sound strips at all.
AUDASPACE = bool(getattr(bpy.app.build_options, "audaspace", False))
needs_audio = pytest.mark.skipif(
    not AUDASPACE, reason="this bpy build has no Audaspace (the PyPI 4.2 wheel): it cannot hold "
                          "sound strips at all; the 4.5 and 5.0 tiers run this test")
