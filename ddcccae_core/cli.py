"""Command line: ``python -m ddcccae_core <command>`` (console script ``ddcccae``).

    features --kind mfcc|wave AUDIO -o OUT.npy    speech features, (T, 39) or (T, 500) float32, 20 fps
    positions MOTION.bvh -o OUT.npy               upper-body positions, (T, 45, 3) float32, 20 fps, Hips-relative
    analyse --data DIR [--out DIR] [--model DIR]  the paper's Table 1: local CCA of speech features vs motion
    train --config TOML --data DIR --out DIR      train a system (resumes OUT/checkpoint.pt); [--system mfcc|dcccae|d-dcccae]
          [--threads N] [--nproc-per-node N [--nnodes M --rdzv-endpoint HOST:PORT --rdzv-id ID]]
                                                  on several processes / nodes (torch.distributed; docs/model.md)
    export CKPT --out DIR [--metrics JSON] [--card TOML]
                                                  checkpoint -> model.json + weights.npz for the numpy runtime
    generate AUDIO [--model DIR] [--style matched|model] [--library LIB] [--variety 0..1] [--seed N]
             [--no-rest] [--pause-seconds 0.3..10] [--speech-weight 0..1] -o OUT.npy|.bvh
                                                  positions (T, 45, 3) at 20 fps, or a Trinity-skeleton BVH
    evaluate --model DIR [--model DIR ...] --data DIR [--out DIR]
                                                  the paper's Table 2, GENEA metrics, Table 1's embedding rows
    plan PLAN.toml --out DIR [--video-urls MAP.csv]
                                                  a perceptual study: jobs.json, key.json/csv, rating page, and
                                                  HEMVIP configs once the videos have links (MAP.csv: id,file,url)
    video-map STUDY --out MAP.csv                 the link map's template (id,file,url) for the rendered videos
    ratings RESULTS.json... --out DIR [--key KEY] [--test-id NAME]
                                                  Table 3 (median/mean with 0.01 CIs), pairwise Wilcoxon tests, box
                                                  plot; from rating-page files, HEMVIP sessions or HEMVIP's export
    library build BVH_OR_DIR... --out LIB.npz [--mirror] [--joint-map NAME] [--licence TEXT] [--idle BVH] [--derive-idle] [--speech]
    library build --label NAME [--style S] [--stroke SECONDS] BVH... --out VOCAB.npz
                                                  a gesture vocabulary (labelled clips) for cues
                                                  a motion library (20 fps model space) for matched generation
    library info [LIB.npz]                        a library's frames, clips, joints and sources (default: bundled)

Bad input and failures (README, docs/limits.md): every user mistake - a bad option, a
missing or malformed file, a number out of its range, an output that cannot be written -
prints one line ``error: ...`` on stderr and exits with status 2, before any output is
touched; Ctrl-C prints ``interrupted`` and exits with status 130. Outputs are written to a
temporary file and moved into place only when complete, so nothing that was there is
damaged by a failed or interrupted run.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

import numpy as np

from .common import limits
from .common.cli_parser import Parser, UsageError
from .common.errors import GestureError, LibraryError
from .common.files import check_output_dir, check_output_path, write_npy


def _output(path: str, *inputs, suffixes=(".npy",)) -> Path:
    """-o checked before any work: writable, not a folder or device, none of the inputs."""
    return check_output_path(path, what="-o", suffixes=suffixes, inputs=inputs, create_parent=True)


def _save_npy(path: str, array: np.ndarray) -> None:
    out = write_npy(path, np.ascontiguousarray(array, dtype=np.float32))
    print(f"wrote {out} {tuple(array.shape)} float32")


def cmd_features(args) -> int:
    from .speech import audio, features

    _output(args.output, args.audio)
    samples, sr = audio.load_audio(args.audio)
    if args.kind == "mfcc":
        out = features.mfcc(samples, sr)
    else:
        out = features.waveform_frames(samples, sr)
    _save_npy(args.output, out)
    return 0


def cmd_positions(args) -> int:
    from .motion import bvh

    _output(args.output, args.motion)
    motion = bvh.read_bvh(args.motion)
    _save_npy(args.output, bvh.upper_body_positions(motion, fps=args.fps))
    return 0


def cmd_analyse(args) -> int:
    from .research import analysis

    extra = []
    if args.model:
        from .research import evaluate
        from .model import runtime

        for folder in args.model:
            extra += evaluate.analysis_streams(runtime.load_model(folder))
    analysis.run_analyse(data=Path(args.data), out=Path(args.out) if args.out else None,
                         progress=not args.quiet, extra=extra)
    return 0


def cmd_train(args) -> int:
    from .research import distributed, train

    if args.nproc_per_node is None and (args.nnodes != 1 or args.rdzv_endpoint or args.rdzv_id):
        raise GestureError("--nnodes, --rdzv-endpoint and --rdzv-id start ranks: give --nproc-per-node too")
    if args.nproc_per_node is not None:  # this process is the launcher: torchrun's agent starts the ranks
        check_output_dir(args.out)
        distributed.launch(args.rank_argv, nproc_per_node=args.nproc_per_node, nnodes=args.nnodes,
                           endpoint=args.rdzv_endpoint, run_id=args.rdzv_id,
                           timeout_s=args.timeout or distributed.DEFAULT_TIMEOUT_S)
        ckpt = Path(args.out) / train.CHECKPOINT
    else:
        ckpt = train.train(args.config, args.data, args.out, system=args.system, resume=not args.restart,
                           progress=not args.quiet, threads=args.threads, device=args.device,
                           timeout_s=args.timeout, cache=args.cache, jobs=args.jobs)
        if distributed.launched() and (not distributed.is_main_rank() or distributed.under_launcher()):
            return 0  # one "wrote" line: rank 0's, or the launcher's
    print(f"wrote {ckpt}\nexport it with: python -m ddcccae_core export {ckpt} --out {Path(args.out) / 'model'}")
    return 0


def cmd_export(args) -> int:
    from .research import export

    check_output_dir(args.out)  # before the metrics, the card and the checkpoint are read
    metrics = None
    if args.metrics:
        from .common.files import read_json

        metrics = read_json(args.metrics, "metrics JSON (evaluate --out's evaluation.json)", GestureError)
        if not isinstance(metrics, dict):
            raise GestureError(f"{args.metrics}: metrics must be a JSON object (evaluate --out's "
                               f"evaluation.json), got {type(metrics).__name__}")
    card = None
    if args.card:
        from .research.train import load_card

        card = load_card(args.card)
    out = export.export_model(args.checkpoint, args.out, metrics=metrics, card=card)
    print(f"wrote {out / 'model.json'} and {out / 'weights.npz'}")
    return 0


def cmd_generate(args) -> int:
    from .speech import audio
    from .common import files
    from . import matching
    from .model import runtime

    # every option and the output path are checked before anything is loaded or computed
    if args.style not in matching.STYLES:
        raise GestureError(f"--style must be {' or '.join(matching.STYLES)}, got {args.style!r}")
    out = _output(args.output, args.audio, args.library, suffixes=(".npy", ".bvh"))
    model = runtime.load_model(args.model)
    lib = None
    if args.style == "matched":
        from .matching import library

        lib = library.load(args.library)  # None: the bundled library; LibraryError names the file
    samples, sr = audio.load_audio(args.audio)
    options = matching.MatchOptions(variety=args.variety, seed=args.seed, rest=not args.no_rest,
                                    pause_seconds=args.pause_seconds, speech_weight=args.speech_weight)
    positions = matching.generate(model, samples, sr, style=args.style, library=lib, options=options)
    if out.suffix.lower() == ".bvh":
        from .motion.bvh_export import write_positions_bvh

        write_positions_bvh(out, positions, fps=runtime.FPS)  # atomic (bvh.write_bvh)
        print(f"wrote {out} ({len(positions)} frames at 20 fps, Trinity skeleton, style {args.style})")
    else:
        files.write_npy(out, np.ascontiguousarray(positions, dtype=np.float32))
        print(f"wrote {out} {tuple(positions.shape)} float32 (style {args.style})")
    return 0


def cmd_evaluate(args) -> int:
    from .research import evaluate

    from .research import fgd, scoring

    settings = fgd.Settings(window=args.fgd_window, epochs=args.fgd_epochs).check()
    evaluate.run_evaluate([Path(m) for m in args.model or []], Path(args.data),
                          out=Path(args.out) if args.out else None, progress=not args.quiet,
                          measures=scoring.parse_measures(args.measures), motion=args.motion and Path(args.motion),
                          motion_fps=args.motion_fps, fgd_settings=settings, encoder_seeds=args.fgd_seeds,
                          encoder_dir=args.fgd_encoders and Path(args.fgd_encoders))
    return 0


def cmd_plan(args) -> int:
    from . import study

    study.write_study(args.plan, args.out, video_url=args.video_url,
                      video_urls=Path(args.video_urls) if args.video_urls else None)
    return 0


def cmd_video_map(args) -> int:
    from . import study
    from .study import hemvip

    from .study import outputs

    folder = Path(args.study)
    jobs = study.read_jobs(folder / "jobs.json")
    outputs.check_not_a_study_file(args.out, folder)
    out = check_output_path(Path(args.out), what="--out", suffixes=(".csv",), inputs=[folder / "jobs.json"])
    hemvip.write_map_template(jobs, folder, out)  # over an existing map: its filled-in links kept
    return 0


def cmd_ratings(args) -> int:
    from .research import ratings

    key = Path(args.key) if args.key else Path(args.results[0]).parent / "key.json"
    ratings.run_ratings(args.results, key_path=key, out=Path(args.out), alpha=args.alpha,
                        alpha_pairwise=args.alpha_pairwise, test_id=args.test_id)
    return 0


def cmd_library(args) -> int:
    from .matching import library

    if args.action == "info":
        print(library.describe(library.load(args.library)))
        return 0
    from .common.files import check_output_path

    if args.label or args.recipe:
        return _build_vocabulary(args)
    if args.style or args.stroke or args.root:
        raise LibraryError("--style, --stroke and --root belong to a vocabulary: give --label (or --recipe)")
    if not args.sources:
        raise LibraryError("library build: give the BVH files or folders to build from")
    files = library.find_sources(args.sources)
    out = check_output_path(args.out, what="--out", suffixes=(".npz",), inputs=files)
    lib = library.build(files, mirror=args.mirror, joint_map=args.joint_map, licence=args.licence,
                        idle=args.idle, derive=args.derive_idle, speech=args.speech)
    library.save(lib, out)
    print(f"wrote {out} ({lib.n_frames} frames = {lib.seconds:.1f} s at 20 fps, {lib.n_clips} clip(s), "
          f"{int(lib.joint_mask.sum())} of 45 joints carried)")
    return 0


def _per_file(values, n: int, what: str, default=None) -> list:
    """One value for every file, or one per file, from a repeatable option."""
    if not values:
        return [default] * n
    if len(values) == 1:
        return values * n
    if len(values) != n:
        raise LibraryError(f"{what}: give one for all {n} files or one per file, got {len(values)}")
    return list(values)


def _build_vocabulary(args) -> int:
    """``library build --label NAME FILE.bvh ...`` (a gesture vocabulary of labelled clips)
    or ``--recipe FILE.json --root DIR`` (the bundled vocabulary from its dataset)."""
    from .common.files import check_output_path
    from .matching import library
    from .matching.library import vocabulary

    if args.mirror or args.idle or args.derive_idle or args.speech:
        raise LibraryError("--mirror, --idle, --derive-idle and --speech are for motion libraries, "
                           "not for a vocabulary of labelled clips (--label)")
    if args.recipe:
        if args.label or args.sources or not args.root:
            raise LibraryError("--recipe takes --root DIR (the dataset checkout) and no BVH files or --label")
        out = check_output_path(args.out, what="--out", suffixes=(".npz",))
        lib = vocabulary.build_recipe(args.recipe, args.root)
    else:
        if not args.sources:
            raise LibraryError("--label: give the BVH files of the labelled clips")
        files = library.find_sources(args.sources)
        out = check_output_path(args.out, what="--out", suffixes=(".npz",), inputs=files)
        n = len(files)
        lib = vocabulary.build(files, labels=_per_file(args.label, n, "--label"),
                               styles=_per_file(args.style, n, "--style", "normal"),
                               strokes=_per_file(args.stroke, n, "--stroke"),
                               joint_map=args.joint_map, licence=args.licence, user=True)
    library.save(lib, out)
    clips = ", ".join(f"{s['gesture']['label']}:{s['gesture']['style']} {s['seconds']:.2f} s "
                      f"(stroke {s['gesture']['stroke'] / 20:.2f} s)" for s in lib.manifest["sources"])
    print(f"wrote {out}: a gesture vocabulary of {lib.n_clips} clip(s): {clips}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="python -m ddcccae_core", description=__doc__,
                    formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    p = sub.add_parser("features", help="speech features at 20 fps")
    p.add_argument("--kind", choices=["mfcc", "wave"], default="mfcc")
    p.add_argument("audio", help="WAV/FLAC/OGG (MP3 where libsndfile reads it)")
    p.add_argument("-o", "--output", required=True, help="output .npy")
    p.set_defaults(func=cmd_features)

    p = sub.add_parser("positions", help="upper-body joint positions from a BVH at 20 fps")
    p.add_argument("motion", help="BVH file with the Trinity/BEAT/ZEGGS joint names")
    p.add_argument("-o", "--output", required=True, help="output .npy")
    p.add_argument("--fps", type=limits.option("--fps", limits.FPS_MIN, limits.FPS_MAX), default=20.0,
                   help=f"output frame rate, {limits.FPS_MIN:g} to {limits.FPS_MAX:g} (default 20)")
    p.set_defaults(func=cmd_positions)

    p = sub.add_parser("analyse", help="Table 1: local CCA between speech features and motion")
    p.add_argument("--data", required=True, help="corpus folder (GENEA 2020 layout or WAV+BVH pairs)")
    p.add_argument("--out", help="folder for table1.md and table1.csv (default: print only)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--model", action="append",
                   help="model folder whose learnt speech embedding f(X) adds a row (DCCCAE, D-DCCCAE); repeatable")
    p.set_defaults(func=cmd_analyse)

    p = sub.add_parser("train", help="train a system: DCCCAEs, regression, post-filter")
    p.add_argument("--config", required=True, help="TOML preset, e.g. presets/train/beat_scott.toml")
    p.add_argument("--data", required=True, help="corpus folder (GENEA 2020 layout or WAV+BVH pairs)")
    p.add_argument("--out", required=True, help="folder for checkpoint.pt, loss curves and train_log.json")
    p.add_argument("--system", choices=["mfcc", "dcccae", "d-dcccae"],
                   help="override model.system (the paper's Table 2 baselines)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--threads", type=limits.option("--threads", 1, limits.MAX_THREADS, integer=True),
                   help="torch threads per rank (default: the preset's [train] threads)")
    p.add_argument("--device", choices=["cpu", "cuda"],
                   help="cpu (default; gloo between ranks) or cuda (NCCL, one GPU per rank; untested here)")
    p.add_argument("--timeout", type=limits.option("--timeout", limits.TIMEOUT_S_MIN, limits.TIMEOUT_S_MAX),
                   help="seconds the ranks wait for each other (rendezvous, every collective) before the run "
                        "stops with an error (default 600)")
    p.add_argument("--cache", metavar="DIR", help="folder for the corpus's features, computed once and "
                                                  "keyed by content (shared by every rank, run and system)")
    p.add_argument("--jobs", type=limits.option("--jobs", 1, limits.MAX_FEATURE_JOBS, integer=True), default=1,
                   help="processes computing the features of a --cache (default 1)")
    p.add_argument("--nproc-per-node", type=limits.option("--nproc-per-node", 1, limits.MAX_RANKS_PER_NODE,
                                                          integer=True),
                   help="train on N ranks on this node (torchrun's agent; or run `torchrun … -m ddcccae_core "
                        "train …` yourself)")
    p.add_argument("--nnodes", type=limits.option("--nnodes", 1, limits.MAX_NODES, integer=True), default=1,
                   help="nodes in the run, each started with the same command (needs --rdzv-endpoint)")
    p.add_argument("--rdzv-endpoint", metavar="HOST:PORT", help="the c10d rendezvous: the first node's address")
    p.add_argument("--rdzv-id", help="the run's id, the same on every node (e.g. the SLURM job id)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("export", help="checkpoint -> model folder for the numpy runtime")
    p.add_argument("checkpoint", help="checkpoint.pt written by train")
    p.add_argument("--out", required=True, help="model folder to write (model.json + weights.npz)")
    p.add_argument("--metrics", help="evaluation.json written by evaluate --out, stored in model.json")
    p.add_argument("--card", help="a preset whose [card] table replaces the checkpoint's model card")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("generate", help="speech -> upper-body motion")
    p.add_argument("audio", help="WAV/FLAC/OGG, any rate and channel count")
    p.add_argument("--model", help="model folder (default: the bundled model)")
    p.add_argument("--style", default="matched",
                   help="matched (default: motion matching on the model's prediction, real capture's "
                        "amplitude) or model (the model's output as it is)")
    p.add_argument("--library", help="motion library .npz for --style matched (default: the bundled BEAT library)")
    p.add_argument("--variety", default=0.5, type=limits.option("--variety", 0.0, 1.0),
                   help="0..1: 0 favours long continuous clips, 1 frequent cuts (default 0.5)")
    p.add_argument("--seed", default=0, type=limits.option("--seed", 0, limits.SEED_MAX, integer=True), help="0..4294967295: the same seed gives the same motion (default 0)")
    p.add_argument("--no-rest", action="store_true",
                   help="keep gesturing through pauses (default: rest in pauses, --style matched)")
    p.add_argument("--pause-seconds", default=0.7,
                   type=limits.option("--pause-seconds", limits.PAUSE_SECONDS_MIN, limits.PAUSE_SECONDS_MAX),
                   help="%g..%g: the shortest pause in which the hands settle (default 0.7)"
                        % (limits.PAUSE_SECONDS_MIN, limits.PAUSE_SECONDS_MAX))
    p.add_argument("--speech-weight", default=0.0, type=limits.option("--speech-weight", 0.0, 1.0),
                   help="0..1: share of the match cost comparing the speech with a --speech library's "
                        "own (default 0: motion only; docs/matching.md)")
    p.add_argument("-o", "--output", required=True, help="OUT.npy (positions (T, 45, 3)) or OUT.bvh")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("evaluate", help="Table 2 (MSE, local CCA), GENEA metrics, FGD, BC, L1div, Table 1 "
                                        "embedding rows, report.html")
    p.add_argument("--model", action="append", help="model folder (repeat for each system)")
    p.add_argument("--motion", help="folder of another system's BVH / .npy motion (or one sub-folder per system), "
                                    "scored against the same floor (docs/metrics.md)")
    p.add_argument("--motion-fps", default=20.0, type=limits.option("--motion-fps", limits.FPS_MIN, limits.FPS_MAX),
                   help="frame rate of --motion .npy files (resampled to 20 fps; BVH files carry their own)")
    p.add_argument("--measures", default="fgd,fgd_raw,bc,l1div",
                   help="comma-separated subset of fgd,fgd_raw,bc,l1div (or none); default all")
    p.add_argument("--fgd-window", default=30, type=limits.option("--fgd-window", limits.FGD_WINDOW_MIN,
                                                                  limits.FGD_WINDOW_MAX, integer=True),
                   help="FGD window in frames at 20 fps (even; default 30 = 1.5 s)")
    p.add_argument("--fgd-epochs", default=40, type=limits.option("--fgd-epochs", 1, limits.FGD_EPOCHS_MAX,
                                                                  integer=True),
                   help="training epochs of each FGD autoencoder (default 40)")
    p.add_argument("--fgd-seeds", default=3, type=limits.option("--fgd-seeds", limits.FGD_SEEDS_MIN,
                                                                limits.FGD_SEEDS_MAX, integer=True),
                   help="FGD autoencoder seeds (default 3; the spread over them is fgd_sd)")
    p.add_argument("--fgd-encoders", help="folder for the FGD encoders (default OUT/fgd_encoders; reused "
                                          "when the split and settings match)")
    p.add_argument("--data", required=True, help="the corpus the models were trained on")
    p.add_argument("--out", help="folder for evaluation.md and evaluation.csv (default: print only)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("plan", help="plan a MUSHRA-style study: render jobs, blinded key, participant pages")
    p.add_argument("plan", help="study plan (TOML), e.g. presets/stimuli/example.toml")
    p.add_argument("--out", required=True, help="study folder (jobs.json, key.json, key.csv, hemvip/, rating_page.html)")
    p.add_argument("--video-url", default="videos/{id}.mp4",
                   help="video location in the rating page, formatted with {id} (default videos/{id}.mp4)")
    p.add_argument("--video-urls", metavar="MAP.csv",
                   help="stimulus id -> Vimeo link (CSV id,file,url; default: the plan's [hemvip] video_urls): "
                        "the HEMVIP configs are written with these links")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("video-map", help="the template of a study's video link map (id,file,url) for its rendered videos")
    p.add_argument("study", help="study folder (jobs.json and the videos/ that batch.py stimuli rendered)")
    p.add_argument("--out", required=True, help="the map to write (.csv); fill in its url column after uploading")
    p.set_defaults(func=cmd_video_map)

    p = sub.add_parser("ratings", help="analyse ratings: Table 3, pairwise Wilcoxon tests, box plot")
    p.add_argument("results", nargs="+", help="results JSON from the rating page or HEMVIP-style sessions")
    p.add_argument("--key", help="the study's key.json (default: key.json beside the first results file)")
    p.add_argument("--test-id", help="HEMVIP's test (its folder under configs/): sessions of other tests in an "
                                     "export are ignored and counted (default: the study's name)")
    p.add_argument("--out", required=True, help="folder for table.md, table.csv, pairwise.md/.csv, boxplot.png")
    p.add_argument("--alpha", type=limits.option("--alpha", limits.ALPHA_MIN, limits.ALPHA_MAX), default=0.01,
                   help="confidence level of the CIs (default 0.01)")
    p.add_argument("--alpha-pairwise", type=limits.option("--alpha-pairwise", limits.ALPHA_MIN, limits.ALPHA_MAX),
                   default=0.05,
                   help="family-wise level of the Holm-corrected tests (default 0.05)")
    p.set_defaults(func=cmd_ratings)

    p = sub.add_parser("library", help="motion libraries for matched generation: build from BVH, info")
    lib_sub = p.add_subparsers(dest="action", required=True)
    q = lib_sub.add_parser("build", help="build a library (.npz) from BVH files and/or folders")
    q.add_argument("sources", nargs="*", metavar="BVH_OR_DIR", help="BVH files, or folders searched recursively")
    q.add_argument("--out", required=True, help="library file to write (.npz)")
    q.add_argument("--mirror", action="store_true", help="add each source's left/right mirror image")
    q.add_argument("--joint-map", help="bone-map preset name or .json file for the BVH joint names "
                                       "(default: detect from presets/bonemaps)")
    q.add_argument("--licence", default="", help="licence text stored for every source (default: the "
                                                 "first line of a LICENSE file beside the BVH, if any)")
    q.add_argument("--idle", action="append", default=[], metavar="BVH",
                   help="a source that is idle capture (standing, not gesturing), played in pauses; repeatable")
    q.add_argument("--speech", action="store_true",
                   help="store each source's speech (its audio beside it: same stem, .wav/.flac/.ogg) "
                        "for --speech-weight in generate")
    q.add_argument("--derive-idle", action="store_true",
                   help="add idle motion derived from the first source (for libraries without idle capture)")
    q.add_argument("--label", action="append", default=[], metavar="NAME",
                   help="build a gesture vocabulary for cues: each file is one labelled clip (e.g. wave-right, "
                        "bow, my-shrug); once for all files or once per file")
    q.add_argument("--style", action="append", default=[], metavar="STYLE",
                   help="with --label: the clips' style (default normal); once for all or once per file")
    q.add_argument("--stroke", action="append", default=[], type=float, metavar="SECONDS",
                   help="with --label: the stroke in seconds of the take (default: detected); once per file")
    q.add_argument("--recipe", metavar="JSON", help="build the bundled vocabulary from its recipe "
                   "(ddcccae_core/data/gestures/recipe.json) and --root")
    q.add_argument("--root", metavar="DIR", help="with --recipe: a checkout of the Bandai Namco Research Motion Dataset")
    q.set_defaults(func=cmd_library)
    q = lib_sub.add_parser("info", help="print a library's size, joints and sources")
    q.add_argument("library", nargs="?", help="library file (.npz; default: the bundled library)")
    q.set_defaults(func=cmd_library)
    return parser


#: train's options that start the ranks: the launcher keeps them, the ranks never see them.
_LAUNCH_OPTIONS = {"--nproc-per-node": True, "--nnodes": True, "--rdzv-endpoint": True, "--rdzv-id": True}


def _rank_argv(argv: list[str]) -> list[str]:
    """train's arguments for each rank: ``argv`` after ``train`` without the launch options."""
    rest = argv[argv.index("train") + 1:]
    out, skip = [], False
    for a in rest:
        if skip:
            skip = False
            continue
        name = a.split("=", 1)[0]
        if name in _LAUNCH_OPTIONS:
            skip = "=" not in a
            continue
        out.append(a)
    return out


