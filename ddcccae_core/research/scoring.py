"""The field's measures beside the capture: FGD (+ raw), beat consistency and L1div for every
system ``evaluate`` runs or reads from a folder, with the natural floor and a validity check.

Research tooling: imports :mod:`fgd` (torch) and librosa (through :mod:`beats`) only inside
the functions that need them. Everything is scored on the corpus's validation parts
(:func:`dataset.split_validation`): the reference of FGD is the natural validation motion, the
encoder is trained on the training parts, and the **floor** is the natural training motion
scored against that reference (the Fréchet distance is symmetric, so this is "natural
validation against natural training"). Definitions: ``docs/metrics.md``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import beats, dataset
from ..common import limits
from ..common.errors import DatasetError, RangeError
from ..motion import bvh, skeleton

#: The columns this module adds, in order (``--measures`` picks a subset).
MEASURES = ("fgd", "fgd_raw", "bc", "l1div")
#: What each evaluation row is (the ``kind`` column).
KINDS = ("natural", "model", "matched", "random", "loop", "mean")
#: "Heavy noise" of the validity check: noise with the training windows' own covariance, this
#: many times the motion's spread (variance 4x the motion's). At 1x it scored about the floor on
#: the bundled take (6.0 against 6.2; docs/metrics.md): the floor there is as far from the
#: reference as the reference with its variance doubled.
HEAVY_NOISE = 2.0
#: What the motion is, for the row tags.
REPRESENTATION = "positions: 45 upper-body joints, Hips-relative, BVH axes, corpus units (cm)"

Report = Callable[[str], None]


def parse_measures(text: str) -> tuple[str, ...]:
    """``"fgd,bc"`` -> ``("fgd", "bc")`` in MEASURES order; ``"none"`` -> (); DatasetError otherwise."""
    names = [t.strip() for t in str(text).split(",") if t.strip()]
    if names == ["none"]:
        return ()
    bad = [n for n in names if n not in MEASURES]
    if bad or not names:
        raise DatasetError(f"--measures: unknown {', '.join(bad) or 'empty list'}; choose from "
                           f"{', '.join(MEASURES)} (comma-separated) or none")
    return tuple(m for m in MEASURES if m in names)


@dataclass
class Reference:
    """What every system is scored against (built once per evaluation by :func:`prepare`).

    train: natural training-part motions ``[(T, 45, 3)]``; valid: natural validation-part
    motions; onsets: audio onset times per validation part (s from the part's start; None when
    BC is not measured); encoders: the FGD autoencoders (empty when FGD is not measured);
    variant: the BC settings (joints: those of ``beats.BEAT_JOINTS`` with beats in the natural
    validation motion).
    """

    measures: tuple[str, ...]
    train: list[np.ndarray]
    valid: list[np.ndarray]
    onsets: list[np.ndarray] | None
    encoders: list = field(default_factory=list)
    variant: beats.Variant = beats.Variant()
    settings: object = None
    floor: object = None
    check: dict = field(default_factory=dict)

    @property
    def encoder_sha256(self) -> str:
        """sha256 over the seeds' weight hashes, in seed order ('' without FGD)."""
        if not self.encoders:
            return ""
        return hashlib.sha256("".join(e.sha256 for e in self.encoders).encode()).hexdigest()


def take_onsets(data: Path, names: set[str] | None = None) -> dict[str, np.ndarray]:
    """Audio onsets (s) of every take of a corpus folder (``{take name: (K,)}``)."""
    from ..speech import audio

    out = {}
    for pair in dataset.find_pairs(data, report=lambda msg: None):
        if names is None or pair.name in names:
            samples, sr = audio.load_audio(pair.audio)
            out[pair.name] = beats.audio_onsets(samples, sr)
    return out


def part_onsets(take_onsets_s: dict[str, np.ndarray], part: dataset.Take) -> np.ndarray:
    """Onsets of a split part, in seconds from the part's first frame."""
    name = part.name.rsplit("/", 1)[0]
    o = take_onsets_s[name] - part.start / part.fps
    return o[(o >= 0) & (o <= (part.n_frames - 1) / part.fps)]


