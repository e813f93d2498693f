"""The architecture's rules (docs/architecture.md), checked on the source itself.

Every module of ``ddcccae_core`` and ``addon`` is found by walking the folders, so a module
that moves or is added is checked without editing this file; a module a rule names that no
longer exists fails the rule instead of being skipped.
"""

import ast
import subprocess
import sys

import pytest

from tests.support import ROOT

FORBIDDEN = {"bpy", "mathutils", "bmesh", "aud"}
CORE = ROOT / "ddcccae_core"
ADDON = ROOT / "addon"
BLENDER_SAFE_THIRD_PARTY = {"numpy"}

#: What each package of the core may import (besides itself and ``common``): imports run one
#: way, from the top of this list to the bottom, never back up. ``research`` (torch) is
#: imported by ``cli`` only.
LAYERS = {
    "__init__": set(),  # the package itself: its version and data folders
    "common": set(),
    "speech": set(),
    "motion": set(),
    "model": {"speech", "motion"},
    "matching": {"speech", "motion", "model"},
    "study": {"speech", "motion", "model", "matching"},
    "scenes": {"motion"},
    "research": {"speech", "motion", "model", "matching", "study"},
    "cli": {"speech", "motion", "model", "matching", "study", "research", "scenes"},
    "__main__": {"cli"},
}
#: Modules that never run inside Blender (torch, the command line): everything else does.
NOT_IN_BLENDER = ("research", "cli", "__main__")


def module_name(path, root=CORE) -> str:
    """``speech.audio`` for ddcccae_core/speech/audio.py, ``matching`` for its __init__.py."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts) or "__init__"


def core_modules(root=CORE) -> dict[str, object]:
    return {module_name(p, root): p for p in sorted(root.rglob("*.py"))}


def _is_package(path) -> bool:
    return path.name == "__init__.py"


def _imports(path, top_level_only=False):
    """(top-level module name, line) of every absolute import; top_level_only: those that run
    when the file is imported."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    nodes = tree.body if top_level_only else ast.walk(tree)
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name.split(".")[0], node.lineno
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module.split(".")[0], node.lineno


def package_imports(path, modules: dict, root=CORE):
    """(imported core module, line) for every import of ``path`` inside the core, lazy ones
    inside functions too; relative imports are resolved against ``path``'s package."""
    here = module_name(path, root).split(".")
    package = here if _is_package(path) else here[:-1]
    if here == ["__init__"]:
        package = []
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = package[:len(package) - node.level + 1] if node.level > 1 else package
            if node.level - 1 > len(package):
                continue  # above the core (the add-on's package): not a core module
            target = base + (node.module.split(".") if node.module else [])
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("ddcccae_core"):
            target = node.module.split(".")[1:]
        else:
            continue
        for alias in node.names:
            sub = ".".join(target + [alias.name])
            name = sub if sub in modules else ".".join(target) or "__init__"
            yield name, node.lineno


def layer(module: str) -> str:
    return module.split(".")[0]


def test_core_never_imports_blender_modules():
    hits = [f"{p.relative_to(ROOT)}:{line} imports {mod}"
            for p in CORE.rglob("*.py") for mod, line in _imports(p) if mod in FORBIDDEN]
    assert hits == []


def blender_modules() -> list[str]:
    return [m for m in core_modules() if layer(m) not in NOT_IN_BLENDER]


def test_modules_that_run_inside_blender_import_only_numpy_and_stdlib():
    stdlib = set(sys.stdlib_module_names)
    modules = core_modules()
    bad = [f"{modules[m].relative_to(ROOT)}:{line} imports {mod}" for m in blender_modules()
           for mod, line in _imports(modules[m], top_level_only=True)
           if mod not in stdlib and mod not in BLENDER_SAFE_THIRD_PARTY and mod != "__future__"]
    assert bad == []


