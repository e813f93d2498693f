"""Blender tiers: tests run inside the bpy wheel (5.0.1 on .venv, 4.2 LTS on .venv-bpy42).

Fixtures for every test in tests/blender:

``extension`` (session)
    The extension as a user gets it: the zip is built from the repository with the running
    wheel's own ``blender_ext.py`` (``build.py``'s :func:`build_extension`), installed with
    ``bpy.ops.extensions.package_install_files`` into a temporary local extensions repository
    inside a temporary user folder, and enabled. Yields an :class:`InstalledExtension`:
    ``package`` is its Python package (``bl_ext.ddcccae_test.ddcccae_gestures``), ``module()``
    imports a submodule of it, e.g. ``extension.module("addon.keyframes")`` (the add-on's
    modules use relative imports, so import them through the installed package, never as
    ``addon.*`` from the repository). At the end of the session it is disabled and uninstalled.

``genea2020_rig``
    The GENEA 2020 character (``examples/genea2020_gesturer.fbx``) imported; its armature, active.

``empty_scene`` (autouse)
    Every test starts from an empty scene: ``bpy.ops.wm.read_homefile(use_empty=True)``
    (factory start-up file, as the temporary user folder has none; add-ons stay enabled).

The temporary user folder is set through ``BLENDER_USER_RESOURCES`` before ``bpy`` is
imported, so no test reads or writes the real ``~/.config/blender``.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import shutil
import sys
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.support import ROOT

# The folder is kept in the environment so that a second import of this file (test modules
# import helpers from ``tests.blender.conftest``) reuses it.
_OWN_USER_DIR = not os.environ.get("DDCCCAE_TEST_BLENDER_USER")  # made here, so removed at the end
_USER_DIR = Path(os.environ.get("DDCCCAE_TEST_BLENDER_USER") or tempfile.mkdtemp(prefix="ddcccae_blender_"))
if "bpy" in sys.modules and os.environ.get("BLENDER_USER_RESOURCES") != str(_USER_DIR):
    # Blender reads the variable once, when bpy is imported.
    raise RuntimeError("tests/blender/conftest.py must run before anything imports bpy")
os.environ["DDCCCAE_TEST_BLENDER_USER"] = os.environ["BLENDER_USER_RESOURCES"] = str(_USER_DIR)

import bpy  # noqa: E402  (after the user folder is set)

REPO_DIRNAME = "ddcccae_test"  # Blender names the repository's module after its folder


def load_build_module():
    """build.py as a module (standard library only, so importing it inside bpy is safe)."""
    spec = importlib.util.spec_from_file_location("ddcccae_build", ROOT / "build.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def blender_ext_tool() -> Path:
    """The running wheel's own extension command line (``bl_pkg/cli/blender_ext.py``)."""
    return Path(bpy.utils.system_resource('SCRIPTS')) / "addons_core" / "bl_pkg" / "cli" / "blender_ext.py"


def build_zip(output_dir: Path) -> Path:
    """Build and validate the extension zip into ``output_dir`` with this wheel's tool."""
    return load_build_module().build_extension(output_dir, python=sys.executable,
                                               tool=blender_ext_tool(), quiet=True)


def manifest() -> dict:
    """The repository's blender_manifest.toml as a dict."""
    return tomllib.loads((ROOT / "blender_manifest.toml").read_text(encoding="utf-8"))


def blender_state() -> dict:
    """What an add-on can leave behind in Blender: registered types, RNA properties on the
    IDs it may extend, app handlers and add-on keymaps. Compare before/after to find leaks."""
    props = {}
    for type_name in ("Scene", "Object", "Armature", "PoseBone", "Bone", "Action",
                      "WindowManager", "Strip" if hasattr(bpy.types, "Strip") else "Sequence"):
        props[type_name] = sorted(p.identifier for p in getattr(bpy.types, type_name).bl_rna.properties)
    handlers = {}
    for name in dir(bpy.app.handlers):
        handler_list = getattr(bpy.app.handlers, name)
        if isinstance(handler_list, list):
            handlers[name] = sorted(f"{f.__module__}.{f.__qualname__}" for f in handler_list)
    keyconfig = bpy.context.window_manager.keyconfigs.addon
    return {
        "types": sorted(dir(bpy.types)),
        "props": props,
        "handlers": handlers,
        "keymap_items": sum(len(km.keymap_items) for km in keyconfig.keymaps) if keyconfig else 0,
    }