def prepare(train_parts: Sequence[dataset.Take], valid_parts: Sequence[dataset.Take], *,
            measures: Sequence[str] = MEASURES, onsets: dict[str, np.ndarray] | None = None,
            settings=None, encoder_seeds: int = 3, folder: Path | None = None,
            report: Report | None = None) -> Reference:
    """The reference, the FGD encoders (trained or reused from ``folder``) and the floor.

    train_parts / valid_parts: unmirrored parts of :func:`dataset.split_validation`.
    onsets: ``{take name: onset times}`` (:func:`take_onsets`), needed for ``bc``.
    DatasetError when the corpus has no validation part or no training part: the floor and
    the encoder need both.
    """
    note = report or (lambda msg: None)
    measures = tuple(measures)
    train = [p.motion for p in train_parts if not p.name.endswith("~mirror")]
    valid = [p.motion for p in valid_parts]
    if not valid or not train:
        raise DatasetError("the corpus has no validation part (every take is shorter than twice the "
                           f"{dataset.VALID_SECONDS:g} s validation excerpt) or no training part; FGD, BC and "
                           "L1div are scored on the validation parts against the training split")
    ref = Reference(measures, train, valid, None)
    if "bc" in measures:
        if onsets is None:
            raise DatasetError("BC needs the corpus audio (onsets)")
        ref.onsets = [part_onsets(onsets, p) for p in valid_parts]
        moving = tuple(j for j in beats.BEAT_JOINTS
                       if any(len(b) for b in _joint_beats(valid, j)))
        ref.variant = beats.Variant(joints=moving or beats.BEAT_JOINTS)
    if "fgd" in measures or "fgd_raw" in measures:
        from . import fgd

        ref.settings = (settings or fgd.Settings()).check()
        mirrored = [skeleton.mirror_positions(m).astype(np.float32) for m in train]
        ref.encoders = fgd.encoders(train, ref.settings, seeds=encoder_seeds, folder=folder,
                                    mirrored=mirrored, report=note)
        ref.floor = fgd.score(ref.encoders, valid, [train])
        ref.check = validity(ref)
    return ref


def _joint_beats(motions, joint):
    v = beats.Variant(joints=(joint,))
    return [beats.motion_beats(m, variant=v)[0] for m in motions if len(m) >= 3]


def mean_pose(ref: Reference, n_frames: int) -> np.ndarray:
    """The training split's mean pose for ``n_frames`` frames ``(n, 45, 3)``."""
    mean = np.concatenate(ref.train).mean(axis=0)
    return np.repeat(mean[None], int(n_frames), axis=0).astype(np.float32)


def validity(ref: Reference) -> dict:
    """The check run in every evaluation: the still mean pose and the natural validation
    motion with heavy noise (:func:`fgd.shaped_noise` x HEAVY_NOISE: twice the motion's spread) must both
    score a larger FGD than the natural floor. Returns the three values and ``ok``."""
    from . import fgd

    s = ref.settings
    still = fgd.score(ref.encoders, ref.valid, [[mean_pose(ref, len(m)) for m in ref.valid]], bootstrap=0,
                      raw=False).fgd
    enc = ref.encoders[0]
    clean = fgd.windows(ref.valid, enc.norm, s.window, s.scored_stride)
    noisy = clean + HEAVY_NOISE * fgd.shaped_noise(ref.train, enc.norm, s, len(clean), seed=1)
    noise = fgd.score_windows(ref.encoders, clean, noisy)
    floor = ref.floor.fgd
    return {"floor": floor, "still": still, "noise": noise, "ok": bool(still > floor and noise > floor)}


def score(ref: Reference, runs: Sequence[Sequence[np.ndarray]], *, natural: bool = False,
          aligned: bool = True) -> dict:
    """The measure columns of one system: ``runs`` = one list of validation-part motions per
    seed (the same parts as ``ref.valid``; ``natural``: the natural row, whose FGD is the floor;
    ``aligned`` False: motion not of the validation speech, so no BC).

    Returns ``{measure: mean}``, ``{measure}_sd`` over the system's seeds where it has several
    (``fgd_sd``: over the encoder seeds, always), and for FGD ``fgd_low``/``fgd_high`` (bootstrap
    interval), ``fgd_windows``, ``fgd_vs_floor`` (``worse``/``better``/``unresolved``).
    """
    out: dict = {}
    m = ref.measures
    if ("fgd" in m or "fgd_raw" in m) and ref.encoders:
        from . import fgd

        s = ref.floor if natural else fgd.score(ref.encoders, ref.valid, runs, raw="fgd_raw" in m)
        if "fgd" in m:
            out.update(fgd=s.fgd, fgd_sd=s.fgd_sd, fgd_low=s.low, fgd_high=s.high,
                       fgd_windows=f"{s.n_test} test / {s.n_reference} reference")
            if len(runs) > 1:
                out["fgd_seed_sd"] = s.run_sd
            f = ref.floor
            out["fgd_vs_floor"] = ("floor" if natural else "worse" if s.low > f.high
                                   else "better" if s.high < f.low else "unresolved")
        if "fgd_raw" in m:
            out["fgd_raw"] = s.fgd_raw
    per_run = {}
    if "bc" in m and ref.onsets is not None and aligned:
        per_run["bc"] = [beats.pooled_consistency(r, ref.onsets, variant=ref.variant) for r in runs]
    if "l1div" in m:
        per_run["l1div"] = [sum(beats.l1_diversity(p) * len(p) for p in r) / sum(len(p) for p in r) for r in runs]
    for name, values in per_run.items():
        out[name] = float(np.mean(values))
        if len(values) > 1:
            out[f"{name}_sd"] = float(np.std(values))
    return out