def test_importing_every_module_blender_runs_loads_no_torch_or_scipy():
    mods = " ".join("ddcccae_core" + ("" if m == "__init__" else f".{m}") for m in blender_modules())
    code = (f"import sys, importlib\n"
            f"for m in '{mods}'.split(): importlib.import_module(m)\n"
            f"print(sorted(k for k in ('torch', 'scipy', 'soundfile', 'sklearn') if k in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def layer_violations(root=CORE) -> list[str]:
    modules = core_modules(root)
    bad = []
    for name, path in modules.items():
        own = layer(name)
        allowed = LAYERS.get(own)
        if allowed is None:
            bad.append(f"{path.relative_to(root)}: package {own!r} has no place in LAYERS (docs/architecture.md)")
            continue
        for target, line in package_imports(path, modules, root):
            other = layer(target)
            if other not in (own, "common", "__init__") and other not in allowed:
                bad.append(f"{path.relative_to(root)}:{line} ({own}) imports {target} ({other})")
    return bad


def test_imports_run_one_way_and_only_the_command_line_imports_research():
    assert layer_violations() == []


def test_the_layer_check_finds_an_import_against_the_direction(tmp_path):
    for pkg in ("common", "speech", "matching"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "speech" / "audio.py").write_text("def f():\n    from ..matching import search\n")
    (tmp_path / "matching" / "search.py").write_text("from ..speech import audio\nfrom ..common import limits\n")
    (tmp_path / "common" / "limits.py").write_text("")
    assert layer_violations(tmp_path) == ["speech/audio.py:2 (speech) imports matching.search (matching)"]


def test_the_addon_imports_only_modules_that_run_inside_blender():
    addon = {}
    for path in ADDON.rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and "ddcccae_core" in node.module:
                rest = node.module.split("ddcccae_core")[1].strip(".")
                for alias in node.names:
                    addon[(rest + "." + alias.name).strip(".")] = f"{path.relative_to(ROOT)}:{node.lineno}"
    assert addon, "the add-on's imports of the core were not found"
    bad = [f"{where} imports ddcccae_core.{name}" for name, where in addon.items()
           if layer(name) in NOT_IN_BLENDER]
    assert bad == []


def test_the_addon_imports_no_core_module_through_a_string():
    hits = []
    for path in ADDON.rglob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                for arg in ast.walk(node):
                    if isinstance(arg, ast.Constant) and isinstance(arg.value, str) \
                            and ("ddcccae_core." in arg.value or arg.value == "ddcccae_core") \
                            and not arg.value.lstrip().startswith(("import ", "from ")) and " " not in arg.value:
                        hits.append(f"{path.relative_to(ROOT)}:{node.lineno} {arg.value!r}")
    assert hits == []


def _literal_number(node) -> bool:
    if isinstance(node, ast.Constant):
        return isinstance(node.value, (int, float)) and not isinstance(node.value, bool)
    if isinstance(node, ast.BinOp):
        return _literal_number(node.left) and _literal_number(node.right)
    if isinstance(node, ast.UnaryOp):
        return _literal_number(node.operand)
    if isinstance(node, ast.Tuple):
        return bool(node.elts) and all(_literal_number(e) for e in node.elts)
    return False


def test_every_rate_seed_and_option_range_is_defined_once_in_limits():
    """A frame rate, a seed bound or an option range written as a number outside
    ``common/limits.py`` is a second definition: it takes its value from limits instead."""
    import re

    pattern = re.compile(r"(^|_)(FPS|SEED|RANGE)(_|$)")
    hits = []
    for path in list(CORE.rglob("*.py")) + list(ADDON.rglob("*.py")):
        if path == CORE / "common" / "limits.py":
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in tree.body:
            if isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                names = [n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)]
                if node.value is not None and _literal_number(node.value) and any(pattern.search(n) for n in names):
                    hits.append(f"{path.relative_to(ROOT)}:{node.lineno} {', '.join(names)}")
    assert hits == []


def test_limits_defines_the_model_rate_and_the_seed_bound():
    from ddcccae_core.common import limits
    from ddcccae_core.matching import library
    from ddcccae_core.model import runtime
    from ddcccae_core.speech import features

    assert limits.MODEL_FPS == runtime.FPS == library.FPS == features.FPS == 20
    assert limits.SEED_MAX == 2**32 - 1


def import_cycles(root=CORE) -> list[list[str]]:
    """Every cycle of the package's import graph (lazy imports too), as its strongly
    connected components."""
    modules = core_modules(root)
    graph = {}
    for m, path in modules.items():
        deps = {t for t, _ in package_imports(path, modules, root)} - {m, "__init__"}
        # a package's __init__ that re-exports its submodules is not a cycle with them
        graph[m] = sorted(d for d in deps if d in modules and not (m.startswith(d + ".") and _is_package(modules[d])))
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
            if len(component) > 1:
                out.append(sorted(component))

    for m in sorted(modules):
        if m not in index:
            visit(m)
    return out


def test_no_module_of_the_core_is_part_of_an_import_cycle():
    # Lazy imports inside functions count too: the package reads top-down.
    assert import_cycles() == []


