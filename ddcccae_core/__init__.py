"""ddcccae_core: everything of D-DCCCAE Gestures that does not need Blender.

Audio, features, skeleton, BVH, metrics, datasets (numpy + standard library; soundfile only
for reading files from the command line), and the torch training code, which the add-on
never imports. This package never imports bpy, mathutils, bmesh or aud (a test keeps it so).
"""

from pathlib import Path

__version__ = "0.1.0"

#: The package folder, and the data and models that ship inside it (read-only at run time).
PACKAGE_DIR = Path(__file__).resolve().parent
DATA_DIR = PACKAGE_DIR / "data"
DEFAULT_MODEL_DIR = PACKAGE_DIR / "models" / "default"
