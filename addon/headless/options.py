# SPDX-License-Identifier: GPL-3.0-or-later
"""Batch command line: the same work as the Gestures panel, without a user interface.

Inside Blender::

    blender -b [scene.blend] -P addon/batch.py -- generate --audio speech.wav --rig RIG --out out.blend \\
        [--preview out.mp4] [--bvh out.bvh]

With the ``bpy`` wheel from PyPI::

    .venv/bin/python addon/batch.py generate --audio speech.wav --rig RIG --out out.blend ...

Several characters, each with its own voice (docs/blender.md, "Scenes with several speakers")::

    .venv/bin/python addon/batch.py scene SCENE.toml --out scene.blend [--preview scene.mp4]

Stimuli for a perceptual test (docs/stimuli.md)::

    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR [--jobs N] [--shard I/N]

On a SLURM cluster: write (and with --submit, submit) an array job of N tasks, one shard
each; --status lists the videos still missing (docs/stimuli.md, "On a cluster")::

    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR --slurm N [--partition P] \\
        [--time HH:MM:SS] [--cpus-per-task C] [--mem M] [--blender PATH] [--submit]
    .venv/bin/python addon/batch.py stimuli PLAN.toml --out DIR --status

``--rig`` is the name of an armature object in the open .blend, or an FBX / glTF / GLB /
BVH file to import. Without a .blend (``--blend`` or ``blender -b scene.blend``) the run
starts from an empty scene: the saved file holds only the rig, its keys and the speech.
``--audio`` becomes a sound strip of the scene (so the saved .blend and the preview carry
the speech) where the Blender build has audio support; the PyPI 4.2 wheel has none, and
there the file is read directly.

Every option and output path is checked before any work starts; outputs are written to
temporary files beside their destinations and moved into place together only when all of
them are complete, so a failed or interrupted run leaves what was there as it was. Exit
status: 0 done; 2 a mistake in the input (one line ``error: <reason>`` on stderr); 1 the work
itself failed (a stimulus that would not render; the same one line); 130 interrupted
(Ctrl-C, one line ``interrupted``; 143 for SIGTERM, ``terminated``).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass
from pathlib import Path

from ...ddcccae_core import study
from ...ddcccae_core.common import errors, files, limits
from ...ddcccae_core.common.cli_parser import Parser
from ...ddcccae_core.motion import rig_files
from ...ddcccae_core.study import slurm
from .process import import_bpy

#: Rig files ``--rig`` imports (else it names an object in the open .blend).
RIG_SUFFIXES = (".fbx", ".glb", ".gltf", ".bvh")


def _resolution(text: str) -> tuple[int, int]:
    """``--resolution WxH``: even, from :data:`limits.MIN_RESOLUTION` to
    :data:`limits.MAX_RESOLUTION` pixels each (the video encoder wants even sizes)."""
    try:
        w, h = text.lower().split("x")
        width, height = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"resolution must look like 640x360, not {text!r}") from None
    lo, hi = limits.MIN_RESOLUTION, limits.MAX_RESOLUTION
    if not (lo <= width <= hi and lo <= height <= hi) or width % 2 or height % 2:
        raise errors.RangeError(f"--resolution must be even and from {lo} to {hi} pixels each, "
                                f"got {width}x{height}")
    return width, height


def _cue(text: str):
    """``--cue GESTURE[:STYLE]@SECONDS``; its CueError reaches the command's handler as one line."""
    from ...ddcccae_core.matching import cues

    return cues.parse(text)


