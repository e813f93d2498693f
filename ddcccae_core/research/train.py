"""Training the D-DCCCAE system in torch on the CPU: three stages, resumable, reproducible.

Stages (paper §2-3; ``system`` picks which apply, see :mod:`ddcccae_core.research.model`):

1. ``dcccae``: the speech autoencoder (f, p) and, for d-dcccae, the motion autoencoder
   (g, q), each on 7-frame windows, minimising ``MSE(reconstruction) − λ·CCA(embedding,
   other modality's window)``. The other modality's window is a fixed data stream, so
   its side of the CCA is the window projected on its ``cca_target_dim`` leading principal
   components and whitened once over the training set (a 7×500 = 3500-dimensional
   waveform window would need a 3500×3500 covariance per batch; CCA does not change under
   an invertible linear map of a view, so only the discarded minor components are lost).
2. ``regression``: f frozen; the regression from f(X) (or the raw MFCC window for M_MFCC)
   to g(Y) with the motion decoder q fine-tuned (paper §3.1): loss
   ``MSE(q(r(f(X))), Y) + embed_weight·MSE(r(f(X)), g(Y))``; for M_MFCC / M_DCCCAE the
   regression outputs the motion window directly and the loss is ``MSE(r(·), Y)``.
3. ``postfilter``: the post-filter autoencoder learns to map the system's *own*
   overlap-added predictions on the training takes (stage 2's output, standardised) to the
   natural motion, over ``window``-frame stretches starting every ``postfilter_stride`` frames.

Everything is standardised with training-set statistics (features.Standardiser).
Windows never straddle two takes (edge-padded at take ends, as at inference). Adam with
lr 2e-4 and batch 4096 (paper); epochs per stage from the config. Determinism: one seed
for initialisation and the principal components, and the batch order of epoch e of stage s
is drawn from ``(seed, s, e)``, so a resumed run equals an uninterrupted one.

Several processes (torchrun, SLURM): :mod:`ddcccae_core.research.distributed`. Every rank
draws the same global batches and trains on its share of each; the CCA term is computed on
the global batch; only rank 0 writes the outputs. The same global batch and seed give the
one-process model within rounding (docs/model.md, "Training on a cluster"). With a cache
folder (``train --cache``) the streams are files mapped by every rank, and the arrays each
stage derives over every window (CCA targets, codes, predictions) are computed by each rank
for its part of the windows into one file of the run's scratch folder
(``CACHE/run-<hash of out>/``, removed when the run ends; docs/model.md, "Memory").

Outputs in ``out``: ``checkpoint.pt`` (plain dict of tensors and plain types; written every
``checkpoint_every`` epochs and after each stage), ``loss_<stage>.png``, ``train_log.json``.
With ``select_best`` each stage ends with the weights of its epoch of lowest validation loss
(early stopping; the validation numbers then took part in choosing the model).
"""

from __future__ import annotations

import contextlib
import copy
import ctypes
import ctypes.util
import dataclasses
import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from . import dataset, distributed
from ..speech import features
from ..common import limits
from ..common.errors import DatasetError, ModelFileError, RangeError
from ..common.files import check_output_dir, read_toml, write_text, writing
from .export import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, load_checkpoint, model_from_checkpoint
from .model import MOTION_DIM, GestureModel, ModelConfig, cca_correlation, json_ready, predict_sequence

STAGES = ("dcccae", "regression", "postfilter")
CHECKPOINT = "checkpoint.pt"


@dataclass(frozen=True)
class TrainConfig:
    """How to train (the ``[train]`` table of a preset)."""

    seed: int = 0
    threads: int = 2  # torch intra-op threads per rank (set explicitly: the default may oversubscribe)
    lr: float = 2e-4  # Adam, paper §3.1
    batch_size: int = 4096  # paper §3.1
    epochs_dcccae: int = 500
    epochs_regression: int = 500
    epochs_postfilter: int = 500
    postfilter_stride: int = 1  # frames between the starts of the post-filter's training windows
    validation_seconds: float = 25.0  # from the middle of each take (paper §3.1)
    mirror: bool = False  # add left/right mirrored copies of the training takes
    checkpoint_every: int = 50  # epochs
    select_best: bool = False  # end each stage with its lowest-validation-loss epoch's weights
    max_pca_rows: int = 20000  # windows sampled to fit the CCA targets' principal components
    device: str = "cpu"  # "cpu" (gloo between ranks) or "cuda" (NCCL; not tested on these machines)
    timeout_s: float = distributed.DEFAULT_TIMEOUT_S  # a collective waiting longer ends the run

    #: Settings of how one run executes, not of what it computes: a checkpoint resumes under
    #: other values of these (threads per rank, device, timeout) without being refused.
    RUN_SETTINGS = ("threads", "device", "timeout_s")

    def epochs(self, stage: str) -> int:
        return int(getattr(self, f"epochs_{stage}"))

    def validate(self) -> "TrainConfig":
        """Type and range of every setting (docs/limits.md); ModelFileError naming it."""
        epochs = (0, limits.MAX_EPOCHS)
        try:
            limits.check_fields(self, {
                "seed": (0, 2**63 - 1), "threads": (1, limits.MAX_THREADS), "batch_size": (1, limits.MAX_BATCH),
                "epochs_dcccae": epochs, "epochs_regression": epochs, "epochs_postfilter": epochs,
                "postfilter_stride": (1, limits.MAX_POSTFILTER_WINDOW), "validation_seconds": (0, 1e6),
                "checkpoint_every": (1, limits.MAX_EPOCHS), "max_pca_rows": (1, 10_000_000),
                "lr": (1e-9, 1.0), "timeout_s": (limits.TIMEOUT_S_MIN, limits.TIMEOUT_S_MAX)}, "[train]")
        except RangeError as err:
            raise ModelFileError(str(err)) from None
        if self.device not in ("cpu", "cuda"):
            raise ModelFileError(f"[train]: device must be 'cpu' or 'cuda', got {self.device!r}")
        return self



def load_config(path: str | Path) -> tuple[ModelConfig, TrainConfig]:
    """Read a TOML preset (``[model]``, ``[model.speech_ae]`` …, ``[train]``).

    Raises ModelFileError naming the file for unreadable TOML or unknown settings.
    """
    data = read_toml(path, "training config", ModelFileError)
    return configs_from_dict(data, source=str(path))


