"""The paper's Table 1: local CCA between stacked speech features and body motion.

``python -m ddcccae_core analyse --data DIR [--out DIR]`` runs :func:`run_analyse`: load the
corpus (:mod:`.dataset`), split off the middle 25 s of every file for validation, then for
raw waveform and MFCC features stacked over 1, 3, 5 and 7 frames compute the local CCA
(:func:`.metrics.local_cca`) with the 135-d standardised motion, on the training and the
validation parts. A *chance* column gives the same measure on the training parts with the motion
circularly shifted against the speech (by 1/4, 1/2 and 3/4 of each part), which shows how much of a value any pair of streams of that
dimension would get (see docs/metrics.md).

Rows are :class:`Stream` objects, so other feature streams (e.g. the DCCCAE / D-DCCCAE
embeddings of a trained model) become extra rows through ``run_analyse(..., extra=[...])`` or
:func:`correlation_table`.
"""

from __future__ import annotations

import csv
import io
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import dataset, metrics
from ..speech import features
from .dataset import Take
from ..common.errors import DatasetError
from ..common.files import check_output_dir, write_text

#: Stacking widths of Table 1, in frames (width W = frames t - (W-1)/2 .. t + (W-1)/2).
WIDTHS = (1, 3, 5, 7)
#: Feature kinds of Table 1 and their row labels, in the paper's order.
KIND_LABELS = {"wave": "Wave-form", "mfcc": "MFCC"}


@dataclass(frozen=True)
class Stream:
    """One row of the table: a named per-frame feature stream computed from a take part.

    label: row name (``"MFCC"``, ``"DCCCAE"``...); width: frames of context it covers;
    kind: which speech features the takes it reads must hold (``"mfcc"`` / ``"wave"``);
    fn: ``fn(take) -> (T, D)`` array frame-aligned with ``take.motion`` (T frames).
    """

    label: str
    width: int
    kind: str
    fn: Callable[[Take], np.ndarray] = field(compare=False)


@dataclass(frozen=True)
class Row:
    """Local CCA of one stream with motion: train, valid and chance (shifted) values, in [0, 1].

    Values are the mean over every local segment of every part (NaN when a split is empty);
    ``train_segments`` / ``valid_segments`` count those segments.
    """

    label: str
    width: int
    train: float
    valid: float
    chance: float
    train_segments: int
    valid_segments: int