def test_the_cycle_check_finds_a_cycle(tmp_path):
    (tmp_path / "a.py").write_text("from . import b\n")
    (tmp_path / "b.py").write_text("def f():\n    from .a import x\n")
    (tmp_path / "c.py").write_text("from .a import y\n")
    assert import_cycles(tmp_path) == [["a", "b"]]


@pytest.mark.parametrize("rule", [test_imports_run_one_way_and_only_the_command_line_imports_research,
                                  test_modules_that_run_inside_blender_import_only_numpy_and_stdlib])
def test_the_rules_see_every_package(rule):
    # A rule that walks no module would pass on anything: the walk must reach the subpackages.
    names = set(core_modules())
    assert {"common.limits", "speech.audio", "motion.skeleton", "model.runtime", "matching.search",
            "matching.library.npz", "study.plan", "research.train", "cli"} <= names
    rule()


def test_every_file_the_code_and_docs_cite_exists():
    """``docs/x.md``, ``ddcccae_core/…/y.py``, ``addon/…/z.py`` and ``presets/…`` paths written in
    code, docs and the README point at files of this repository."""
    import re

    pattern = re.compile(r"(?<![\w/.])((?:docs|ddcccae_core|addon|presets|bench)/[\w/.-]*\w\.(?:md|py|toml|json|npz|html))")
    sources = [p for p in ROOT.rglob("*") if p.suffix in (".py", ".md", ".toml") and p.is_file()
               and not any(part.startswith(".") or part in ("tests", "build", "dist", "demo") for part in
                           p.relative_to(ROOT).parts[:-1])]
    missing = sorted({f"{p.relative_to(ROOT)}: {m}" for p in sources
                      for m in pattern.findall(p.read_text(encoding="utf-8", errors="replace"))
                      if not (ROOT / m).exists() and "*" not in m and "<" not in m})
    assert missing == []


#: The add-on's own layers (docs/architecture.md, "The add-on's layers"), bottom first: a
#: module imports from its own layer and the layers listed for it, never upward.
ADDON_LAYERS = {
    "base": set(),  # extension (package name, user folder), compat (Blender versions)
    "operations": {"base"},  # the work: generate, armature, keyframes, strip_audio, …
    "ui": {"operations", "base"},  # properties, preferences, operators, panels
    "headless": {"operations", "base"},  # batch commands (never the panel)
    "entry": {"ui"},  # addon/__init__.py registers the UI
    "batch": set(),  # addon/batch.py loads the package by path
}
ADDON_BASE = {"extension", "compat"}


def addon_layer(module: str) -> str:
    """The layer of an add-on module named as :func:`module_name` names it (root ``addon``)."""
    top = module.split(".")[0]
    if top in ("ui", "headless"):
        return top
    if module == "__init__":
        return "entry"
    if module == "batch":
        return "batch"
    return "base" if top in ADDON_BASE else "operations"


def addon_imports(path, root=ADDON):
    """(add-on module, line) of every relative import of ``path`` within the add-on, lazy
    ones inside functions too (imports of the core, two or more levels up, are left out)."""
    here = module_name(path, root).split(".")
    package = here if _is_package(path) else here[:-1]
    if here == ["__init__"]:
        package = []
    modules = core_modules(root)
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    for node in ast.walk(tree):
        if not (isinstance(node, ast.ImportFrom) and node.level):
            continue
        if node.level - 1 > len(package):
            continue  # above the add-on: the core
        base = package[:len(package) - node.level + 1]
        target = base + (node.module.split(".") if node.module else [])
        if target and target[0] == "ddcccae_core":
            continue
        for alias in node.names:
            sub = ".".join(target + [alias.name])
            yield (sub if sub in modules else ".".join(target) or "__init__"), node.lineno


def addon_layer_violations(root=ADDON) -> list[str]:
    bad = []
    for name, path in core_modules(root).items():
        own = addon_layer(name)
        for target, line in addon_imports(path, root):
            other = addon_layer(target)
            if other != own and other not in ADDON_LAYERS[own]:
                bad.append(f"{path.relative_to(root)}:{line} ({own}) imports {target} ({other})")
    return bad


def test_the_addon_imports_run_down_its_layers():
    names = set(core_modules(ADDON))
    assert {"extension", "compat", "armature", "strip_audio", "ui.panels", "headless.generate"} <= names
    assert addon_layer_violations() == []