def add_measures(results, outputs: dict, ref: Reference, generated=()) -> None:
    """The field's measures (:func:`score`) into each of ``evaluate``'s ``SystemResult`` rows:
    values as fields, their sd in ``extra["sd"]``, the FGD interval and comparison in
    ``extra["columns"]``. outputs: ``{label: [per run: [validation-part motions]]}``."""
    loose = {g.label for g in generated if not g.aligned}
    for r in results:
        if r.label not in outputs:
            continue
        cols = score(ref, outputs[r.label], natural=r.kind == "natural", aligned=r.label not in loose)
        if not isinstance(r.extra, dict):
            r.extra = {}
        for name in MEASURES:
            if name in cols:
                setattr(r, name, cols.pop(name))
            if f"{name}_sd" in cols:
                r.extra.setdefault("sd", {})[name] = cols.pop(f"{name}_sd")
        r.extra["columns"] = cols


def json_clean(v):
    """JSON-ready copy: NaN -> None, numpy scalars -> Python numbers."""
    if isinstance(v, dict):
        return {k: json_clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_clean(x) for x in v]
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        v = v.item()
    return None if isinstance(v, float) and math.isnan(v) else v


def tags(ref: Reference, data: Path) -> dict:
    """The columns every row carries: what was scored and with which encoder."""
    out = {"dataset": str(data), "representation": REPRESENTATION, "fps": dataset.FPS}
    if ref.encoders:
        out.update(window=ref.settings.window, encoder_sha256=ref.encoder_sha256[:16])
    return out


def describe(ref: Reference) -> str:
    """The settings and the check, printed under the tables."""
    lines = []
    if ref.encoders:
        s, f, c = ref.settings, ref.floor, ref.check
        lines.append(f"FGD: windows of {s.window} frames ({s.window / dataset.FPS:g} s), stride {s.scored_stride}; "
                     f"{len(ref.encoders)} encoder seeds (sha256 {ref.encoder_sha256[:16]}), latent {s.latent}, "
                     f"trained {s.epochs} epochs on the training split{' + mirror images' if s.mirror else ''}; "
                     f"reference = natural validation motion ({f.n_reference} windows); interval = 95 % normal "
                     f"bootstrap over windows (± 1.96 sd of 200 draws).")
        lines.append(f"FGD floor (natural training motion vs the reference, {f.n_test} windows): {f.fgd:.3f} "
                     f"[{f.low:.3f}, {f.high:.3f}]. Validity check: still mean pose {c['still']:.3f}, natural + "
                     f"heavy noise {c['noise']:.3f}: " + ("both worse than the floor, as they must be."
                                                          if c["ok"] else "NOT both worse than the floor: this "
                                                          "encoder and reference cannot be trusted."))
    if ref.onsets is not None:
        lines.append(ref.variant.describe(dataset.FPS) + f"; {sum(len(o) for o in ref.onsets)} onsets.")
    if "l1div" in ref.measures:
        lines.append("L1div: mean |p - mean p| over frames, joints and axes, cm, frame-weighted over the parts.")
    return "\n".join(lines)


def _cell(row: dict, name: str, digits: int = 3) -> str:
    v = row.get(name)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    sd = row.get(f"{name}_sd")
    return f"{v:.{digits}f}" + (f" ± {sd:.{digits}f}" if sd is not None and not math.isnan(sd) else "")


