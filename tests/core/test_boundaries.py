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
                 "bonemap", "bvh_export", "stimuli", "rating_page", "video", "library", "files",
                 "limits", "matching", "vad", "scenes", "rig_files", "metrics", "slurm"]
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


def _package_imports(path):
    """Modules of ddcccae_core that ``path`` imports anywhere (lazy imports inside functions too)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:  # from .x import y
                yield node.module.split(".")[0]
            else:  # from . import x, y
                yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("ddcccae_core."):
            yield node.module.split(".")[1]
        elif isinstance(node, ast.Import):
            yield from (a.name.split(".")[1] for a in node.names if a.name.startswith("ddcccae_core."))


def import_cycles() -> list[list[str]]:
    """Every cycle of the package's import graph, as its strongly connected components."""
    modules = {p.stem for p in CORE.glob("*.py")}
    graph = {m: sorted({i for i in _package_imports(CORE / f"{m}.py") if i in modules} - {"__init__"})
             for m in modules}
    index, low, stack, on_stack, out = {}, {}, [], set(), []

    def visit(v):  # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1 or v in graph[v]:
                out.append(sorted(component))

    for m in sorted(modules):
        if m not in index:
            visit(m)
    return out


def test_no_module_of_the_core_is_part_of_an_import_cycle():
    # Lazy imports inside functions count too: the package reads top-down (e.g. stimuli uses
    # rating_page, which takes plain data and never imports stimuli back).
    assert import_cycles() == []


def test_the_cycle_check_finds_a_cycle(tmp_path, monkeypatch):
    (tmp_path / "a.py").write_text("from . import b\n")
    (tmp_path / "b.py").write_text("def f():\n    from .a import x\n")
    (tmp_path / "c.py").write_text("from .a import y\n")
    monkeypatch.setattr(sys.modules[__name__], "CORE", tmp_path)
    assert import_cycles() == [["a", "b"]]
