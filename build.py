#!/usr/bin/env python3
"""The project's one entry point (standard library only).

    python3 build.py setup      create/refresh the pinned virtual environments, the system packages
                                and the gui tier's Debian 13 root (.gui-root, debootstrap; root only)
    python3 build.py test       set up if needed, then run every test tier
    python3 build.py bench      run the benchmarks in bench/ (ratios against a baseline in the same run)
    python3 build.py demo       the main job on the embedded default -> demo/demo.blend, demo.mp4,
                                demo.bvh, contact_sheet.png (--out DIR: another folder;
                                --quality draft|standard|high;
                                --dialogue: the two-character scene examples/dialogue.toml)
    python3 build.py extension  build dist/<id>-<version>.zip with Blender's own tool and validate it

Test tiers:
    core        tests/core on .venv, with bpy/mathutils/bmesh/aud imports blocked
    bpy-5.0     tests/blender on .venv (bpy 5.0.1, the newest supported Blender)
    bpy-4.2     tests/blender on .venv-bpy42 (bpy 4.2 LTS, the oldest supported Blender)
    bpy-4.5     tests/blender on .venv-bpy45 (bpy 4.5 LTS: action slots, the last with
                sequence_editor.sequences, and unlike the 4.2 wheel it has audio support)
    slurm       tests/slurm on .venv: a one-node SLURM cluster on localhost (slurmctld + slurmd,
                Debian's slurm-wlm) renders a study as an array job, a task is cancelled and resumed;
                trains on 2 ranks (presets/slurm/train.sbatch), a rank is killed and the job resumed
    hemvip      tests/hemvip on .venv: HEMVIP's recorded runs (tests/fixtures/hemvip) against the
                configs and `ratings`; with HEMVIP_DIR set, HEMVIP's own code runs live as well
    gui         tests/gui on .venv: a real Blender 4.3 window (Xvfb in the Debian 13 root .gui-root)
                driven by real clicks and keys (xdotool), read by OCR (tesseract); screenshots of
                every case in out/gui/<case>/ (GUI_SHOTS=DIR: elsewhere)

``test`` takes ``--tier NAME`` (repeatable) and passes anything after ``--`` to pytest.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
PYTHON = "python3.11"  # every bpy wheel is built for CPython 3.11

# venv folder -> requirements file (exact pins)
VENVS = {
    ".venv": ROOT / "requirements" / "dev.txt",
    ".venv-bpy42": ROOT / "requirements" / "bpy42.txt",
    ".venv-bpy45": ROOT / "requirements" / "bpy45.txt",
}

# Debian packages the tests need: the bpy wheel's shared libraries (headless, Mesa EGL)
# and ffmpeg (ffprobe checks the rendered videos). libsndfile comes inside soundfile's wheel.
APT_PACKAGES = [
    "libgl1", "libegl1", "libegl-mesa0", "libgl1-mesa-dri", "libx11-6", "libxrender1",
    "libxi6", "libxkbcommon0", "libsm6", "libxxf86vm1", "libxfixes3",
    "ffmpeg",
    "chromium",  # headless browser for the rating-page test (driven by Playwright)
    # the slurm tier's one-node cluster (slurmctld, slurmd, sbatch; munge is its default
    # authentication and slurm-wlm's dependency even where the tests use auth/none)
    "slurm-wlm", "munge",
    "debootstrap",  # makes the gui tier's Debian 13 root (GUI_ROOT)
]

# The gui tier's real Blender window: Debian 12 has Blender 3.4 only (extensions need 4.2),
# so a Debian 13 root made by debootstrap holds Blender 4.3, an X server without a screen
# (Xvfb), the clicker (xdotool), the screenshot tool (ImageMagick's `import`), OCR
# (tesseract) and Mesa's software OpenGL (llvmpipe). It is cached like the venvs.
GUI_ROOT = ROOT / ".gui-root"
GUI_SUITE, GUI_MIRROR = "trixie", "http://deb.debian.org/debian"
GUI_ROOT_PACKAGES = [
    "blender", "xvfb", "xdotool", "x11-utils", "imagemagick",
    "tesseract-ocr", "tesseract-ocr-eng",
    "libgl1-mesa-dri", "libglx-mesa0", "libegl-mesa0", "mesa-utils",
    "python3-numpy",  # Debian's blender does not depend on it; the extension needs it
    "sox",  # tiles the speech fixture into the long strip
]

TIERS = {
    "core": (".venv", ["tests/core"]),
    "bpy-5.0": (".venv", ["tests/blender"]),
    "bpy-4.2": (".venv-bpy42", ["tests/blender"]),
    "bpy-4.5": (".venv-bpy45", ["tests/blender"]),
    "slurm": (".venv", ["tests/slurm"]),
    "hemvip": (".venv", ["tests/hemvip"]),
    "gui": (".venv", ["tests/gui"]),
}


def log(msg: str) -> None:
    print(f"[build] {msg}", flush=True)


def run(cmd: list[str], **kw) -> None:
    log(" ".join(str(c) for c in cmd))
    subprocess.run([str(c) for c in cmd], check=True, **kw)


def find_python() -> str:
    for candidate in (PYTHON, "python3"):
        exe = shutil.which(candidate)
        if exe:
            out = subprocess.run([exe, "-c", "import sys; print(sys.version_info[:2] == (3, 11))"],
                                 capture_output=True, text=True)
            if out.stdout.strip() == "True":
                return exe
    sys.exit("build.py: Python 3.11 is required (the bpy wheels exist for 3.11 only)")


def missing_apt_packages() -> list[str]:
    if not shutil.which("dpkg-query"):
        return []
    missing = []
    for pkg in APT_PACKAGES:
        out = subprocess.run(["dpkg-query", "-W", "-f=${Status}", pkg], capture_output=True, text=True)
        if "install ok installed" not in out.stdout:
            missing.append(pkg)
    return missing


def setup_system() -> None:
    missing = missing_apt_packages()
    if not missing:
        return
    sudo = [] if os.geteuid() == 0 else ["sudo"]
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    run(sudo + ["apt-get", "update", "-q"], env=env)
    run(sudo + ["apt-get", "install", "-y", "-q", "--no-install-recommends", *missing], env=env)


def venv_python(name: str) -> Path:
    return ROOT / name / "bin" / "python"


def setup_venv(name: str, requirements: Path, python: str) -> None:
    stamp = ROOT / name / ".requirements.sha256"
    digest = hashlib.sha256(requirements.read_bytes()).hexdigest()
    if stamp.exists() and stamp.read_text() == digest and venv_python(name).exists():
        return
    if not venv_python(name).exists():
        run([python, "-m", "venv", ROOT / name])
    run([venv_python(name), "-m", "pip", "install", "-q", "--disable-pip-version-check",
         "-r", requirements])
    stamp.write_text(digest)


def mounts_under(path: Path) -> list[str]:
    """Mount points at or below ``path``, deepest first (/proc/self/mounts escapes spaces as \\040)."""
    prefix = str(path)
    points = []
    for line in Path("/proc/self/mounts").read_text().splitlines():
        point = line.split()[1].replace("\\040", " ")
        if point == prefix or point.startswith(prefix + "/"):
            points.append(point)
    return sorted(points, key=len, reverse=True)


def setup_gui_root() -> None:
    """Make GUI_ROOT once: debootstrap into a temporary folder, install the packages, rename, stamp.

    A root left half-made by an interrupted setup has no stamp, so it is made again.
    """
    stamp = GUI_ROOT / ".packages.sha256"
    digest = hashlib.sha256(" ".join([GUI_SUITE, GUI_MIRROR, *GUI_ROOT_PACKAGES]).encode()).hexdigest()
    if stamp.exists() and stamp.read_text() == digest:
        return
    if os.geteuid() != 0:
        sys.exit("build.py: making the gui tier's root (debootstrap, chroot) needs root")
    t0 = time.monotonic()
    tmp = GUI_ROOT.with_name(GUI_ROOT.name + ".tmp")
    for folder in (tmp, GUI_ROOT):  # never delete through a mount left by an interrupted run
        for point in mounts_under(folder):
            run(["umount", "-l", point])
        if folder.exists():
            shutil.rmtree(folder)
    run(["debootstrap", "--variant=minbase", GUI_SUITE, tmp, GUI_MIRROR])
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive", LC_ALL="C")
    proc = tmp / "proc"
    run(["mount", "-t", "proc", "proc", proc])
    try:
        run(["chroot", tmp, "apt-get", "install", "-y", "-q", "--no-install-recommends",
             *GUI_ROOT_PACKAGES], env=env)
        run(["chroot", tmp, "apt-get", "clean"], env=env)
    finally:
        run(["umount", "-l", proc])
    tmp.rename(GUI_ROOT)
    stamp.write_text(digest)
    log(f"gui root {GUI_ROOT} made in {time.monotonic() - t0:.1f} s")


def cmd_setup(_args=None) -> None:
    t0 = time.monotonic()
    setup_system()
    python = find_python()
    for name, req in VENVS.items():
        setup_venv(name, req, python)
    setup_gui_root()
    log(f"setup done in {time.monotonic() - t0:.1f} s")


def cmd_test(args) -> int:
    cmd_setup()
    tiers = args.tier or list(TIERS)
    failed = []
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    for tier in tiers:
        venv, paths = TIERS[tier]
        # Test files or folders given after `--` replace the tier's default folder, so that
        # `build.py test --tier core -- tests/core/test_x.py` runs that file only.
        chosen = [a for a in args.pytest_args if not a.startswith("-") and (ROOT / a.split("::")[0]).exists()]
        if chosen:
            paths = []
        t0 = time.monotonic()
        log(f"tier {tier}: {venv}")
        status = subprocess.run(
            [str(venv_python(venv)), "-m", "pytest", *paths, "-p", "no:cacheprovider",
             f"--tier={tier}", *args.pytest_args],
            cwd=ROOT, env=env,
        ).returncode
        log(f"tier {tier}: {'passed' if status == 0 else f'FAILED ({status})'} "
            f"in {time.monotonic() - t0:.1f} s")
        if status != 0:
            failed.append(tier)
    if failed:
        log(f"failed tiers: {', '.join(failed)}")
        return 1
    log("all tiers passed")
    return 0


def cmd_bench(args) -> int:
    cmd_setup()
    scripts = sorted((ROOT / "bench").glob("bench_*.py"))
    if args.only:
        scripts = [s for s in scripts if any(o in s.stem for o in args.only)]
    status = 0
    for script in scripts:
        log(f"bench {script.name}")
        status |= subprocess.run([str(venv_python(".venv")), str(script)], cwd=ROOT).returncode
    return status


def blender_ext_tool(venv: str = ".venv") -> Path:
    """Blender's own extension command line inside a venv's bpy wheel (``blender_ext.py``)."""
    found = sorted((ROOT / venv).glob(
        "lib/python3.11/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        sys.exit(f"build.py: no bpy wheel with blender_ext.py in {venv} (run: python3 build.py setup)")
    return found[-1]


def build_extension(output_dir: Path, *, python: str | Path | None = None,
                    tool: Path | None = None, quiet: bool = False) -> Path:
    """Build the extension zip from the repository root and validate it; return the zip path.

    ``python``/``tool`` default to the .venv interpreter and the blender_ext.py of its bpy
    wheel; the Blender test tiers pass their own so that each wheel builds what it installs.
    The tool runs standalone (no Blender process); the zip is ``<id>-<version>.zip`` as the
    manifest says. Raises ``subprocess.CalledProcessError`` with the tool's output on failure.
    """
    import tomllib  # standard library since 3.11, which build.py requires anyway

    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text(encoding="utf-8"))
    python = str(python or venv_python(".venv"))
    tool = str(tool or blender_ext_tool())
    output_dir = Path(output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    zip_path = output_dir / f"{manifest['id']}-{manifest['version']}.zip"
    zip_path.unlink(missing_ok=True)  # a stale zip must not survive a failed build
    for cmd in ([python, tool, "build", "--source-dir", str(ROOT), "--output-filepath", str(zip_path)],
                [python, tool, "validate", str(zip_path)]):
        if not quiet:
            log(" ".join(cmd))
        done = subprocess.run(cmd, capture_output=True, text=True)
        if not quiet and done.stdout.strip():
            print(done.stdout.rstrip(), flush=True)
        if done.returncode != 0:  # the tool prints its reasons (FATAL_ERROR: ...) on stdout
            raise subprocess.CalledProcessError(done.returncode, cmd, done.stdout, done.stderr)
    return zip_path


def cmd_extension(_args=None) -> int:
    cmd_setup()
    try:
        zip_path = build_extension(ROOT / "dist")
    except subprocess.CalledProcessError as err:
        log(f"extension build failed:\n{err.stdout}{err.stderr}")
        return 1
    log(f"extension: {zip_path} ({zip_path.stat().st_size / 1e6:.2f} MB, validated)")
    print(zip_path)
    return 0


DEMO_SPEECH = ROOT / "examples" / "speech_librivox_kittens.ogg"
DEMO_DIALOGUE = ROOT / "examples" / "dialogue.toml"
DEMO_RIG = ROOT / "examples" / "genea2020_gesturer.fbx"


#: What ``build.py demo`` writes into its folder.
DEMO_FILES = ("demo.blend", "demo.mp4", "demo.bvh", "contact_sheet.png", "demo.log")


def cmd_demo(args=None) -> int:
    """The main job on the embedded default: speech + the GENEA 2020 character -> keys,
    DIR/demo.blend, a preview DIR/demo.mp4, the motion as DIR/demo.bvh and a contact sheet
    of the preview (one frame a second) as DIR/contact_sheet.png; DIR is ``--out``
    (default demo/). The character's FBX file is only read."""
    from ddcccae_core.common.errors import GestureError  # standard library only, like this file
    from ddcccae_core.common.limits import DEFAULT_QUALITY, check_quality

    try:  # checked before the folder is made; batch.py checks it again
        quality = check_quality(getattr(args, "quality", None) or DEFAULT_QUALITY)
    except GestureError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = Path(getattr(args, "out", None) or ROOT / "demo").resolve()
    if out.exists() and not out.is_dir():
        print(f"error: --out {out} is a file, not a folder", file=sys.stderr)
        return 2
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"error: --out {out}: cannot create the folder ({err.strerror or err})", file=sys.stderr)
        return 2
    if not os.access(out, os.W_OK | os.X_OK):
        print(f"error: --out {out}: the folder is not writable", file=sys.stderr)
        return 2
    cmd_setup()
    dialogue = bool(getattr(args, "dialogue", False))
    if dialogue:  # two characters taking turns (examples/dialogue.toml)
        stem = "dialogue"
        cmd = [str(venv_python(".venv")), str(ROOT / "addon" / "batch.py"), "scene", str(DEMO_DIALOGUE),
               "--out", str(out / "dialogue.blend"), "--preview", str(out / "dialogue.mp4"),
               "--quality", quality]
    else:
        stem = "demo"
        cmd = [str(venv_python(".venv")), str(ROOT / "addon" / "batch.py"), "generate",
               "--audio", str(DEMO_SPEECH), "--rig", str(DEMO_RIG), "--fps", "25",
               "--out", str(out / "demo.blend"), "--preview", str(out / "demo.mp4"),
               "--bvh", str(out / "demo.bvh"), "--quality", quality]
    log(" ".join(cmd))
    status = subprocess.run(cmd, cwd=ROOT).returncode
    if status != 0:
        return status
    sheet = out / ("dialogue_contact_sheet.png" if dialogue else "contact_sheet.png")
    status = subprocess.run(
        [str(venv_python(".venv")), "-c",
         "import sys; from ddcccae_core.study.video import contact_sheet; contact_sheet(sys.argv[1], sys.argv[2])",
         str(out / f"{stem}.mp4"), str(sheet)], cwd=ROOT).returncode
    if status == 0 and dialogue:
        log(f"demo: open {out / 'dialogue.blend'} in Blender; watch {out / 'dialogue.mp4'}; "
            f"one frame a second in {sheet}")
    elif status == 0:
        log(f"demo: open {out / 'demo.blend'} in Blender; watch {out / 'demo.mp4'}; "
            f"GENEA-compatible motion in {out / 'demo.bvh'}; one frame a second in {sheet}")
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="build.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("setup", help="create/refresh the pinned venvs and system packages")
    p_test = sub.add_parser("test", help="run every test tier")
    p_test.add_argument("--tier", action="append", choices=list(TIERS))
    p_test.add_argument("pytest_args", nargs="*", help="after --: passed to pytest")
    p_bench = sub.add_parser("bench", help="run the benchmarks in bench/")
    p_bench.add_argument("only", nargs="*", help="run only benchmarks whose name contains one of these")
    sub.add_parser("extension", help="build and validate the extension zip in dist/")
    p_demo = sub.add_parser("demo", help="the main job on the embedded speech sample and character -> demo/")
    p_demo.add_argument("--out", help="folder to write the demo files into (default: demo/)")
    p_demo.add_argument("--dialogue", action="store_true",
                        help="the two-character scene examples/dialogue.toml -> DIR/dialogue.blend, dialogue.mp4, "
                             "dialogue_contact_sheet.png")
    p_demo.add_argument("--quality", help="preview anti-aliasing: draft, standard (default) or high "
                                          "(8 samples, the look of earlier versions)")
    args = parser.parse_args(argv)
    if args.command == "setup":
        cmd_setup()
        return 0
    if args.command == "test":
        return cmd_test(args)
    if args.command == "bench":
        return cmd_bench(args)
    if args.command == "extension":
        return cmd_extension(args)
    if args.command == "demo":
        return cmd_demo(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