def format_table(rows: Sequence[dict], measures: Sequence[str]) -> str:
    """Markdown: the field's measures per row (FGD ± encoder-seed sd, its bootstrap interval and
    window counts; BC and L1div ± sd over the system's seeds)."""
    head = ["Model", "Kind"]
    if "fgd" in measures:
        head += ["FGD", "FGD 95 % interval", "vs floor", "Windows"]
    if "fgd_raw" in measures:
        head += ["FGD raw"]
    if "bc" in measures:
        head += ["BC"]
    if "l1div" in measures:
        head += ["L1div (cm)"]
    lines = ["The field's measures on the validation parts (FGD: mean ± sd over encoder seeds; "
             "BC, L1div: ± sd over the system's seeds)", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["label"], r.get("kind", "")]
        if "fgd" in measures:
            lo, hi = r.get("fgd_low"), r.get("fgd_high")
            cells += [_cell(r, "fgd"), "n/a" if lo is None else f"[{lo:.3f}, {hi:.3f}]",
                      r.get("fgd_vs_floor", ""), r.get("fgd_windows", "")]
        if "fgd_raw" in measures:
            cells.append(_cell(r, "fgd_raw", 1))
        if "bc" in measures:
            cells.append(_cell(r, "bc"))
        if "l1div" in measures:
            cells.append(_cell(r, "l1div", 2))
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def resolution(rows: Sequence[dict]) -> str:
    """What the FGD intervals can tell apart: systems within the floor's interval, and pairs of
    systems whose intervals overlap (no ranking is printed between those)."""
    scored = [r for r in rows if r.get("fgd") is not None and r.get("fgd_low") is not None]
    if not scored:
        return ""
    unresolved = [r["label"] for r in scored if r.get("fgd_vs_floor") == "unresolved"]
    lines = []
    if unresolved:
        lines.append("The reference is too small to tell these from natural motion (their FGD interval overlaps "
                     "the floor's): " + ", ".join(unresolved) + ".")
    pairs = [(a["label"], b["label"]) for i, a in enumerate(scored) for b in scored[i + 1:]
             if a.get("kind") != "natural" and b.get("kind") != "natural"
             and not (a["fgd_high"] < b["fgd_low"] or b["fgd_high"] < a["fgd_low"])]
    if pairs:
        lines.append("FGD cannot rank these pairs (overlapping intervals): "
                     + "; ".join(f"{a} / {b}" for a, b in pairs) + ".")
    return "\n".join(lines)


# --------------------------------------------------------------------------- motion from other systems

MOTION_SUFFIXES = (".bvh", ".npy")


@dataclass
class Generated:
    """One system's files from ``--motion``: label, and per validation part the motion (or the
    whole file's motion when its name matches no take: then ``aligned`` is False)."""

    label: str
    motions: list[np.ndarray]
    aligned: bool
    notes: list[str]


def _check_npy_header(path: Path) -> None:
    """A motion ``.npy``'s header alone, before its data is read: float positions ``(T, 45, 3)``
    or ``(T, 135)``, T within :data:`limits.MAX_FRAMES`, and as many bytes as it says.
    DatasetError naming the file otherwise."""
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            shape, _fortran, dtype = read(fh)
            header = fh.tell()
    except (OSError, ValueError, SyntaxError) as err:
        raise DatasetError(f"{path}: not a readable .npy array ({err})") from None
    if dtype.hasobject or not np.issubdtype(dtype, np.floating) or len(shape) not in (2, 3) \
            or tuple(shape[1:]) not in ((45, 3), (135,)):
        raise DatasetError(f"{path}: expected float positions of shape (T, 45, 3) or (T, 135) in the model's "
                           f"joint order, got {dtype} {tuple(shape)}")
    try:
        limits.check_frames(int(shape[0]), str(path))
    except RangeError as err:
        raise DatasetError(str(err)) from None
    expected = header + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if path.stat().st_size != expected:
        raise DatasetError(f"{path}: {path.stat().st_size} bytes, but its header says {tuple(shape)} {dtype} "
                           f"({expected} bytes): truncated or padded")