def test_the_addon_layer_check_finds_an_upward_import(tmp_path):
    for pkg in ("ui", "headless"):
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "__init__.py").write_text("")
    (tmp_path / "armature.py").write_text("from ..ddcccae_core.motion import bonemap\nfrom .ui import preferences\n")
    (tmp_path / "compat.py").write_text("def f():\n    from . import generate\n")
    (tmp_path / "generate.py").write_text("from . import armature, compat\n")
    (tmp_path / "ui" / "preferences.py").write_text("from .. import compat\n")
    (tmp_path / "headless" / "run.py").write_text("from ..ui import preferences\nfrom .. import generate\n")
    assert sorted(addon_layer_violations(tmp_path)) == [
        "armature.py:2 (operations) imports ui.preferences (ui)",
        "compat.py:2 (base) imports generate (operations)",
        "headless/run.py:1 (headless) imports ui.preferences (ui)",
    ]


#: Modules every Blender that runs the extension has (its own Python modules and the standard
#: library); numpy is checked when the extension is enabled (addon/ui/requirements.py: Debian's
#: and Ubuntu's Blender lack it unless python3-numpy is installed).
ALWAYS_THERE = {"bpy", "mathutils", "_bpy", "ddcccae_gestures", "numpy"}
#: Modules some builds lack: imported only inside ``try: … except ImportError`` (aud: Debian's
#: Blender has Audaspace without it; soundfile: not in Blender at all).
OPTIONAL = {"aud", "soundfile"}


def shipped_files(root=ROOT) -> list:
    """The Python files the extension zip holds (blender_manifest.toml leaves out research/,
    and cli.py / __main__.py never run inside Blender)."""
    files = [root / "__init__.py"] + sorted((root / "addon").rglob("*.py")) + sorted((root / "ddcccae_core").rglob("*.py"))
    return [p for p in files if p.exists() and "research" not in p.relative_to(root).parts
            and p.relative_to(root).as_posix() not in ("ddcccae_core/cli.py", "ddcccae_core/__main__.py")]


def _guarded(tree) -> set:
    """ids of the import nodes inside a ``try`` whose handlers catch ImportError."""
    catches = {"ImportError", "ModuleNotFoundError", "Exception"}
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
                h.type is None or any(isinstance(n, ast.Name) and n.id in catches for n in ast.walk(h.type))
                for h in node.handlers):
            out |= {id(n) for stmt in node.body for n in ast.walk(stmt) if isinstance(n, (ast.Import, ast.ImportFrom))}
    return out


def missing_module_risks(files, root=ROOT) -> list[str]:
    """Every import in ``files`` that can fail with a traceback on some Blender: a module
    outside the standard library and :data:`ALWAYS_THERE`, or one of :data:`OPTIONAL` not
    guarded by ``except ImportError``."""
    stdlib = set(sys.stdlib_module_names)
    bad = []
    for path in files:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        guarded = _guarded(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module.split(".")[0]]
            else:
                continue
            for name in names:
                if name in stdlib or name in ALWAYS_THERE or name == "__future__":
                    continue
                if name in OPTIONAL and id(node) in guarded:
                    continue
                why = "unguarded optional module" if name in OPTIONAL else "not in every Blender"
                bad.append(f"{path.relative_to(root)}:{node.lineno} imports {name} ({why})")
    return bad


def test_no_import_in_the_extension_can_fail_with_a_traceback():
    files = shipped_files()
    assert {"__init__.py", "addon/strip_audio.py", "ddcccae_core/speech/audio.py"} <= {
        p.relative_to(ROOT).as_posix() for p in files}
    assert missing_module_risks(files) == []


def test_the_import_sweep_finds_what_a_distribution_build_lacks(tmp_path):
    (tmp_path / "a.py").write_text(
        "import aud\n"                                   # Debian's Blender: no aud
        "from bl_ui import space_view3d\n"               # Blender's UI internals
        "import scipy.signal\n"                          # not in Blender
        "try:\n    import soundfile\nexcept ImportError:\n    soundfile = None\n"
        "def f():\n    try:\n        import aud\n    except ImportError:\n        return None\n"
        "import numpy, bpy, os\n")
    assert missing_module_risks([tmp_path / "a.py"], tmp_path) == [
        "a.py:1 imports aud (unguarded optional module)",
        "a.py:2 imports bl_ui (not in every Blender)",
        "a.py:3 imports scipy (not in every Blender)",
    ]