def load_card(path: str | Path) -> dict:
    """The optional ``[card]`` table of a preset (model-card notes copied into model.json)."""
    card = read_toml(path, "training config", ModelFileError).get("card", {})
    if not isinstance(card, dict):
        raise ModelFileError(f"{path}: [card] must be a table, got {card!r}")
    return dict(card)


def configs_from_dict(data: dict, source: str = "config") -> tuple[ModelConfig, TrainConfig]:
    unknown = sorted(set(data) - {"model", "train", "card"})
    if unknown:
        raise ModelFileError(f"{source}: unknown table(s) {', '.join(unknown)} (expected [model], [train], [card])")
    try:
        model_cfg = ModelConfig.from_dict(data.get("model", {}))
        fields = {f.name for f in dataclasses.fields(TrainConfig)}
        bad = sorted(set(data.get("train", {})) - fields)
        if bad:
            raise ModelFileError(f"unknown setting(s) in [train]: {', '.join(bad)}")
        if not isinstance(data.get("train", {}), dict):
            raise ModelFileError(f"[train] must be a table, got {data['train']!r}")
        train_cfg = TrainConfig(**data.get("train", {})).validate()
    except (ModelFileError, TypeError) as err:
        raise ModelFileError(f"{source}: {err}") from None
    return model_cfg, train_cfg


# --------------------------------------------------------------------------------------
# data


@dataclass
class Streams:
    """Concatenated standardised frames of several takes and the window indices into them.

    speech: ``(F, Dx)`` float32, motion: ``(F, 135)`` float32 (all takes end to end);
    windows: the frame indices ``(N, 7)`` of each frame's t±3 window, clamped inside its own
    take (a WindowIndex); takes: (name, first frame, n_frames) of each take.
    """

    speech: torch.Tensor
    motion: torch.Tensor
    windows: WindowIndex
    takes: list[tuple[str, int, int]]

    def speech_windows(self, rows: torch.Tensor) -> torch.Tensor:
        """``(B,)`` window rows -> ``(B, 7·Dx)``."""
        return self.speech[self.windows[rows]].reshape(len(rows), -1)

    def motion_windows(self, rows: torch.Tensor) -> torch.Tensor:
        """``(B,)`` window rows -> ``(B, 7·135)``."""
        return self.motion[self.windows[rows]].reshape(len(rows), -1)


class WindowIndex:
    """Frame indices of the windows inside each take, clamped to the take's frames, computed for
    the rows asked for (``index[rows]`` -> ``(B, size)`` int64 tensor): no ``(N, size)`` array
    is held (56 bytes per window for 7-frame windows: 242 MB per rank at 60 h).

    Window k of a take starting at frame ``s`` covers ``s - offset .. s - offset + size - 1``
    with ``s`` every ``stride`` frames (for ``offset = context`` this is features.stack_context's
    edge padding, for ``offset = 0`` the post-filter's stretches, at least one per take,
    padded at the end). Rows count the windows of all takes in order. takes: (name, first
    frame, n_frames) of each take, end to end.
    """

    def __init__(self, takes: list[tuple[str, int, int]], size: int, offset: int, stride: int = 1):
        counts = [len(range(0, n if offset else max(1, n - size + stride), stride)) for _, _, n in takes]
        self._row0 = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)  # first row of each take
        self._first = np.array([first for _, first, _ in takes], np.int64)
        self._last = np.array([n - 1 for _, _, n in takes], np.int64)
        self.size, self.offset, self.stride = int(size), int(offset), int(stride)
        self.shape = (int(self._row0[-1]), self.size)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows) -> torch.Tensor:
        r = np.asarray(rows, dtype=np.int64).reshape(-1)
        take = np.searchsorted(self._row0, r, side="right") - 1
        start = (r - self._row0[take]) * self.stride - self.offset
        idx = np.clip(start[:, None] + np.arange(self.size)[None, :], 0, self._last[take][:, None])
        return torch.from_numpy(idx + self._first[take][:, None])


def make_streams(takes: list[dataset.Take], speech_norm: features.Standardiser,
                 motion_norm: features.Standardiser, context: int) -> Streams:
    names, first = [], 0
    for t in takes:
        names.append((t.name, first, t.n_frames))
        first += t.n_frames
    speech = np.concatenate([speech_norm.apply(t.speech) for t in takes])
    motion = np.concatenate([motion_norm.apply(t.motion.reshape(t.n_frames, MOTION_DIM)) for t in takes])
    return Streams(torch.from_numpy(speech), torch.from_numpy(motion),
                   WindowIndex(names, 2 * context + 1, context), names)


