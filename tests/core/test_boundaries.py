"""The architecture's boundary rules (DESIGN.md), checked on the source itself."""

import ast
import subprocess
import sys

from tests.support import ROOT

FORBIDDEN = {"bpy", "mathutils", "bmesh", "aud"}
CORE = ROOT / "ddcccae_core"

# Modules that run inside Blender: numpy and the standard library only at import time.
# (audio.py may import soundfile lazily inside the file reader, which Blender never calls.)
NUMPY_RUNTIME = ["errors", "skeleton", "bvh", "audio", "features", "runtime", "retarget",
                 "bonemap", "bvh_export", "stimuli", "rating_page", "video", "library", "files"]
BLENDER_SAFE_THIRD_PARTY = {"numpy"}


def _imports(path, top_level_only=False):
    """(module, line) of every import; top_level_only: those that run when the file is imported."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0], node.lineno


def test_core_never_imports_blender_modules():
    hits = [f"{p.relative_to(ROOT)}:{line} imports {mod}"
            for p in CORE.rglob("*.py") for mod, line in _imports(p) if mod in FORBIDDEN]
    assert hits == []


def test_runtime_modules_import_only_numpy_and_stdlib():
    stdlib = set(sys.stdlib_module_names)
    bad = []
    for name in NUMPY_RUNTIME:
        path = CORE / f"{name}.py"
        if not path.exists():
            continue
        for mod, line in _imports(path, top_level_only=True):
            if mod not in stdlib and mod not in BLENDER_SAFE_THIRD_PARTY and mod != "__future__":
                bad.append(f"{name}.py:{line} imports {mod}")
    assert bad == []


def test_importing_the_runtime_does_not_load_torch_or_scipy():
    mods = ", ".join(f"ddcccae_core.{m}" for m in NUMPY_RUNTIME if (CORE / f"{m}.py").exists())
    code = (f"import sys, importlib\n"
            f"for m in '{mods}'.split(', '): importlib.import_module(m)\n"
            f"print(sorted(k for k in ('torch', 'scipy', 'soundfile', 'sklearn') if k in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
