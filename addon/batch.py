# SPDX-License-Identifier: GPL-3.0-or-later
"""Batch command line: the same work as the Gestures panel, without a user interface.

Inside Blender::

    blender -b [scene.blend] -P addon/batch.py -- generate --audio speech.wav --rig RIG --out out.blend \\
        [--preview out.mp4] [--bvh out.bvh]

With the ``bpy`` wheel from PyPI::

    .venv/bin/python addon/batch.py generate --audio speech.wav --rig RIG --out out.blend ...

Stimuli for a perceptual test (docs/stimuli.md)::

    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR [--jobs N] [--shard I/N]

``--rig`` is the name of an armature object in the open .blend, or an FBX / glTF / GLB /
BVH file to import. Without a .blend (``--blend`` or ``blender -b scene.blend``) the run
starts from an empty scene: the saved file holds only the rig, its keys and the speech. ``--audio`` becomes a sound strip of the scene (so the saved .blend and
the preview carry the speech) where the Blender build has audio support; the PyPI 4.2 wheel
has none, and there the file is read directly. On failure: exit status 1 and one line
``error: <reason>`` on stderr.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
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


def _argv() -> list[str]:
    argv = sys.argv
    return argv[argv.index("--") + 1:] if "--" in argv else argv[1:]


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 640x360, not {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="batch.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="speech -> gesture keys on a rig -> .blend (+ MP4, BVH)")
    g.add_argument("--audio", required=True, help="speech audio file (any format Blender plays)")
    g.add_argument("--rig", required=True, help="armature object name, or an FBX/glTF/GLB/BVH file")
    g.add_argument("--out", required=True, help="the .blend to write")
    g.add_argument("--preview", help="also render a preview MP4 here")
    g.add_argument("--bvh", help="also export the motion as a Trinity-skeleton BVH at 20 fps here")
    g.add_argument("--blend", help="open this .blend first (same as passing it to blender)")
    g.add_argument("--model", default="", help="model folder (default: the bundled model)")
    g.add_argument("--bone-map", default="", help="bone map preset name (default: auto-detect)")
    g.add_argument("--fps", type=float, help="scene frame rate (default: the scene's)")
    g.add_argument("--start-frame", type=float, help="first keyed frame (default: the scene start)")
    g.add_argument("--amplitude", type=float, default=1.0, help="motion scale around the mean pose")
    g.add_argument("--no-smoothing", action="store_true", help="skip the post-filter")
    g.add_argument("--bones", choices=["ALL", "ARMS", "NO_HEAD"], default="ALL")
    g.add_argument("--style", default="matched",
                   help="matched (default: motion matching on a library) or model (the model's output as it is)")
    g.add_argument("--library", default="",
                   help="motion library for --style matched: a .npz or the name of one of your libraries "
                        "(default: the bundled one)")
    g.add_argument("--variety", type=float, default=0.5, help="0..1: long continuous clips (0) to frequent cuts (1)")
    g.add_argument("--seed", type=int, default=0, help="seed of the library search (same seed, same motion)")
    g.add_argument("--resolution", type=_resolution, default=(640, 360), help="preview size, e.g. 640x360")
    g.add_argument("--engine", choices=["WORKBENCH", "EEVEE", "CYCLES"], default="WORKBENCH")
    st = sub.add_parser("stimuli", help="render every stimulus of a study plan (MUSHRA-style test)")
    st.add_argument("plan", help="study plan TOML (see presets/stimuli/example.toml)")
    st.add_argument("--out", required=True, help="study folder: jobs, key, pages and videos/")
    st.add_argument("--jobs", type=int, default=1, help="renderer processes in parallel (default 1)")
    st.add_argument("--shard", help="render only shard I of N, e.g. 2/4 (SLURM: $SLURM_ARRAY_TASK_ID/N)")
    rj = sub.add_parser("render-job", help=argparse.SUPPRESS)
    rj.add_argument("--out", required=True)
    return parser


def _import_rig(bpy, rig: str):
    path = Path(rig)
    if path.suffix.lower() in (".fbx", ".glb", ".gltf", ".bvh"):
        if not path.is_file():
            raise FileNotFoundError(f"rig file not found: {path}")
        before = set(bpy.data.objects)
        ext = path.suffix.lower()
        if ext == ".fbx":
            bpy.ops.import_scene.fbx(filepath=str(path))
        elif ext in (".glb", ".gltf"):
            bpy.ops.import_scene.gltf(filepath=str(path))
        else:
            bpy.ops.import_anim.bvh(filepath=str(path))
        new = [o for o in bpy.data.objects if o not in before and o.type == "ARMATURE"]
        if not new:
            raise ValueError(f"{path.name} holds no armature")
        return new[0]
    obj = bpy.data.objects.get(rig)
    if obj is None:
        raise ValueError(f"no object named {rig!r} in the open file, and it is not a rig file")
    return obj


def _sound_strip(bpy, compat, scene, audio: Path, frame: int):
    used = {s.channel for s in compat.sequencer_strips(scene)}
    channel = next(c for c in range(1, 129) if c not in used)
    return compat.new_sound_strip(scene, audio.stem, str(audio), channel=channel, frame_start=frame)


def cmd_generate(args) -> int:
    import bpy

    ext = load_extension()
    from importlib import import_module

    generate = import_module(f"{PACKAGE}.addon.generate")
    compat = import_module(f"{PACKAGE}.addon.compat")
    strip_audio = import_module(f"{PACKAGE}.addon.strip_audio")
    t0 = time.monotonic()
    options = generate.GenerateOptions(
        amplitude=args.amplitude, smoothing=not args.no_smoothing, bones=args.bones,
        bone_map=args.bone_map, model_dir=args.model, start_frame=args.start_frame,
        style=args.style, library=args.library, variety=args.variety, seed=args.seed)
    options.check()  # every option's type and range, before the scene is touched
    if options.style == "matched":  # a missing or corrupt library, too (kept loaded for the run)
        generate.library_files.load_library(options.library)
    if args.blend:
        bpy.ops.wm.open_mainfile(filepath=str(Path(args.blend).resolve()))
    elif not bpy.data.filepath:
        # No .blend was opened: start from an empty scene, so that Blender's factory cube,
        # camera and light never reach the saved file or the preview (they hid the character).
        bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    audio = Path(args.audio).resolve()
    if not audio.is_file():
        raise generate.AudioError(f"audio file not found: {audio}")
    armature = _import_rig(bpy, args.rig)
    if args.fps:  # after the import: Blender's FBX importer sets the scene rate to the file's
        render = import_module(f"{PACKAGE}.addon.render")
        scene.render.fps, scene.render.fps_base = render.fps_fraction(args.fps)
    start = int(args.start_frame) if args.start_frame is not None else scene.frame_start

    def progress(fraction):
        print(f"\rgenerating: {100 * fraction:5.1f} %", end="", flush=True)

    if strip_audio.has_audio_support():
        strip = _sound_strip(bpy, compat, scene, audio, start)
        job = generate.generate_gestures(bpy.context, armature=armature, strip=strip,
                                         options=options, progress=progress)
    else:
        job = generate.generate_gestures(bpy.context, armature=armature, audio_path=str(audio),
                                         options=options, progress=progress)
    print()
    first, last = job.action.frame_range
    scene.frame_start, scene.frame_end = int(first), int(round(last))
    out = Path(args.out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(out))
    print(f"wrote {out}")
    if args.bvh:
        bvh_export = import_module(f"{PACKAGE}.ddcccae_core.bvh_export")
        path = bvh_export.write_positions_bvh(args.bvh, job.positions(), fps=20.0)
        print(f"wrote {path}")
    if args.preview:
        render = import_module(f"{PACKAGE}.addon.render")
        path = render.render_preview(bpy.context, args.preview, armature=armature,
                                     resolution=args.resolution, engine=args.engine)
        print(f"wrote {path}")
    print(f"done in {time.monotonic() - t0:.1f} s")
    del ext
    return 0


def _worker_command(out: Path) -> list[str]:
    """How to start one more renderer like this one: Blender itself, or this Python with bpy."""
    import bpy

    script = str(Path(__file__).resolve())
    if bpy.app.binary_path:  # inside a Blender executable
        return [bpy.app.binary_path, "-b", "--factory-startup", "-P", script, "--",
                "render-job", "--out", str(out)]
    return [sys.executable, script, "render-job", "--out", str(out)]


def cmd_stimuli(args) -> int:
    """Render every job of a study plan (or of one shard), ``--jobs`` at a time."""
    import json
    import subprocess

    load_extension()
    from importlib import import_module

    stimuli = import_module(f"{PACKAGE}.ddcccae_core.stimuli")
    video = import_module(f"{PACKAGE}.ddcccae_core.video")
    out = Path(args.out).resolve()
    study = stimuli.write_study(args.plan, out)
    i, n = stimuli.parse_shard(args.shard) if args.shard else (1, 1)
    jobs = stimuli.shard(study.jobs, i, n)

    def done(job):
        return video.is_complete(out / job["output"], duration_s=round(job["duration_s"] * job["render"]["fps"])
                                 / job["render"]["fps"], with_audio=job["with_audio"], fps=job["render"]["fps"])

    pending = [j for j in jobs if not done(j)]
    total = len(jobs)
    print(f"stimuli: shard {i}/{n}: {total} jobs, {total - len(pending)} already complete, "
          f"{len(pending)} to render with {args.jobs} process(es)", flush=True)
    cmd = _worker_command(out)
    env = dict(os.environ)
    # Share the cores between the renderers instead of oversubscribing them: Mesa's software
    # OpenGL (llvmpipe, what Workbench uses without a GPU) starts a thread per core in every
    # process. A rate set by the user wins.
    env.setdefault("LP_NUM_THREADS", str(max(1, (os.cpu_count() or 1) // max(args.jobs, 1))))
    running: list[tuple[subprocess.Popen, dict, float]] = []
    failed: list[str] = []
    finished = total - len(pending)
    t0 = time.monotonic()
    durations: list[float] = []
    queue = list(pending)
    while queue or running:
        while queue and len(running) < args.jobs:
            job = queue.pop(0)
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True, env=env)
            proc.stdin.write(json.dumps(job))
            proc.stdin.close()
            running.append((proc, job, time.monotonic()))
        time.sleep(0.2)
        for entry in list(running):
            proc, job, started = entry
            if proc.poll() is None:
                continue
            running.remove(entry)
            stdout, stderr = proc.stdout.read(), proc.stderr.read()
            proc.stdout.close()
            proc.stderr.close()
            finished += 1
            took = time.monotonic() - started
            durations.append(took)
            if proc.returncode != 0 or not done(job):
                reason = next((line for line in reversed(stderr.splitlines()) if line.startswith("error:")),
                              stderr.strip().splitlines()[-1] if stderr.strip() else f"exit {proc.returncode}")
                failed.append(f"{job['id']}: {reason}")
            left = len(queue) + len(running)
            eta = (sum(durations) / len(durations)) * left / max(args.jobs, 1)
            print(f"[{finished}/{total}] {job['id']} {'FAILED' if failed and failed[-1].startswith(job['id']) else 'done'} "
                  f"in {took:.1f} s; about {eta:.0f} s left", flush=True)
            del stdout
    print(f"stimuli: {total - len(failed)}/{total} complete in {time.monotonic() - t0:.1f} s -> {out / 'videos'}")
    if failed:
        for line in failed:
            print(f"failed: {line}", file=sys.stderr)
        raise RuntimeError(f"{len(failed)} of {total} stimuli failed")
    return 0


def cmd_render_job(args) -> int:
    """Worker: render the one job given as JSON on stdin (started by ``stimuli``)."""
    import json

    load_extension()
    from importlib import import_module

    stimuli_render = import_module(f"{PACKAGE}.addon.stimuli_render")
    job = json.loads(sys.stdin.read())
    stimuli_render.render_job(job, Path(args.out))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(_argv() if argv is None else argv)
    try:
        return {"generate": cmd_generate, "stimuli": cmd_stimuli, "render-job": cmd_render_job}[args.command](args)
    except Exception as err:  # one line for the user; the exit status says it failed
        if os.environ.get("DDCCCAE_DEBUG"):
            raise
        message = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"error: {message}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    status = main()
    sys.stdout.flush()
    sys.stderr.flush()
    if "bpy" in sys.modules:
        os._exit(status)  # also inside `blender -b -P`, where sys.exit would not end Blender
    sys.exit(status)