def _write_errors_not_signals() -> None:
    # Over a file-size limit (ulimit -f) the kernel kills the writer with SIGXFSZ before the
    # temporary file can be removed; ignored, the write fails with EFBIG instead and the run
    # ends with one error line and nothing left behind.
    if hasattr(signal, "SIGXFSZ") and threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)


def _rank() -> str:
    """``rank R: `` in a process torchrun started (each rank prints its own line), else ``""``."""
    import os

    size, rank = os.environ.get("WORLD_SIZE", ""), os.environ.get("RANK", "")
    return f"rank {rank}: " if size.isdigit() and int(size) > 1 else ""


def _one_line(text: str) -> str:
    return " ".join(str(text).split()) or "unknown error"


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns the exit status (0, 2 for bad input, 130 for Ctrl-C)."""
    _write_errors_not_signals()
    try:
        args = build_parser().parse_args(argv)  # option types raise RangeError (a GestureError)
        if args.command == "train":
            args.rank_argv = _rank_argv(sys.argv[1:] if argv is None else list(argv))
        return args.func(args)
    except UsageError as err:  # argparse's mistakes: the sub-command, its message, where to look
        command = err.prog.removeprefix("python -m ddcccae_core").strip()
        print(f"error: {command + ': ' if command else ''}{err.message} (see --help)", file=sys.stderr)
    except GestureError as err:
        print(f"error: {_rank()}{_one_line(err)}", file=sys.stderr)
    except OSError as err:  # a file the checks could not foresee (vanished, I/O error, disk full)
        where = f"{err.filename}: " if err.filename else ""
        print(f"error: {where}{_one_line(err.strerror or err)}", file=sys.stderr)
    except MemoryError:
        print("error: out of memory (the input is too large for this machine; see docs/limits.md)",
              file=sys.stderr)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 2


if __name__ == "__main__":
    sys.exit(main())