def stacked_speech(standardiser: features.Standardiser, width: int) -> Callable[[Take], np.ndarray]:
    """Stream function: speech standardised with training statistics, stacked over ``width`` frames, flattened.

    ``(T, D)`` -> ``(T, width * D)``; ``width`` must be odd (the window is centred on frame t;
    :func:`features.stack_context` repeats the first/last frame of each part at its edges).
    """
    if width < 1 or width % 2 == 0:
        raise DatasetError(f"stacking width must be a positive odd number of frames, got {width}")

    def fn(take: Take) -> np.ndarray:
        x = standardiser.apply(take.speech)
        return features.stack_context(x, (width - 1) // 2).reshape(len(x), -1)

    return fn


def motion_matrix(take: Take, standardiser: features.Standardiser) -> np.ndarray:
    """Motion of a take part as ``(T, 135)`` float32, standardised with training statistics."""
    return standardiser.apply(take.motion.reshape(take.n_frames, -1))


#: Circular shifts of the motion against the speech for the chance column, as fractions of a part.
CHANCE_SHIFTS = (0.25, 0.5, 0.75)


def _pooled(parts: Sequence[Take], x_fn, y_fn, shifts: Sequence[float], cca_options: dict) -> np.ndarray:
    """Per-segment local CCA values of every part, concatenated.

    shifts: empty for the aligned streams; otherwise the motion is rolled by each fraction of
    the part's length against the speech (same streams, no alignment) and all values pooled.
    """
    options = dict(cca_options)
    max_dims = options.pop("max_dims", metrics.LOCAL_CCA_MAX_DIMS)
    values = []
    for part in parts:
        x = np.asarray(x_fn(part))
        y = y_fn(part)
        if x.shape[0] != y.shape[0]:
            raise DatasetError(f"{part.name}: stream gives {x.shape[0]} frames but the motion has {y.shape[0]}")
        if x.shape[0] < 3:
            continue
        # reduce once per part; the shifted copies reuse it (PCA does not depend on frame order)
        x = metrics.principal_scores(x.reshape(len(x), -1), max_dims)
        y = metrics.principal_scores(y, max_dims)
        for y_used in ([np.roll(y, int(round(f * len(y))), axis=0) for f in shifts] if shifts else [y]):
            values.append(metrics.local_cca_segments(x, y_used, max_dims=None, **options))
    return np.concatenate(values) if values else np.zeros(0)


def _mean(v: np.ndarray) -> float:
    return float(v.mean()) if v.size else math.nan


def correlation_table(train: dict[str, list[Take]], valid: dict[str, list[Take]], streams: Sequence[Stream],
                      motion_standardiser: features.Standardiser, *, progress: bool = False,
                      cca_options: dict | None = None) -> list[Row]:
    """Local CCA of every stream with the motion, on the training and validation parts.

    train / valid: take parts per speech kind (``{"mfcc": [...], "wave": [...]}``, the same
    parts in the same order for every kind). motion_standardiser: statistics of the training
    motion ``(135,)``. cca_options: keyword options of :func:`metrics.local_cca_segments`.
    Returns one :class:`Row` per stream, in order.
    """
    options = dict(cca_options or {})
    y_fn = lambda take: motion_matrix(take, motion_standardiser)  # noqa: E731
    jobs = list(streams)
    if progress:
        from tqdm import tqdm  # research tooling only
        jobs = tqdm(jobs, desc="local CCA", unit="row")
    rows = []
    for s in jobs:
        if s.kind not in train:
            raise DatasetError(f"stream {s.label!r} needs {s.kind!r} speech features, which were not loaded")
        tr = _pooled(train[s.kind], s.fn, y_fn, (), options)
        va = _pooled(valid.get(s.kind, []), s.fn, y_fn, (), options)
        ch = _pooled(train[s.kind], s.fn, y_fn, CHANCE_SHIFTS, options)
        rows.append(Row(s.label, s.width, _mean(tr), _mean(va), _mean(ch), int(tr.size), int(va.size)))
    return rows


def _fmt(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.3f}"


def format_table(rows: Sequence[Row]) -> str:
    """Table 1 as a Markdown table: Feature | Width | CCA Train | CCA Valid | Chance."""
    lines = ["| Feature | Width | CCA Train | CCA Valid | Chance (train, shifted) |",
             "|---|---:|---:|---:|---:|"]
    previous = None
    for r in rows:
        label = r.label if r.label != previous else ""
        previous = r.label
        lines.append(f"| {label} | {r.width} | {_fmt(r.train)} | {_fmt(r.valid)} | {_fmt(r.chance)} |")
    return "\n".join(lines)


def write_csv(path: Path, rows: Sequence[Row]) -> None:
    """One line per row: feature, width, cca_train, cca_valid, cca_chance, train_segments, valid_segments."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["feature", "width", "cca_train", "cca_valid", "cca_chance", "train_segments", "valid_segments"])
    for r in rows:
        w.writerow([r.label, r.width, f"{r.train:.6f}", f"{r.valid:.6f}", f"{r.chance:.6f}",
                    r.train_segments, r.valid_segments])
    write_text(path, buf.getvalue())


def _describe(data: Path, takes: list[Take], train: list[Take], valid: list[Take], options: dict) -> str:
    seg = options.get("segment", metrics.LOCAL_CCA_SEGMENT)
    dims = options.get("max_dims", metrics.LOCAL_CCA_MAX_DIMS)
    ridge = options.get("ridge", metrics.LOCAL_CCA_RIDGE)
    held_out = len(takes) - len(valid)
    return (f"Corpus `{data}`: {len(takes)} take(s), {sum(t.seconds for t in takes):.1f} s; "
            f"train {sum(t.seconds for t in train):.1f} s in {len(train)} part(s), "
            f"valid {sum(t.seconds for t in valid):.1f} s in {len(valid)} part(s)"
            + (f" ({held_out} take(s) shorter than 2 x {dataset.VALID_SECONDS:g} s kept whole in train)"
               if held_out else "")
            + f".\nLocal CCA: segments of {seg} frames ({seg / dataset.FPS:g} s), first canonical "
              f"correlation, {dims} principal components per stream, ridge {ridge:g}; "
              f"mean over segments.")


def run_analyse(data: Path, out: Path | None = None, progress: bool = True, *,
                extra: Sequence[Stream] = (), widths: Sequence[int] = WIDTHS,
                cca_options: dict | None = None, report=None) -> list[Row]:
    """Table 1 for a corpus folder: print it, and write ``table1.md`` + ``table1.csv`` into ``out``.

    data: a corpus folder (:func:`dataset.find_pairs`). extra: more rows after the speech
    features (their ``fn`` sees the same take parts, e.g. a trained model's embeddings).
    report: where notes about the corpus go (default: stderr). Returns the rows.
    DatasetError (one line from the command line) for an empty or unusable folder.
    """
    data = Path(data)
    if out is not None:
        out = check_output_dir(out)  # before the work, not after it
    note = report or (lambda msg: print(msg, file=sys.stderr))
    pairs = dataset.find_pairs(data, report=note)
    kinds = list(KIND_LABELS) + sorted({s.kind for s in extra} - set(KIND_LABELS))
    # Motion is read once; each feature kind is computed from the same audio.
    takes: dict[str, list[Take]] = {k: [] for k in kinds}
    pair_iter = pairs
    if progress:
        from tqdm import tqdm  # research tooling only
        pair_iter = tqdm(pairs, desc="loading", unit="file")
    for pair in pair_iter:
        first = dataset.load_take(pair, kind=kinds[0], report=note)
        takes[kinds[0]].append(first)
        for k in kinds[1:]:
            samples, sr = dataset.audio.load_audio(pair.audio)
            speech = np.asarray(dataset.speech_features(samples, sr, k), dtype=np.float32)
            n = min(len(speech), first.n_frames)
            takes[k].append(Take(first.name, speech[:n], first.motion[:n], fps=first.fps, kind=k))
    split = {k: dataset.split_validation(v) for k, v in takes.items()}
    train = {k: s[0] for k, s in split.items()}
    valid = {k: s[1] for k, s in split.items()}
    if not any(t.n_frames >= 3 for t in train[kinds[0]]):
        raise DatasetError(f"{data}: the takes are too short for a local CCA (need at least 3 frames)")

    motion_std = features.Standardiser.fit(np.concatenate([t.motion.reshape(t.n_frames, -1) for t in train[kinds[0]]]))
    streams = []
    for kind, label in KIND_LABELS.items():
        speech_std = features.Standardiser.fit(np.concatenate([t.speech for t in train[kind]]))
        streams += [Stream(label, w, kind, stacked_speech(speech_std, w)) for w in widths]
    streams += list(extra)
    options = dict(cca_options or {})
    rows = correlation_table(train, valid, streams, motion_std, progress=progress, cca_options=options)

    table = format_table(rows)
    description = _describe(data, takes[kinds[0]], train[kinds[0]], valid[kinds[0]], options)
    print("Table 1: local CCA between stacked speech features and body motion\n")
    print(table)
    print("\n" + description)
    if out is not None:
        write_text(out / "table1.md", "# Table 1: local CCA between stacked speech features and body motion\n\n"
                                      f"{table}\n\n{description}\n")
        write_csv(out / "table1.csv", rows)
        print(f"wrote {out / 'table1.md'} and {out / 'table1.csv'}")
    return rows
