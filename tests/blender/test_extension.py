"""The extension as a user installs it: zip contents, Blender's validate, install/enable/
disable/uninstall, and register/unregister leaving nothing behind."""

import ast
import json
import subprocess
import sys
import textwrap
import zipfile

import bpy

from tests.blender.conftest import blender_ext_tool, blender_state, build_zip, manifest
from tests.support import ROOT

# Files of the repository that must never ship: development and torch-only code.
# (the research tooling, torch included, is one folder that the manifest leaves out)
FORBIDDEN_PREFIXES = ("tests/", "bench/", "docs/", "requirements/", "dist/", ".venv", ".ci/",
                      ".git", "demo/", "examples/", "out/", "ddcccae_core/research/")
FORBIDDEN_FILES = {"build.py", "pyproject.toml"}


def test_zip_carries_the_runtime_and_nothing_else(extension):
    names = set(zipfile.ZipFile(extension.zip_path).namelist())
    for required in ("blender_manifest.toml", "__init__.py", "LICENSE", "addon/__init__.py",
                     "addon/compat.py", "addon/keyframes.py", "addon/ui/properties.py",
                     "addon/ui/preferences.py", "addon/ui/panels.py", "ddcccae_core/__init__.py",
                     "ddcccae_core/common/errors.py", "ddcccae_core/motion/skeleton.py",
                     "ddcccae_core/data/trinity_skeleton.bvh"):
        assert required in names, f"{required} missing from {extension.zip_path.name}"
    # Every data file of the runtime and every preset ships (models, bone maps, ...).
    for folder in ("presets", "ddcccae_core/data", "ddcccae_core/models"):
        for path in (ROOT / folder).rglob("*"):
            if path.is_file() and "__pycache__" not in path.parts:
                rel = path.relative_to(ROOT).as_posix()
                assert rel in names, f"{rel} missing from the zip"
    leaked = sorted(n for n in names if n.startswith(FORBIDDEN_PREFIXES) or n in FORBIDDEN_FILES
                    or "__pycache__" in n or n.endswith(".pyc"))
    assert not leaked, f"development files in the zip: {leaked}"


def test_no_shipped_module_imports_torch(extension):
    """Torch is for training only: any module importing it must be excluded from the zip."""
    with zipfile.ZipFile(extension.zip_path) as archive:
        for name in archive.namelist():
            if not name.endswith(".py"):
                continue
            tree = ast.parse(archive.read(name), filename=name)
            for node in ast.walk(tree):
                modules = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                           [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0
                           else [])
                for module in modules:
                    assert module.split(".")[0] != "torch", \
                        f"{name}:{node.lineno} imports {module}: exclude it in blender_manifest.toml"


def test_manifest_and_zip_pass_blenders_validate(extension):
    for target in (ROOT, extension.zip_path):
        done = subprocess.run([sys.executable, str(blender_ext_tool()), "validate", str(target)],
                              capture_output=True, text=True)
        assert done.returncode == 0, done.stdout + done.stderr
        assert "Success" in done.stdout
    data = manifest()
    assert data["type"] == "add-on" and data["blender_version_min"] == "4.2.0"
    assert data["license"] == ["SPDX:GPL-3.0-or-later"]
    assert set(data["permissions"]) == {"files"}, "the extension needs file access only, no network"


def test_installed_extension_is_enabled_and_registered(extension):
    assert extension.enabled
    assert (extension.repo_dir / extension.pkg_id / "blender_manifest.toml").is_file()
    assert extension.module().__file__.startswith(str(extension.repo_dir))
    scene = bpy.context.scene
    assert scene.ddcccae.keep_previous == 'NLA'
    assert scene.ddcccae.amplitude == 1.0
    for panel in ("DDCCCAE_PT_gestures_view3d", "DDCCCAE_PT_gestures_sequencer"):
        cls = getattr(bpy.types, panel)
        assert cls.bl_category == "Gestures" and cls.bl_region_type == 'UI'
    assert bpy.types.DDCCCAE_PT_gestures_view3d.bl_space_type == 'VIEW_3D'
    assert bpy.types.DDCCCAE_PT_gestures_sequencer.bl_space_type == 'SEQUENCE_EDITOR'
    prefs = bpy.context.preferences.addons[extension.package].preferences
    assert prefs.model_file == "" and prefs.output_dir == ""


def test_register_unregister_twice_leaves_nothing_behind(extension):
    assert extension.enabled
    for _ in range(2):
        extension.disable()
        assert not extension.enabled
        assert not hasattr(bpy.types.Scene, "ddcccae")
        assert blender_state() == extension.state_before
        extension.enable()
        assert extension.enabled
        assert "ddcccae" in bpy.types.Scene.bl_rna.properties.keys()
        assert blender_state() != extension.state_before


def test_settings_survive_save_and_reload(extension, tmp_path):
    scene = bpy.context.scene
    scene.ddcccae.amplitude = 0.5
    scene.ddcccae.bones = 'ARMS'
    path = tmp_path / "settings.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_homefile(use_empty=True)
    assert bpy.context.scene.ddcccae.amplitude == 1.0
    bpy.ops.wm.open_mainfile(filepath=str(path))
    assert bpy.context.scene.ddcccae.amplitude == 0.5
    assert bpy.context.scene.ddcccae.bones == 'ARMS'


def test_output_directory_follows_the_preference(extension, tmp_path):
    preferences = extension.module("addon.ui.preferences")
    prefs = preferences.preferences()
    assert preferences.output_directory().endswith("ddcccae_gestures")  # unsaved file: temp folder
    blend = tmp_path / "shot.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    assert preferences.output_directory() == str(tmp_path / "gestures")
    prefs.output_dir = str(tmp_path / "renders") + "/"
    try:
        assert preferences.output_directory() == str(tmp_path / "renders")
    finally:
        prefs.output_dir = ""