def whitening_projection(data: Callable[[torch.Tensor], torch.Tensor], n: int, dim: int, seed: int,
                         max_rows: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean ``(D,)`` and projection ``(D, m)`` whitening the top-m principal components.

    data(rows) returns ``(len(rows), D)`` windows; at most ``max_rows`` random rows are
    used. Components with a singular value below 1e-6 of the largest (constant channels,
    e.g. BEAT's zeroed spine) are dropped, so m <= dim.
    """
    g = torch.Generator().manual_seed(seed)
    rows = torch.randperm(n, generator=g)[:max_rows] if n > max_rows else torch.arange(n)
    x = data(rows).double()
    mean = x.mean(dim=0)
    xc = x - mean
    q = min(dim, *xc.shape)
    torch.manual_seed(seed)  # svd_lowrank draws its random test matrix from the global RNG
    if q + 10 < min(xc.shape):
        _, s, v = torch.svd_lowrank(xc, q=q + 10, niter=4)
    else:
        _, s, v = torch.linalg.svd(xc, full_matrices=False)
        v = v.T
    keep = int((s[:q] > 1e-6 * s[0]).sum()) if s.numel() and s[0] > 0 else 0
    if keep == 0:
        raise DatasetError("the training windows are constant: no principal component to correlate with")
    proj = v[:, :keep] / s[:keep] * math.sqrt(max(len(rows) - 1, 1))
    return mean.float(), proj.float()


def chunks(n: int, size: int) -> list[tuple[int, int]]:
    """Row ranges ``[a, b)`` of ``size`` rows (the last shorter) covering ``range(n)``."""
    return [(a, min(n, a + size)) for a in range(0, n, size)]


#: Rows per chunk of the per-window arrays derived at a stage's start (the CCA targets, the
#: stage-2 codes): each chunk is computed by one call, in one process or on one rank alike.
TARGET_CHUNK, CODE_CHUNK = 8192, 4096


# --------------------------------------------------------------------------------------
# files under the cache folder


def new_npy(path: Path, shape: tuple[int, int]) -> np.memmap:
    """A new float32 ``.npy`` of ``shape``, its space reserved on disk (posix_fallocate), mapped
    for writing. Reserving first turns a full disk into an OSError here: a write through the
    map into a sparse file on a full disk would be a SIGBUS, no error line."""
    out = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=shape)
    if hasattr(os, "posix_fallocate") and path.stat().st_size:
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, path.stat().st_size)
        finally:
            os.close(fd)
    return out


def map_npy(path: Path) -> torch.Tensor:
    """A float32 ``.npy`` memory-mapped read-only (``allow_pickle=False``), as a tensor: the
    ranks of a node that map one file share its pages in the page cache."""
    import warnings

    a = np.load(path, mmap_mode="r", allow_pickle=False)
    with warnings.catch_warnings():  # torch warns that the array is not writable: it is never written
        warnings.simplefilter("ignore", UserWarning)
        return torch.from_numpy(a)


@contextlib.contextmanager
def _writing_in(folder: Path):
    """Turns an OSError while writing under ``folder`` (not writable, disk full, quota) into one
    DatasetError line naming the folder."""
    try:
        yield
    except OSError as err:
        raise DatasetError(f"cache folder {folder}: cannot write the training arrays "
                           f"({err.strerror or err}); free space there or use another --cache") from None


# --------------------------------------------------------------------------------------
# the trainer


def keep_freed_memory(limit: int = 1 << 30) -> bool:
    """Let glibc serve tensors up to ``limit`` bytes from its heap and keep freed memory.

    By default glibc gives every allocation over 32 MB its own fresh mmap() and unmaps it on
    free, so each step's 4096×3500 window batch page-faults in anew (measured: gathering a
    batch into fresh memory 2.5× slower than into reused memory; whole stage-1 steps 1.12×
    faster in separate-process runs, 0.98–1.14× in bench/bench_train.py's interleaved
    rounds, i.e. within its noise). Affects the whole process: the training process keeps
    its peak footprint.
    Returns False (and changes nothing) where glibc's mallopt is not available.
    """
    return set_malloc_thresholds(mmap=limit, trim=2 * limit)


def set_malloc_thresholds(*, mmap: int, trim: int) -> bool:
    """glibc's ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD`` (bytes), via mallopt; False
    where there is no mallopt. glibc's defaults: 32 MB (its dynamic ceiling) and 128 kB."""
    try:
        mallopt = ctypes.CDLL(ctypes.util.find_library("c")).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    return bool(mallopt(m_mmap_threshold, mmap)) and bool(mallopt(m_trim_threshold, trim))


def batches(n: int, batch_size: int, seed: int, stage: int, epoch: int) -> list[torch.Tensor]:
    """A shuffled split of ``range(n)`` into ceil(n / batch_size) nearly equal batches (each >= 2)."""
    perm = np.random.default_rng([seed, stage, epoch]).permutation(n)
    k = max(1, min(math.ceil(n / batch_size), n // 2))
    return [torch.from_numpy(p) for p in np.array_split(perm, k)]


def smallest_batch(n: int, batch_size: int) -> int:
    """Windows in the smallest batch :func:`batches` makes of ``n`` windows."""
    return n // max(1, min(math.ceil(n / batch_size), n // 2))


class _StageLoss(torch.nn.Module):
    """A stage's trained networks and its loss, as one module for DistributedDataParallel
    (which reduces the gradients of the parameters of the module it wraps, during the
    backward of what its forward returned)."""

    def __init__(self, parts: list[torch.nn.Module], loss):
        super().__init__()
        self.parts = torch.nn.ModuleList(parts)
        self.loss = loss

    def forward(self, rows: torch.Tensor) -> torch.Tensor:
        return self.loss(rows)


class Trainer:
    """Runs (or resumes) the three stages for one system and writes the outputs to ``out``."""

    def __init__(self, model_cfg: ModelConfig, train_cfg: TrainConfig, train_takes: list[dataset.Take],
                 valid_takes: list[dataset.Take], out: str | Path, *, data_info: dict | None = None,
                 card: dict | None = None, progress: bool = True, log: Callable[[str], None] = print,
                 world: distributed.World | None = None, streams_dir: str | Path | None = None):
        """streams_dir: a folder (the feature cache's) where the standardised training and
        validation streams are written once, by rank 0, and memory-mapped by every rank (the
        ranks of a node share one copy in the page cache instead of each holding the whole
        corpus), and where the per-window arrays each stage derives from the weights are
        computed sharded over the ranks, in a scratch folder of this run (:meth:`_per_window`)."""
        if not train_takes:
            raise DatasetError("no training takes")
        kinds = {t.kind for t in train_takes + valid_takes}
        if kinds != {model_cfg.speech_kind}:
            raise DatasetError(f"takes hold {sorted(kinds)} features but the model needs {model_cfg.speech_kind!r}")
        self.model_cfg, self.cfg = model_cfg.validate(), train_cfg
        self.out = Path(out)
        self.world = world or distributed.World(device=train_cfg.device)
        self.progress, self.log = progress and self.world.main, log
        self.data_info = data_info or {}
        self.card = card or {}
        torch.set_num_threads(max(1, int(train_cfg.threads)))
        keep_freed_memory()
        self.speech_norm, self.motion_norm = self._fit_standardisers(train_takes)
        c = model_cfg.context
        # run scratch (see _per_window): depends on the weights, so one folder per run, named by
        # ``out``; a killed run's leftovers are removed here, when the same run starts again
        self.scratch = None if streams_dir is None else \
            Path(streams_dir) / f"run-{hashlib.sha256(str(self.out.resolve()).encode()).hexdigest()[:16]}"
        if self.scratch is not None and self.world.main:
            with _writing_in(Path(streams_dir)):
                shutil.rmtree(self.scratch, ignore_errors=True)
                self.scratch.mkdir(parents=True)
        if streams_dir is None:
            self.train = make_streams(train_takes, self.speech_norm, self.motion_norm, c)
            self.valid = make_streams(valid_takes, self.speech_norm, self.motion_norm, c) if valid_takes else None
        else:
            self.train = self._shared_streams(train_takes, Path(streams_dir), c)
            self.valid = self._shared_streams(valid_takes, Path(streams_dir), c) if valid_takes else None
        self.train_takes, self.valid_takes = train_takes, valid_takes
        torch.manual_seed(train_cfg.seed)
        self.model = GestureModel(model_cfg).to(self.world.device)
        self.stage_index = 0
        self.epoch = 0  # epochs finished in the current stage
        self.history: dict[str, list[list[float]]] = {s: [] for s in STAGES}
        self.optimiser: torch.optim.Optimizer | None = None
        self.final_losses: dict[str, dict[str, float]] = {}
        self.timing: dict[str, dict[str, float]] = {}
        self.best: dict[str, Any] = {}  # current stage: {"valid", "epoch", "state"} (select_best)
        self._resume_optimiser: dict | None = None  # Adam state of the stage being resumed
        self.rank_timing: dict[str, list[dict[str, float]]] = {}  # stage -> one entry per rank
        # Called after each backward, before the optimiser step, with (stage, the global batch's
        # rows, the stage's module): to inspect or change the gradients (clipping, a test's
        # injected rounding error).
        self.on_gradients: Callable[[str, torch.Tensor, torch.nn.Module], None] | None = None

    def _fit_standardisers(self, takes) -> tuple[features.Standardiser, features.Standardiser]:
        """The training set's statistics, fitted by rank 0 alone, take by take
        (features.Standardiser.fit_parts: a float64 copy of one take at a time), and sent to
        the others: the same float32 values everywhere."""
        w = self.world
        if w.main:
            norms = (features.Standardiser.fit_parts(t.speech for t in takes),
                     features.Standardiser.fit_parts(t.motion.reshape(t.n_frames, MOTION_DIM) for t in takes))
            if not w.distributed:
                return norms
            flat = np.concatenate([v for n in norms for v in (n.mean, n.std)])
        else:
            flat = np.zeros(2 * (takes[0].speech.shape[1] + MOTION_DIM))
        flat = w.all_rows(flat)[0].astype(np.float32)  # float32 -> float64 -> float32: exact
        d = takes[0].speech.shape[1]
        return (features.Standardiser(flat[:d], flat[d:2 * d]),
                features.Standardiser(flat[2 * d:2 * d + MOTION_DIM], flat[2 * d + MOTION_DIM:]))

    def _shared_streams(self, takes, folder: Path, context: int) -> Streams:
        """:func:`make_streams` through one file per stream: rank 0 writes the standardised
        frames take by take (never the whole corpus in memory), the others wait, every rank
        maps them copy-on-write. Named by the statistics and the takes, so another corpus or
        split gets its own files."""
        h = hashlib.sha256(b"ddcccae-standardised-streams 1\0")
        for n in (self.speech_norm, self.motion_norm):
            h.update(n.mean.tobytes() + n.std.tobytes())
        names, first = [], 0
        for t in takes:
            names.append((t.name, first, t.n_frames))
            h.update(f"{t.name}\0{t.n_frames}\0{t.speech.shape[1]}\0".encode())
            first += t.n_frames
        entry = folder / f"streams-{h.hexdigest()[:32]}"
        if self.world.main and not (entry / "done").is_file():
            tmp = folder / f".tmp-{entry.name}-{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            try:
                with _writing_in(folder):
                    tmp.mkdir(parents=True)
                    for what, width, part in (("speech", takes[0].speech.shape[1],
                                               lambda t: self.speech_norm.apply(t.speech)),
                                              ("motion", MOTION_DIM, lambda t: self.motion_norm.apply(
                                                  t.motion.reshape(t.n_frames, MOTION_DIM)))):
                        out = new_npy(tmp / f"{what}.npy", (first, width))
                        for (_, a, n), t in zip(names, takes):
                            out[a:a + n] = part(t)
                        out.flush()
                        del out
                    (tmp / "done").write_text("")
                    try:
                        os.rename(tmp, entry)
                    except OSError:
                        if not (entry / "done").is_file():
                            raise
            finally:
                shutil.rmtree(tmp, ignore_errors=True)
        self.world.barrier()
        speech, motion = (torch.from_numpy(np.load(entry / f"{w}.npy", mmap_mode="c", allow_pickle=False))
                          for w in ("speech", "motion"))
        return Streams(speech, motion, WindowIndex(names, 2 * context + 1, context), names)

    def _per_window(self, name: str, units: list[tuple[int, int]], width: int,
                    compute: Callable[[int, int], torch.Tensor | np.ndarray]) -> torch.Tensor:
        """``(n, width)`` float32 rows derived at a stage's start (CCA targets, codes, predictions):
        rows ``[a, b)`` of each unit are ``compute(a, b)``; the units cover ``range(n)`` in order.

        Without a cache folder: computed here, in memory. With one (``self.scratch``): rank 0
        creates ``.tmp-<name>.npy`` (space reserved), each rank computes only the units whose
        middle row falls in its ``1/N`` of the rows and writes them into it (fsync), rank 0
        renames it ``<name>.npy`` once all have, and every rank maps it read-only. The units
        are the ones one process computes, so every row is the one-process row."""
        n = units[-1][1] if units else 0
        if self.scratch is None or not n:
            out = torch.empty(n, width)
            for a, b in units:
                out[a:b] = torch.as_tensor(compute(a, b))
            return out
        w, tmp, final = self.world, self.scratch / f".tmp-{name}.npy", self.scratch / f"{name}.npy"
        mine = [(a, b) for a, b in units if min(w.size - 1, (a + b) // 2 * w.size // n) == w.rank]
        with _writing_in(self.scratch):
            try:
                if w.main:
                    new_npy(tmp, (n, width))  # the header, and the space reserved for every rank's rows
                w.barrier()
                if mine:
                    # plain writes at each unit's byte offset, not through a map: a network file system
                    # then writes back the bytes written, not whole pages that straddle another
                    # rank's rows
                    with open(tmp, "r+b") as fh:
                        header = os.fstat(fh.fileno()).st_size - n * width * 4
                        for a, b in mine:
                            block = np.ascontiguousarray(np.asarray(compute(a, b), dtype=np.float32))
                            if block.shape != (b - a, width):
                                raise ValueError(f"{name}: rows {a}:{b} computed as {block.shape}")
                            fh.seek(header + a * width * 4)
                            fh.write(memoryview(block).cast("B"))
                        fh.flush()
                        os.fsync(fh.fileno())  # on disk before the others map it
                w.barrier()
                if w.main:
                    os.replace(tmp, final)  # the name of a whole array: every rank has written its part
            except BaseException:
                if w.main:
                    tmp.unlink(missing_ok=True)
                raise
        w.barrier()
        return map_npy(final)

    def _clear_scratch(self, *, remove: bool = False) -> None:
        """After a stage (the ranks past its last use of the scratch arrays): rank 0 deletes them;
        ``remove``: the run's scratch folder too (the run has ended)."""
        if self.scratch is None:
            return
        self.world.barrier()
        if self.world.main:
            if remove:
                shutil.rmtree(self.scratch, ignore_errors=True)
            else:
                for f in self.scratch.glob("*.npy"):
                    f.unlink(missing_ok=True)

    # -- checkpoints ---------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        stage = STAGES[self.stage_index] if self.stage_index < len(STAGES) else "done"
        return {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": {"model": self.model_cfg.to_dict(), "train": json_ready(dataclasses.asdict(self.cfg))},
            "state": {k: v.cpu() for k, v in self.model.state_dict().items()},
            "optimiser": self.optimiser.state_dict() if self.optimiser is not None else {},
            "normalisation": {"speech": self.speech_norm.to_dict(), "motion": self.motion_norm.to_dict()},
            "progress": {"stage": stage, "epoch": self.epoch,
                         "epochs": {s: len(self.history[s]) for s in STAGES}},
            "history": self.history, "final_losses": self.final_losses, "timing": self.timing,
            "best": self.best, "data": json_ready(self.data_info), "card": json_ready(self.card),
            "distributed": {"world_size": self.world.size, "rank_timing": self.rank_timing},
        }

    def save(self) -> Path:
        if not self.world.main:  # one writer: rank 0 (every rank holds the same weights)
            return self.out / CHECKPOINT
        self.out.mkdir(parents=True, exist_ok=True)
        with writing(self.out / CHECKPOINT) as tmp:  # never leave a half-written checkpoint
            torch.save(self.checkpoint(), tmp)
        return self.out / CHECKPOINT

    def resume(self, path: str | Path) -> None:
        """Continue from a checkpoint written by the same config and data, by any number of ranks
        (the batch order is global, so the run goes on with the same batches)."""
        ckpt = load_checkpoint(path)
        mine = self.checkpoint()
        run = TrainConfig.RUN_SETTINGS

        def model_part(config):
            return {"model": config.get("model"),
                    "train": {k: v for k, v in (config.get("train") or {}).items() if k not in run}}

        if model_part(ckpt["config"]) != model_part(mine["config"]):
            raise ModelFileError(f"{path}: written with another configuration; use a new --out folder")
        if ckpt["normalisation"] != mine["normalisation"]:
            raise ModelFileError(f"{path}: written for other training data (normalisation differs)")
        self.model = model_from_checkpoint(ckpt, path).to(self.world.device)
        stage = ckpt["progress"]["stage"]
        self.stage_index = len(STAGES) if stage == "done" else STAGES.index(stage)
        self.epoch = int(ckpt["progress"]["epoch"])
        self.history = {s: [list(map(float, row)) for row in ckpt["history"].get(s, [])] for s in STAGES}
        self.final_losses, self.timing = ckpt.get("final_losses", {}), ckpt.get("timing", {})
        self.best = ckpt.get("best", {})
        self._resume_optimiser = ckpt.get("optimiser") or None
        self.rank_timing = ckpt.get("distributed", {}).get("rank_timing", {})
        then = int(ckpt.get("distributed", {}).get("world_size", 1))
        now = self.world.size
        ranks = (f"written by {then} rank{'s' if then > 1 else ''}, resumed on {now}"
                 + (" (the same global batches: the same model within rounding)" if then != now else ""))
        if self.world.main:
            self.log(f"resuming {path}: stage {stage}, {self.epoch} epochs done; {ranks}")

    # -- stages --------------------------------------------------------------------
    def run(self) -> Path:
        """Train the remaining stages; returns the final checkpoint's path.

        With several ranks, a collective that fails (another rank died, the group timed out)
        ends the run with one DistributedError line; the last checkpoint stays as it was."""
        try:
            return self._run()
        except distributed.DistributedError:
            raise
        except (RuntimeError, ValueError) as err:
            if self.world.distributed and _is_collective_failure(err):
                raise distributed.failed(self.world, err, self.cfg.timeout_s) from None
            raise

    def check_world(self) -> None:
        """Every rank needs at least one window of every batch: DistributedError naming the
        stage and the largest usable number of ranks otherwise."""
        if not self.world.distributed:
            return
        c = self.model_cfg
        n = len(self.train.windows)
        sizes = {"dcccae": n, "regression": n}
        if c.postfilter.enabled:
            sizes["postfilter"] = len(WindowIndex(self.train.takes, c.postfilter.window, 0,
                                                   self.cfg.postfilter_stride))
        for stage, m in sizes.items():
            if not self._applies(stage) or STAGES.index(stage) < self.stage_index:
                continue
            least = smallest_batch(m, self.cfg.batch_size)
            if self.world.size > least:
                raise distributed.DistributedError(
                    f"{self.world.size} ranks but stage {stage}'s smallest batch holds {least} windows "
                    f"({m} windows in batches of up to {self.cfg.batch_size}): every rank needs a share of every "
                    f"batch; use at most {least} ranks")

    def _run(self) -> Path:
        self.check_world()
        if self.world.main:
            self.out.mkdir(parents=True, exist_ok=True)
        while self.stage_index < len(STAGES):
            stage = STAGES[self.stage_index]
            if self._applies(stage):
                self._run_stage(stage)
                self._clear_scratch()
            self.stage_index += 1
            self.epoch = 0
            self.optimiser = None
            self.best = {}
            self.save()
        self._clear_scratch(remove=True)
        if self.world.main:
            self._write_log()
        self.world.barrier()  # no rank leaves before rank 0 has written
        return self.out / CHECKPOINT

    def _applies(self, stage: str) -> bool:
        c = self.model_cfg
        if stage == "dcccae":
            return c.system != "mfcc"
        if stage == "postfilter":
            return c.postfilter.enabled
        return True

    def _run_stage(self, stage: str) -> None:
        setup = {"dcccae": self._setup_dcccae, "regression": self._setup_regression,
                 "postfilter": self._setup_postfilter}[stage]
        parts, n_train, loss_fn, valid_fn = setup()
        params = [p for part in parts for p in part.parameters()]
        module = _StageLoss(parts, loss_fn)
        step = module
        if self.world.distributed:
            from torch.nn.parallel import DistributedDataParallel

            # gradients averaged over the ranks during the backward (see distributed's docstring)
            step = DistributedDataParallel(module, device_ids=[self.world.local_rank] if self.world.device == "cuda"
                                           else None)
        world = self.world
        opt = torch.optim.Adam(params, lr=self.cfg.lr)
        if self._resume_optimiser:
            opt.load_state_dict(self._resume_optimiser)
            self._resume_optimiser = None
        self.optimiser = opt
        epochs = self.cfg.epochs(stage)
        bar = _bar(range(self.epoch, epochs), self.progress, f"{self.model_cfg.system} {stage}", epochs, self.epoch)
        t0, seen, own, wait = time.perf_counter(), 0, 0, 0.0
        for epoch in bar:
            self.model.train()
            total, count = 0.0, 0
            for rows in batches(n_train, self.cfg.batch_size, self.cfg.seed, self.stage_index, epoch):
                opt.zero_grad(set_to_none=True)
                # (this rank's share's MSE weighted by b_r/B, the global batch's −λ·CCA); distributed's
                # docstring: the backward of N·(both) here, averaged over the N ranks by DDP, is the
                # gradient of the one-process loss of the whole batch
                terms = step(rows)
                (terms.sum() * world.size if world.distributed else terms.sum()).backward()
                if self.on_gradients is not None:
                    self.on_gradients(stage, rows, module)
                opt.step()
                total += _contribution(terms, world.size) * len(rows)
                count += len(rows)
                own += len(world.share(rows))
            seen += count
            self.model.eval()
            with torch.no_grad():
                valid = _contribution(valid_fn(), world.size) if valid_fn is not None else float("nan")
            if world.distributed:
                tw = time.perf_counter()  # the epoch's sums; waiting here is the ranks' imbalance
                total, valid = (float(v) for v in world.all_sum([total, valid]))
                wait += time.perf_counter() - tw
            self.history[stage].append([epoch + 1, total / count, valid])
            self.epoch = epoch + 1
            if self.cfg.select_best and math.isfinite(valid) and valid < self.best.get("valid", math.inf):
                self.best = {"valid": valid, "epoch": self.epoch,
                             "state": {k: v.detach().clone() for k, v in self.model.state_dict().items()}}
            if hasattr(bar, "set_postfix"):
                bar.set_postfix(train=f"{total / count:.4f}", valid=f"{valid:.4f}")
            if self.epoch % max(1, self.cfg.checkpoint_every) == 0 and self.epoch < epochs:
                self.save()
        elapsed = time.perf_counter() - t0
        if seen:
            self.timing[stage] = {"seconds": elapsed, "windows_per_second": seen / max(elapsed, 1e-9)}
            rows = world.all_rows([elapsed, own, wait, _peak_rss_mb(), _private_mb()])
            self.rank_timing[stage] = [{"rank": r, "seconds": float(e), "windows": int(w),
                                        "windows_per_second": float(w) / max(float(e), 1e-9),
                                        "epoch_sum_wait_seconds": float(x), "peak_rss_mb": float(mb),
                                        "private_mb": float(pm)}
                                       for r, (e, w, x, mb, pm) in enumerate(rows)]
        last = self.history[stage][-1] if self.history[stage] else [0, float("nan"), float("nan")]
        self.final_losses[stage] = {"train": last[1], "valid": last[2], "epoch": last[0]}
        if self.cfg.select_best and self.best:
            # Validation picks the epoch: the held-out numbers are then selection, not test, numbers.
            self.model.load_state_dict(self.best["state"])
            row = self.history[stage][self.best["epoch"] - 1]
            self.final_losses[stage] = {"train": row[1], "valid": row[2], "epoch": row[0]}
        self.model.eval()
        if world.main:
            plot_losses(self.history[stage], stage, self.model_cfg.system, self.out / f"loss_{stage}.png")

    # stage 1 ------------------------------------------------------------------------
    def _targets(self) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Stage 1's CCA partners of every training and validation window: ``{"speech": (n, m),
        "motion": (n, m')}`` (motion for d-dcccae), the other modality's window whitened on its
        leading components (fitted on the training windows)."""
        c, cfg = self.model_cfg, self.cfg
        tr, va = self.train, self.valid
        n = len(tr.windows)

        def project(name, streams, data, mean, proj):
            """``(n, m)``: every window of ``streams`` minus ``mean`` times ``proj``."""
            return self._per_window(name, chunks(len(streams.windows), TARGET_CHUNK), proj.shape[1],
                                    lambda a, b: (data(torch.arange(a, b)) - mean) @ proj)

        sy_mean, sy_proj = whitening_projection(tr.motion_windows, n, c.speech_ae.cca_target_dim, cfg.seed,
                                                cfg.max_pca_rows)
        targets = {"speech": project("targets-speech", tr, tr.motion_windows, sy_mean, sy_proj)}
        valid_targets = {"speech": project("targets-speech-valid", va, va.motion_windows, sy_mean, sy_proj)} \
            if va else {}
        if c.system == "d-dcccae":
            sx_mean, sx_proj = whitening_projection(tr.speech_windows, n, c.motion_ae.cca_target_dim,
                                                    cfg.seed + 1, cfg.max_pca_rows)
            targets["motion"] = project("targets-motion", tr, tr.speech_windows, sx_mean, sx_proj)
            if va:
                valid_targets["motion"] = project("targets-motion-valid", va, va.speech_windows, sx_mean, sx_proj)
        return targets, valid_targets

    def _setup_dcccae(self):
        m, c = self.model, self.model_cfg
        tr, va = self.train, self.valid
        n = len(tr.windows)
        targets, valid_targets = self._targets()
        parts = [m.speech_ae] + ([m.motion_ae] if c.system == "d-dcccae" else [])
        world, dev = self.world, self.world.device
        both = c.system == "d-dcccae"

        def loss_on(streams, tg, rows):
            """This rank's terms of the global batch ``rows``' loss (see :meth:`Trainer._run_stage`):
            ``(2,)`` = (its share's MSE weighted by the share's size, −λ·CCA of the global batch's
            codes, gathered with one all_gather for both autoencoders)."""
            own, n = world.share(rows), len(rows)
            x = streams.speech_windows(own).to(dev)
            codes = [m.speech_ae.encoder(x)]
            if both:
                y = streams.motion_windows(own).to(dev)
                codes.append(m.motion_ae.encoder(y))
            a, b = c.speech_ae, c.motion_ae
            if world.size == 1:
                full = codes
            else:
                gathered = world.gather_rows(torch.cat(codes, dim=1), n)
                full = [gathered[:, :a.embed], gathered[:, a.embed:]][:len(codes)]
            w = 1 if world.size == 1 else len(own) / n  # 1 for one process: the same sums as ever

            def mse(ae, h, v):
                return w * ae.decoder.mse(h, v) if len(own) else x.new_zeros(())

            recon = mse(m.speech_ae, codes[0], x)
            corr = -a.cca_weight * cca_correlation(full[0], tg["speech"][rows].to(dev), a.cca_ridge)
            if both:
                recon = recon + mse(m.motion_ae, codes[1], y)
                corr = corr - b.cca_weight * cca_correlation(full[1], tg["motion"][rows].to(dev), b.cca_ridge)
            return torch.stack([recon, corr])

        valid_fn = (lambda: loss_on(va, valid_targets, torch.arange(len(va.windows)))) if va and len(va.windows) > 1 else None
        return parts, n, lambda rows: loss_on(tr, targets, rows), valid_fn

    # stage 2 ------------------------------------------------------------------------
    @torch.no_grad()
    def _codes(self, streams: Streams, name: str) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Frozen inputs ``(n, r_in)`` and embedding targets ``(n, embed)`` (d-dcccae; else None)
        of the regression for every window, in chunks of CODE_CHUNK windows."""
        m, c = self.model, self.model_cfg
        units, dev = chunks(len(streams.windows), CODE_CHUNK), self.world.device
        width = streams.windows.shape[1] * streams.speech.shape[1] if c.system == "mfcc" else c.speech_ae.embed
        x = self._per_window(f"codes-{name}", units, width,
                             lambda a, b: m.speech_code(streams.speech_windows(torch.arange(a, b)).to(dev)).cpu())
        if c.system != "d-dcccae":
            return x, None
        return x, self._per_window(f"motion-codes-{name}", units, c.motion_ae.embed,
                                   lambda a, b: m.motion_ae.encoder(streams.motion_windows(torch.arange(a, b))
                                                                    .to(dev)).cpu())

    def _setup_regression(self):
        m, c = self.model, self.model_cfg
        tr, va = self.train, self.valid
        code, g = self._codes(tr, "train")
        vcode, vg = self._codes(va, "valid") if va else (None, None)
        parts = [m.regression]
        if c.system == "d-dcccae":
            parts.append(m.motion_ae.decoder)  # fine-tuned (paper §3.1)
        world, dev = self.world, self.world.device

        def loss_on(streams, code, g, rows):
            """This rank's share's MSE, weighted by the share's part of the global batch."""
            own, n = world.share(rows), len(rows)
            if not len(own):
                return code.new_zeros(2)
            y = streams.motion_windows(own).to(dev)
            if c.system != "d-dcccae":
                loss = m.regression.mse(code[own].to(dev), y)
            else:
                pred = m.regression(code[own].to(dev))
                loss = m.motion_ae.decoder.mse(pred, y) + c.regression.embed_weight * F.mse_loss(pred, g[own].to(dev))
            return torch.stack([loss if world.size == 1 else len(own) / n * loss, loss.new_zeros(())])

        valid_fn = (lambda: loss_on(va, vcode, vg, torch.arange(len(va.windows)))) if va else None
        return parts, len(tr.windows), lambda rows: loss_on(tr, code, g, rows), valid_fn

    # stage 3 ------------------------------------------------------------------------
    def _predictions(self, streams: Streams, name: str) -> torch.Tensor:
        """Stage-2 output for every take of ``streams``, overlap-added: ``(F, 135)`` standardised
        (one take per call, on one rank)."""
        model = self.model if self.world.device == "cpu" else copy.deepcopy(self.model).cpu()
        return self._per_window(f"predictions-{name}", [(first, first + n) for _, first, n in streams.takes],
                                MOTION_DIM, lambda a, b: predict_sequence(model, streams.speech[a:b].numpy(),
                                                                          postfilter=False))

    def _setup_postfilter(self):
        m, p = self.model, self.model_cfg.postfilter
        tr, va = self.train, self.valid
        pred = self._predictions(tr, "train")
        idx = WindowIndex(tr.takes, p.window, 0, self.cfg.postfilter_stride)
        if va:
            vpred = self._predictions(va, "valid")
            vidx = WindowIndex(va.takes, p.window, 0, p.hop)

        world, dev = self.world, self.world.device

        def loss_on(pred, motion, idx, rows):
            own, n = world.share(rows), len(rows)
            if not len(own):
                return pred.new_zeros(2)
            x = pred[idx[own]].reshape(len(own), -1).to(dev)
            y = motion[idx[own]].reshape(len(own), -1).to(dev)
            pf = m.postfilter  # MSE(filter_windows(x), y); residual: filter_windows(x) = x + AE(x)
            loss = pf.decoder.mse(pf.encoder(x), y - x if self.model_cfg.postfilter.residual else y)
            return torch.stack([loss if world.size == 1 else len(own) / n * loss, loss.new_zeros(())])

        valid_fn = (lambda: loss_on(vpred, va.motion, vidx, torch.arange(len(vidx)))) if va else None
        return [m.postfilter], len(idx), lambda rows: loss_on(pred, tr.motion, idx, rows), valid_fn

    def _write_log(self) -> None:
        log = {"system": self.model_cfg.system, "final_losses": self.final_losses, "timing": self.timing,
               "epochs": {s: len(self.history[s]) for s in STAGES}, "data": self.data_info,
               "train_frames": int(len(self.train.motion)),
               "valid_frames": int(len(self.valid.motion)) if self.valid else 0,
               # several ranks (research/distributed.py): how many, and each rank's share and pace
               "world_size": self.world.size, "rank_timing": self.rank_timing}
        write_text(self.out / "train_log.json", json.dumps(json_ready(log), indent=1) + "\n")


def _peak_rss_mb() -> float:
    """This process's peak resident memory so far (MB; shared mapped pages it touched included)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kB


def _private_mb() -> float:
    """This process's memory that no other process shares, now (MB; Linux smaps_rollup's
    Private_Clean + Private_Dirty; NaN where there is no such file). Pages of a memory-mapped
    stream that other ranks read too are shared, not private."""
    try:
        text = Path("/proc/self/smaps_rollup").read_text()
    except OSError:
        return float("nan")
    kb = sum(int(line.split()[1]) for line in text.splitlines() if line.startswith(("Private_Clean:", "Private_Dirty:")))
    return kb / 1024


def _contribution(terms: torch.Tensor, size: int) -> float:
    """A rank's part of the global loss from its ``(2,)`` terms: the batch statistic counted
    once over the ``size`` ranks (for one process, the loss itself)."""
    terms = terms.detach()
    return float(terms[0] + terms[1]) if size == 1 else float(terms[0] + terms[1] / size)


def _is_collective_failure(err: BaseException) -> bool:
    """A torch.distributed collective that failed because a peer went away or timed out
    (gloo: "Connection closed by peer", "Timed out waiting …"; NCCL: "Watchdog caught …")."""
    if isinstance(err, getattr(torch.distributed, "DistError", ())):
        return True
    text = str(err).lower()
    return any(k in text for k in ("gloo", "connection closed", "connection reset", "timed out", "timeout",
                                   "nccl", "broken pipe", "process group"))


def _bar(it, enabled: bool, desc: str, total: int, initial: int):
    if not enabled:
        return it
    from tqdm import tqdm
    return tqdm(it, desc=desc, total=total, initial=initial, unit="epoch", leave=True)


def plot_losses(history: list[list[float]], stage: str, system: str, path: Path) -> None:
    """Loss curve PNG: training and validation loss per epoch of one stage."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = np.asarray(history, dtype=np.float64).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
    ax.plot(h[:, 0], h[:, 1], label="train")
    if np.isfinite(h[:, 2]).any():
        ax.plot(h[:, 0], h[:, 2], label="validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss" + (" (MSE − λ·CCA)" if stage == "dcccae" else " (MSE, standardised)"))
    ax.set_title(f"{system}: {stage}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    try:
        with writing(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)


# --------------------------------------------------------------------------------------
# entry point



def _trained_on(take, validation_seconds: float) -> dict:
    """One take's entry of the training manifest: the seconds trained on and held out
    (the split of ``dataset.split_take``, as ``runtime.split_ranges`` gives it)."""
    from ..model.runtime import split_ranges

    train, valid = split_ranges(take.n_frames, validation_seconds, take.fps)
    return {"name": take.name, "frames": int(take.n_frames),
            "train_s": [[round(a / take.fps, 6), round(b / take.fps, 6)] for a, b in train],
            "valid_s": [[round(a / take.fps, 6), round(b / take.fps, 6)] for a, b in valid]}


def train(config: str | Path | tuple[ModelConfig, TrainConfig], data: str | Path, out: str | Path, *,
          system: str | None = None, resume: bool = True, progress: bool = True,
          log: Callable[[str], None] = print, threads: int | None = None, device: str | None = None,
          timeout_s: float | None = None, cache: str | Path | None = None, jobs: int = 1) -> Path:
    """Train one system on a corpus folder (GENEA 2020 layout or WAV+BVH pairs).

    config: a TOML preset path (or the two configs); system overrides ``model.system``
    (for "mfcc" also ``speech_kind``). resume: continue ``out/checkpoint.pt`` if present.
    threads, device, timeout_s override the preset's ``[train]`` values (per rank).
    cache: a folder for the corpus's features (:mod:`feature_cache`: computed once by ``jobs``
    processes, keyed by content, read memory-mapped; with several ranks rank 0 fills it first).
    Started by torchrun (``WORLD_SIZE`` > 1), this process is one rank of a distributed run
    (:mod:`distributed`); otherwise it trains alone.
    Returns the checkpoint path; export it with :func:`ddcccae_core.research.export.export_model`.
    """
    check_output_dir(out)  # before the corpus is read and the stages run
    model_cfg, train_cfg = load_config(config) if isinstance(config, (str, Path)) else config
    overrides = {k: v for k, v in (("threads", threads), ("device", device), ("timeout_s", timeout_s)) if v is not None}
    train_cfg = dataclasses.replace(train_cfg, **overrides).validate()
    card = load_card(config) if isinstance(config, (str, Path)) else {}
    if system is not None:
        model_cfg = dataclasses.replace(model_cfg, system=system,
                                        speech_kind="mfcc" if system == "mfcc" else model_cfg.speech_kind)
    model_cfg = model_cfg.validate()
    world = distributed.start(device=train_cfg.device, timeout_s=train_cfg.timeout_s)
    try:
        return _train(model_cfg, train_cfg, card, data, out, resume, progress, log, world, cache, jobs)
    except (RuntimeError, ValueError) as err:  # a barrier before the trainer's own loop
        if world.distributed and _is_collective_failure(err):
            raise distributed.failed(world, err, train_cfg.timeout_s) from None
        raise
    finally:
        distributed.stop(world)


def _train(model_cfg, train_cfg, card, data, out, resume, progress, log, world, cache, jobs) -> Path:
    if cache is None:
        takes = dataset.load_corpus(data, kind=model_cfg.speech_kind, progress=progress and world.main)
    else:
        from . import feature_cache

        if not world.main:
            world.barrier()  # rank 0 fills the cache; the others then only read it
        takes = feature_cache.load_corpus(data, kind=model_cfg.speech_kind, cache=cache, jobs=jobs,
                                          progress=progress and world.main)
        if world.main:
            world.barrier()
    train_takes, valid_takes = dataset.split_validation(takes, train_cfg.validation_seconds, mirror=train_cfg.mirror)
    info = {"corpus": str(Path(data)), "takes": [t.name for t in takes],
            "train_frames": int(sum(t.n_frames for t in train_takes)),
            "valid_frames": int(sum(t.n_frames for t in valid_takes)),
            "mirror": train_cfg.mirror, "fps": 20,
            # The training manifest (runtime.training_manifest): which seconds of which take
            # the model saw, so a study on the same takes can say so (docs/stimuli.md, "Leakage").
            "trained_on": [_trained_on(t, train_cfg.validation_seconds) for t in takes]}
    trainer = Trainer(model_cfg, train_cfg, train_takes, valid_takes, out, data_info=info, card=card,
                      progress=progress, log=log, world=world, streams_dir=cache)
    ckpt = Path(out) / CHECKPOINT
    if resume and ckpt.exists():
        trainer.resume(ckpt)
    return trainer.run()