def _read_motion(path: Path, fps: float) -> tuple[np.ndarray, float]:
    """``(positions (T, 45, 3) float32 at 20 fps, the file's own frame rate)``."""
    if path.suffix.lower() == ".bvh":
        b = bvh.read_bvh(path)
        return bvh.upper_body_positions(b, fps=dataset.FPS), b.fps  # resampled to 20 fps
    _check_npy_header(path)  # a header naming 10**12 frames fails here, naming the file
    try:
        a = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise DatasetError(f"{path}: not a readable .npy array ({err})") from None
    except MemoryError:
        raise DatasetError(f"{path}: out of memory reading the array") from None
    if a.ndim == 2 and a.shape[1] == 135:
        a = a.reshape(len(a), 45, 3)
    if a.ndim != 3 or a.shape[1:] != (45, 3) or not np.issubdtype(a.dtype, np.floating):
        raise DatasetError(f"{path}: expected float positions of shape (T, 45, 3) or (T, 135) in the model's "
                           f"joint order, got {a.dtype} {a.shape}")
    if not np.isfinite(a).all():
        raise DatasetError(f"{path}: non-finite value (NaN/Inf) at frame {int(np.argwhere(~np.isfinite(a))[0, 0])}")
    if abs(fps - dataset.FPS) > 1e-6:
        a = bvh.resample_positions(a.astype(np.float64), fps, dataset.FPS)
    return a.astype(np.float32), fps


def motion_files(folder: Path) -> dict[str, list[Path]]:
    """Systems in a ``--motion`` folder: its own motion files (one system named after it), or
    else one system per sub-folder holding motion files. DatasetError when there are none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"--motion: {folder} is not a folder")

    def files(d):
        return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in MOTION_SUFFIXES)

    own = files(folder)
    if own:
        return {folder.name: own}
    systems = {d.name: files(d) for d in sorted(folder.iterdir()) if d.is_dir() and not d.name.startswith(".")}
    systems = {k: v for k, v in systems.items() if v}
    if not systems:
        raise DatasetError(f"--motion: no motion files (.bvh, .npy) in {folder} or its sub-folders")
    return systems


def load_generated(folder: Path, valid_parts: Sequence[dataset.Take], takes: Sequence[dataset.Take], *,
                   fps: float = dataset.FPS, window: int = 30) -> list[Generated]:
    """Read every system of a ``--motion`` folder (BVH of the corpus's skeleton, resampled to
    20 fps; or .npy positions ``(T, 45, 3)`` at ``fps``, resampled to 20 fps).

    A file named like a take (``NAME.bvh`` for take ``NAME``) is either the whole take (its
    validation part is cut out the same way as the natural one's) or that validation part;
    other files are scored whole (FGD and L1div only: there is no speech to take onsets from).
    DatasetError for a file that is too short for one FGD window, of another skeleton, with
    NaN, or whose length fits neither the take nor its validation part.
    """
    by_take = {p.name.rsplit("/", 1)[0]: p for p in valid_parts}
    whole = {t.name: t for t in takes}
    out = []
    for label, paths in motion_files(folder).items():
        parts: dict[str, np.ndarray] = {}
        loose, notes = [], []
        for path in paths:
            m, rate = _read_motion(path, fps)  # BVHError / SkeletonError name the file
            if len(m) < window:
                raise DatasetError(f"{path}: {len(m)} frames at 20 fps, shorter than one FGD window of {window} "
                                   f"frames ({window / dataset.FPS:g} s)")
            if abs(rate - dataset.FPS) > 1e-6:
                notes.append(f"{path.name}: resampled from {rate:g} to 20 fps")
            part = by_take.get(path.stem)
            if part is None:
                loose.append(m)
                continue
            n_take, n_valid = whole[path.stem].n_frames, part.n_frames
            if abs(len(m) - n_take) <= dataset.FPS:
                parts[path.stem] = m[part.start:part.start + n_valid]
            elif abs(len(m) - n_valid) <= dataset.FPS:
                parts[path.stem] = m[:n_valid]
            else:
                raise DatasetError(f"{path}: {len(m)} frames at 20 fps fit neither take {path.stem} ({n_take}) "
                                   f"nor its validation part ({n_valid})")
            if len(parts[path.stem]) < n_valid:
                raise DatasetError(f"{path}: ends {n_valid - len(parts[path.stem])} frames before the end of the "
                                   f"validation part of {path.stem}")
        if parts and loose:
            raise DatasetError(f"--motion {label}: some files are named after corpus takes and some are not; "
                               f"score them as two systems (two sub-folders)")
        if parts:
            missing = [p.name for p in valid_parts if p.name.rsplit("/", 1)[0] not in parts]
            if missing:
                raise DatasetError(f"--motion {label}: no file for the validation part(s) {', '.join(missing)}")
            out.append(Generated(label, [parts[p.name.rsplit('/', 1)[0]] for p in valid_parts], True, notes))
        else:
            out.append(Generated(label, loose, False,
                                 notes + [f"{label}: file names match no take; scored whole, without BC"]))
    return out