@dataclass
class InstalledExtension:
    """The extension installed and enabled for this test session."""

    package: str  # its Python package, e.g. "bl_ext.ddcccae_test.ddcccae_gestures"
    pkg_id: str  # the manifest id
    repo_module: str  # the temporary extensions repository's module name
    repo_dir: Path  # where it is installed: repo_dir / pkg_id
    zip_path: Path  # the zip that was installed
    state_before: dict = field(repr=False)  # blender_state() before the install

    def module(self, name: str = ""):
        """Import ``<package>.<name>`` (``""``: the package itself)."""
        return importlib.import_module(f"{self.package}.{name}" if name else self.package)

    def enable(self) -> None:
        bpy.ops.preferences.addon_enable(module=self.package)

    def disable(self) -> None:
        bpy.ops.preferences.addon_disable(module=self.package)

    @property
    def enabled(self) -> bool:
        return self.package in bpy.context.preferences.addons


def repo_index(module: str) -> int:
    repos = bpy.context.preferences.extensions.repos
    return next(i for i, repo in enumerate(repos) if repo.module == module)


@pytest.fixture(scope="session")
def extension(tmp_path_factory) -> InstalledExtension:
    zip_path = build_zip(tmp_path_factory.mktemp("dist"))
    pkg_id = manifest()["id"]
    state_before = blender_state()
    repo_dir = _USER_DIR / REPO_DIRNAME
    result = bpy.ops.preferences.extension_repo_add(
        name="D-DCCCAE tests", type='LOCAL', use_custom_directory=True, custom_directory=str(repo_dir))
    assert result == {'FINISHED'}, result
    repo_module = bpy.context.preferences.extensions.repos[repo_index(REPO_DIRNAME)].module
    result = bpy.ops.extensions.package_install_files(
        filepath=str(zip_path), repo=repo_module, enable_on_install=True)
    assert result == {'FINISHED'}, result
    installed = InstalledExtension(package=f"bl_ext.{repo_module}.{pkg_id}", pkg_id=pkg_id,
                                   repo_module=repo_module, repo_dir=repo_dir, zip_path=zip_path,
                                   state_before=state_before)
    assert installed.enabled, f"{installed.package} was installed but is not enabled"
    yield installed
    if installed.enabled:
        installed.disable()
    result = bpy.ops.extensions.package_uninstall(repo_index=repo_index(repo_module), pkg_id=pkg_id)
    assert result == {'FINISHED'}, result
    assert not (repo_dir / pkg_id).exists()


@pytest.fixture(autouse=True)
def empty_scene():
    """Each test starts from an empty scene (objects, actions, sounds of earlier tests gone)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    yield


@pytest.fixture
def compat(extension):
    """The installed extension's ``addon.compat`` module (Blender-version differences)."""
    return extension.module("addon.compat")


@pytest.fixture
def armature(extension):
    """The installed extension's ``addon.armature`` module."""
    return extension.module("addon.armature")


@pytest.fixture
def core(extension):
    """The installed extension's copy of the core modules the retarget tests use."""
    class Core:
        retarget = extension.module("ddcccae_core.motion.retarget")
        rotations = extension.module("ddcccae_core.motion.rotations")
        bonemap = extension.module("ddcccae_core.motion.bonemap")
        bvh = extension.module("ddcccae_core.motion.bvh")
        skeleton = extension.module("ddcccae_core.motion.skeleton")
        errors = extension.module("ddcccae_core.common.errors")
    return Core


@pytest.fixture
def genea2020_rig():
    """The GENEA 2020 character imported with Blender's FBX importer; its armature, active."""
    from tests.support import GENEA2020_FBX

    bpy.ops.import_scene.fbx(filepath=str(GENEA2020_FBX))
    arm = next(o for o in bpy.context.scene.objects if o.type == 'ARMATURE')
    bpy.context.view_layer.objects.active = arm
    return arm


def pytest_sessionfinish(session, exitstatus):
    if _OWN_USER_DIR:  # a folder inherited from the environment belongs to whoever made it
        shutil.rmtree(_USER_DIR, ignore_errors=True)