def build_parser() -> argparse.ArgumentParser:
    """The batch command line; every number is range-checked by its type (the ranges:
    ddcccae_core/common/limits.py), so a bad one is refused before any file is looked at."""
    parser = Parser(prog="batch.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("generate", help="speech -> gesture keys on a rig -> .blend (+ MP4, BVH)")
    g.add_argument("--audio", required=True, help="speech audio file (any format Blender plays)")
    g.add_argument("--rig", required=True, help="armature object name, or an FBX/glTF/GLB/BVH file")
    g.add_argument("--out", required=True, help="the .blend to write")
    g.add_argument("--preview", help="also render a preview MP4 here")
    g.add_argument("--bvh", help="also export the motion as a Trinity-skeleton BVH at 20 fps here")
    g.add_argument("--blend", help="open this .blend first (same as passing it to blender)")
    g.add_argument("--model", default="", help="model folder (default: the bundled model)")
    g.add_argument("--bone-map", default="", help="bone map preset name or .json file (default: auto-detect)")
    g.add_argument("--fps", type=limits.option("--fps", limits.FPS_MIN, limits.FPS_MAX, wording="batch",
                                               unit=" frames per second"),
                   help="scene frame rate, %g to %g (default: the scene's)" % (limits.FPS_MIN, limits.FPS_MAX))
    g.add_argument("--start-frame", type=limits.option("--start-frame", limits.START_FRAME_MIN,
                                                       limits.START_FRAME_MAX, wording="batch"),
                   help="first keyed frame, %d to %d (default: the scene start)"
                        % (limits.START_FRAME_MIN, limits.START_FRAME_MAX))
    g.add_argument("--amplitude", default=1.0,
                   type=limits.option("--amplitude", limits.AMPLITUDE_MIN, limits.AMPLITUDE_MAX, wording="batch"),
                   help="motion scale around the mean pose, %g to %g (default 1)"
                        % (limits.AMPLITUDE_MIN, limits.AMPLITUDE_MAX))
    g.add_argument("--no-smoothing", action="store_true", help="skip the post-filter")
    g.add_argument("--bones", choices=["ALL", "ARMS", "NO_HEAD"], default="ALL")
    g.add_argument("--style", default="matched",
                   help="matched (default: motion matching on a library) or model (the model's output as it is)")
    g.add_argument("--library", default="",
                   help="motion library for --style matched: a .npz or the name of one of your libraries "
                        "(default: the bundled one)")
    g.add_argument("--variety", type=float, default=0.5, help="0..1: long continuous clips (0) to frequent cuts (1)")
    g.add_argument("--seed", type=int, default=0, help="seed of the library search (same seed, same motion)")
    g.add_argument("--no-rest", action="store_true",
                   help="keep gesturing through pauses (default: rest in pauses, --style matched)")
    g.add_argument("--pause-seconds", type=float, default=0.7,
                   help="the shortest pause in which the hands settle, 0.3 to 10 s (default 0.7)")
    g.add_argument("--frames", help="regenerate only scene frames A-B of the rig's generated action "
                                    "(Regenerate Range; with --blend), e.g. 100-190")
    g.add_argument("--cue", action="append", default=[], type=_cue, metavar="GESTURE@SECONDS",
                   help="a gesture whose stroke lands at that time of the audio, e.g. wave@2.5, "
                        "wave-left:active@4, bow@11 (repeatable; docs/animators.md, 'Gesture cues')")
    g.add_argument("--vocabulary", default="", help="gesture vocabulary .npz for --cue (default: the bundled one "
                                                   "and your own clips)")
    g.add_argument("--keep-poses", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the poses keyed in the rig's action (default: when there are any)")
    g.add_argument("--simplify", type=limits.option("--simplify", limits.SIMPLIFY_MIN_DEG, limits.SIMPLIFY_MAX_DEG),
                   default=0.0, metavar="DEG",
                   help="fewer Bezier keys, within DEG degrees of the dense motion at every frame, "
                        "%g to %g (default 0: a key every frame)" % (limits.SIMPLIFY_MIN_DEG, limits.SIMPLIFY_MAX_DEG))
    g.add_argument("--resolution", type=_resolution, default=(640, 360),
                   help="preview size, e.g. 640x360 (even, %d to %d each)" % (limits.MIN_RESOLUTION,
                                                                             limits.MAX_RESOLUTION))
    g.add_argument("--engine", choices=study.ENGINES, default="WORKBENCH")
    g.add_argument("--quality", type=limits.check_quality, default=limits.DEFAULT_QUALITY,
                   help="preview anti-aliasing: draft (none), standard (SMAA after an unsampled render, "
                        "default), high (8 samples, the look of earlier versions) or a sample count of %s"
                        % ", ".join(map(str, limits.RENDER_SAMPLES)))
    sc = sub.add_parser("scene", help="several characters, each its own voice -> one .blend (+ MP4)")
    sc.add_argument("scene", help="scene file (TOML; see examples/dialogue.toml, docs/blender.md)")
    sc.add_argument("--out", required=True, help="the .blend to write")
    sc.add_argument("--preview", help="also render a preview MP4 of every character here")
    sc.add_argument("--resolution", type=_resolution, default=(640, 360),
                    help="preview size, e.g. 640x360 (even, %d to %d each)" % (limits.MIN_RESOLUTION,
                                                                              limits.MAX_RESOLUTION))
    sc.add_argument("--quality", type=limits.check_quality, default=limits.DEFAULT_QUALITY,
                    help="preview anti-aliasing: draft, standard (default) or high, as for generate")
    st = sub.add_parser("stimuli", help="render every stimulus of a study plan (MUSHRA-style test)")
    st.add_argument("plan", help="study plan TOML (see presets/stimuli/example.toml)")
    st.add_argument("--out", required=True, help="study folder: jobs, key, pages and videos/")
    st.add_argument("--jobs", type=limits.option("--jobs", 1, limits.MAX_JOBS, integer=True, wording="batch",
                                                 unit=" renderer processes"), default=1,
                    help="renderer processes in parallel, %d to %d (default 1)" % (1, limits.MAX_JOBS))
    st.add_argument("--shard", help="render only shard I of N, e.g. 2/4 (SLURM: $SLURM_ARRAY_TASK_ID/N)")
    st.add_argument("--slurm", type=limits.option("--slurm", 1, limits.MAX_SLURM_TASKS, integer=True),
                    metavar="N", help="render nothing here: write DIR/slurm/render.sbatch, a SLURM array of N "
                                      "tasks (1 to %d, at most the study's jobs), task I rendering shard I/N"
                                      % limits.MAX_SLURM_TASKS)
    st.add_argument("--partition", type=slurm.parse_partition, help="--slurm: the partition(s) to run on")
    st.add_argument("--time", type=slurm.parse_time,
                    help="--slurm: time limit per task, MINUTES, HH:MM:SS or D-HH:MM:SS (1 minute to 365 days)")
    st.add_argument("--cpus-per-task", type=slurm.parse_cpus, default=None,
                    help="--slurm: CPUs per task, 1 to %d (default 1); the renderer's threads"
                         % limits.MAX_CPUS_PER_TASK)
    st.add_argument("--mem", type=slurm.parse_mem, help="--slurm: memory per task, e.g. 4G (1M to 16T)")
    st.add_argument("--blender", help="--slurm: the Blender executable the tasks run "
                                      "(default: the Blender or Python running this command)")
    st.add_argument("--submit", action="store_true", help="--slurm: also submit the array with sbatch")
    st.add_argument("--status", action="store_true",
                    help="render nothing: list the study's videos that are not complete (exit 1 if any)")
    rj = sub.add_parser("render-job", help=argparse.SUPPRESS)
    rj.add_argument("--out", required=True)
    rj.add_argument("--job", required=True, help="the job as a JSON file")
    ci = sub.add_parser("check-import", help=argparse.SUPPRESS)
    ci.add_argument("--result", required=True)
    ci.add_argument("files", nargs="+")
    return parser


# ----------------------------------------------------------------------------- checks before any work


def _input_file(path, what: str, suffixes=None) -> Path:
    path = Path(path).absolute()
    if path.is_dir():
        raise errors.GestureError(f"{what} {path} is a directory, not a file")
    if not path.exists():
        raise errors.GestureError(f"{what} {path}: file not found")
    if not path.is_file():
        raise errors.GestureError(f"{what} {path} is not a regular file")
    if suffixes and path.suffix.lower() not in suffixes:
        raise errors.GestureError(f"{what} {path}: the file name must end in {' or '.join(suffixes)}")
    if not os.access(path, os.R_OK):
        raise errors.GestureError(f"{what} {path} is not readable")
    return path


def _output_file(path, what: str, suffix: str, inputs: list) -> tuple[Path, str, bool]:
    """Check an output path; (absolute path, what, whether its folder has to be made). A missing
    folder is made only after every check has passed (so a refused run creates nothing)."""
    path = Path(path).absolute()
    if path.suffix.lower() != suffix:
        raise errors.OutputError(f"{what} {path}: the file name must end in {suffix}")
    folder = path.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if folder == path.parent:
        files.check_output_path(path, what=what, suffixes=(suffix,), inputs=inputs)
        return path, what, False
    if not folder.is_dir():
        raise errors.OutputError(f"{what} {path}: {folder} is not a folder")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise errors.OutputError(f"{what} {path}: cannot make its folder in {folder} (not writable)")
    return path, what, True


@dataclass(frozen=True)
class GeneratePaths:
    """generate's files, checked: inputs that exist, outputs that can be written."""

    audio: Path
    rig_file: Path | None
    blend: Path | None
    out: Path
    preview: Path | None
    bvh: Path | None


def check_generate(args) -> GeneratePaths:
    """Every path of ``generate``, before anything is read or written (its numbers were
    checked by their option types, ``limits.option``). Raises GestureError (OutputError for
    outputs) with one line naming the option."""
    if args.frames is not None:
        limits.frame_range(args.frames)
        if args.bvh:
            raise errors.GestureError("--bvh writes the whole motion; with --frames only a range is "
                                      "generated: export the BVH from a whole generation")
    audio = _input_file(args.audio, "--audio")
    if audio.stat().st_size == 0:
        raise errors.GestureError(f"--audio {audio}: the file is empty")
    blend = _input_file(args.blend, "--blend", (".blend",)) if args.blend else None
    if blend:
        try:
            rig_files.check_blend(blend)
        except rig_files.RigFileError as err:
            raise errors.GestureError(f"--blend {err}") from None
    rig_file = None
    if Path(args.rig).suffix.lower() in RIG_SUFFIXES:
        rig_file = _input_file(args.rig, "--rig", RIG_SUFFIXES)
        try:  # a broken or hostile file never reaches Blender's importer (an FBX of random bytes
            rig_files.check_rig_file(rig_file)  # made it allocate 8 GB)
        except rig_files.RigFileError as err:
            raise errors.GestureError(f"--rig {err}") from None
    elif not args.rig.strip():
        raise errors.GestureError("--rig: give an armature object name or a rig file")
    inputs = [audio, blend, rig_file]
    if args.bone_map.lower().endswith(".json"):
        inputs.append(_input_file(args.bone_map, "--bone-map"))
    if args.library.lower().endswith(".npz"):
        inputs.append(_input_file(args.library, "--library"))
    if args.vocabulary:
        inputs.append(_input_file(args.vocabulary, "--vocabulary", (".npz",)))
    if args.model:
        model = Path(args.model).absolute()
        if not model.is_dir():
            raise errors.GestureError(f"--model {model}: not a model folder"
                                      + ("" if model.exists() else " (it does not exist)"))
        inputs += list(model.iterdir())
    out = _output_file(args.out, "--out", ".blend", inputs)
    preview = _output_file(args.preview, "--preview", ".mp4", inputs) if args.preview else None
    bvh = _output_file(args.bvh, "--bvh", ".bvh", inputs) if args.bvh else None
    for checked in (out, preview, bvh):  # everything passed: only now make missing folders
        if checked and checked[2]:
            files.check_output_path(checked[0], what=checked[1], inputs=inputs, create_parent=True)
    return GeneratePaths(audio=audio, rig_file=rig_file, blend=blend, out=out[0],
                         preview=preview[0] if preview else None, bvh=bvh[0] if bvh else None)



def check_scene(args):
    """scene's file, characters and outputs before anything is read or written:
    (scenes.Scene, out, preview or None). GestureError with one line naming the entry."""
    from ...ddcccae_core import scenes

    plan = scenes.load_scene(_input_file(args.scene, "scene", (".toml",)))
    import_bpy()  # (the options' checks need bpy) with Blender's temp folder in the run's own
    from .. import generate

    for c in plan.characters:  # the options as batch.py generate checks them, named per character
        try:
            scene_options(generate, c).check()
            if c.style == "matched":
                generate.library_files.load_library(c.library)
        except errors.GestureError as err:
            raise type(err)(f"{plan.path}: character {c.name!r}: {err}") from None
    inputs = plan.inputs()
    out = _output_file(args.out, "--out", ".blend", inputs)
    preview = _output_file(args.preview, "--preview", ".mp4", inputs) if args.preview else None
    for checked in (out, preview):
        if checked and checked[2]:
            files.check_output_path(checked[0], what=checked[1], inputs=inputs, create_parent=True)
    return plan, out[0], preview[0] if preview else None


def scene_options(generate, c):
    return generate.GenerateOptions(amplitude=c.amplitude, style=c.style, library=c.library,
                                    variety=c.variety, seed=c.seed, rest=c.rest,
                                    pause_seconds=c.pause_seconds, bone_map=c.bone_map,
                                    simplify=c.simplify, cues=tuple(c.cues),
                                    action_name=c.name)  # named after the character, strip or not


_SLURM_ONLY = ("partition", "time", "cpus_per_task", "mem", "blender", "submit")


def check_stimuli(args) -> tuple[Path, Path, int, int]:
    """stimuli's options and paths before anything is written: (plan, out, shard i, n)."""
    if args.slurm is None:
        for name in _SLURM_ONLY:
            if getattr(args, name) not in (None, False):
                raise errors.GestureError(f"--{name.replace('_', '-')} needs --slurm N")
    elif args.shard is not None:
        raise errors.GestureError("--shard and --slurm: each task of the array renders its own shard")
    if args.status and args.submit:
        raise errors.GestureError("--status and --submit: --status only reports, run it on its own")
    i, n = study.parse_shard(args.shard) if args.shard is not None else (1, 1)
    plan = _input_file(args.plan, "plan", (".toml",))
    out = Path(args.out).absolute()
    if out.exists() and not out.is_dir():
        raise errors.OutputError(f"--out {out} is a file, not a folder")
    folder = out
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise errors.OutputError(f"--out {out}: {folder} is not a writable folder")
    return plan, out, i, n