LIFECYCLE = textwrap.dedent("""
    import importlib, importlib.abc, json, os, pkgutil, sys, tempfile
    os.environ["BLENDER_USER_RESOURCES"] = tempfile.mkdtemp()
    import bpy

    # Inside Blender only numpy and the standard library exist: hide what the venv adds.
    BLOCKED = {"torch", "scipy", "sklearn", "matplotlib", "opensmile", "tqdm", "soundfile", "pandas"}
    class Blocked(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ImportError(f"{name} does not exist inside Blender")
    sys.meta_path.insert(0, Blocked())
    zip_path, pkg_id = sys.argv[1], sys.argv[2]
    repo_dir = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "lifecycle")
    out = {}
    out["repo_add"] = list(bpy.ops.preferences.extension_repo_add(
        name="lifecycle", type='LOCAL', use_custom_directory=True, custom_directory=repo_dir))
    repos = bpy.context.preferences.extensions.repos
    index = next(i for i, r in enumerate(repos) if r.directory == repo_dir)
    module = repos[index].module
    package = f"bl_ext.{module}.{pkg_id}"
    out["install"] = list(bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo=module, enable_on_install=False))
    out["installed_files"] = sorted(os.listdir(os.path.join(repo_dir, pkg_id)))
    out["enabled_after_install"] = package in bpy.context.preferences.addons
    out["enable"] = list(bpy.ops.preferences.addon_enable(module=package))
    out["has_settings"] = hasattr(bpy.types.Scene, "ddcccae")
    out["import_errors"] = {}
    for sub in ("addon", "ddcccae_core"):
        pkg = importlib.import_module(f"{package}.{sub}")
        for info in pkgutil.iter_modules(pkg.__path__):
            if info.name.startswith("__"):
                continue
            try:
                importlib.import_module(f"{package}.{sub}.{info.name}")
            except Exception as err:
                out["import_errors"][f"{sub}/{info.name}.py"] = f"{type(err).__name__}: {err}"
    out["disable"] = list(bpy.ops.preferences.addon_disable(module=package))
    out["has_settings_after_disable"] = hasattr(bpy.types.Scene, "ddcccae")
    out["uninstall"] = list(bpy.ops.extensions.package_uninstall(repo_index=index, pkg_id=pkg_id))
    out["exists_after_uninstall"] = os.path.exists(os.path.join(repo_dir, pkg_id))
    print("RESULT" + json.dumps(out), flush=True)
    # bpy 4.2 can crash (SIGSEGV) and 4.5 hang while shutting down after extension
    # operations; the work is done and reported, so leave without the interpreter's teardown.
    os._exit(0)
""")


def test_install_enable_disable_uninstall_in_a_fresh_blender(tmp_path):
    """The whole life cycle in a separate Blender process with its own user folder; while
    enabled, every shipped module imports with numpy and the standard library only."""
    zip_path = build_zip(tmp_path)
    done = subprocess.run([sys.executable, "-c", LIFECYCLE, str(zip_path), manifest()["id"]],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    line = next(ln for ln in done.stdout.splitlines() if ln.startswith("RESULT"))
    out = json.loads(line[len("RESULT"):])
    assert out["repo_add"] == ["FINISHED"] and out["install"] == ["FINISHED"]
    assert {"__init__.py", "addon", "ddcccae_core", "blender_manifest.toml"} <= set(out["installed_files"])
    assert not out["enabled_after_install"]
    assert out["enable"] == ["FINISHED"] and out["has_settings"]
    assert out["import_errors"] == {}, "shipped modules that fail inside Blender (numpy + stdlib only)"
    assert out["disable"] == ["FINISHED"] and not out["has_settings_after_disable"]
    assert out["uninstall"] == ["FINISHED"] and not out["exists_after_uninstall"]


def test_without_numpy_enabling_shows_what_to_install_and_no_traceback(extension, monkeypatch, capfd):
    # Debian's and Ubuntu's Blender run on the system Python, without numpy unless
    # python3-numpy is installed: enabling must say so in the Gestures tab, not fail.
    extension.disable()
    try:
        monkeypatch.setitem(sys.modules, "numpy", None)  # `import numpy` raises ImportError
        capfd.readouterr()
        extension.enable()
        out = capfd.readouterr()
        assert extension.enabled
        assert "Traceback" not in out.out + out.err
        assert "D-DCCCAE Gestures: numpy is missing" in out.out
        assert "sudo apt install python3-numpy" in out.out
        assert not hasattr(bpy.types.Scene, "ddcccae")  # nothing of the add-on itself
        requirements = extension.module("addon.ui.requirements")
        for panel in ("DDCCCAE_PT_requirements_view3d", "DDCCCAE_PT_requirements_sequencer"):
            assert getattr(bpy.types, panel).bl_category == "Gestures"
        labels = []

        class Layout:
            def column(self, **_k):
                return self

            def label(self, text="", **_k):
                labels.append(text)

        from tests.blender.test_panels import cut_texts

        requirements.DDCCCAE_PT_requirements_view3d.draw(type("P", (), {"layout": Layout()})(), bpy.context)
        assert labels[0] == "Cannot run here:" and labels[1] == "numpy is missing"
        assert "sudo apt install python3-numpy" in " ".join(labels)
        assert cut_texts(requirements.DDCCCAE_PT_requirements_view3d) == []
        extension.disable()
        assert not hasattr(bpy.types, "DDCCCAE_PT_requirements_view3d")
        assert blender_state() == extension.state_before
    finally:
        monkeypatch.undo()
        if not extension.enabled:
            extension.enable()
    assert "ddcccae" in bpy.types.Scene.bl_rna.properties.keys()
