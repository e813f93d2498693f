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

Outputs in ``out``: ``checkpoint.pt`` (plain dict of tensors and plain types; written every
``checkpoint_every`` epochs and after each stage), ``loss_<stage>.png``, ``train_log.json``.
With ``select_best`` each stage ends with the weights of its epoch of lowest validation loss
(early stopping; the validation numbers then took part in choosing the model).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from . import dataset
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
    threads: int = 2  # torch intra-op threads (set explicitly: the default may oversubscribe)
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
                "lr": (1e-9, 1.0)}, "[train]")
        except RangeError as err:
            raise ModelFileError(str(err)) from None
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
    windows: ``(N, 7)`` int64 frame indices of each frame's t±3 window, clamped inside its
    own take; takes: (name, first frame, n_frames) of each take.
    """

    speech: torch.Tensor
    motion: torch.Tensor
    windows: torch.Tensor
    takes: list[tuple[str, int, int]]

    def speech_windows(self, rows: torch.Tensor) -> torch.Tensor:
        """``(B,)`` window rows -> ``(B, 7·Dx)``."""
        return self.speech[self.windows[rows]].reshape(len(rows), -1)

    def motion_windows(self, rows: torch.Tensor) -> torch.Tensor:
        """``(B,)`` window rows -> ``(B, 7·135)``."""
        return self.motion[self.windows[rows]].reshape(len(rows), -1)


def take_windows(takes: list[tuple[str, int, int]], size: int, offset: int, stride: int = 1) -> np.ndarray:
    """Frame indices ``(N, size)`` of windows inside each take, clamped to the take's frames.

    Window k of a take starting at frame ``s`` covers ``s - offset .. s - offset + size - 1``
    with ``s`` every ``stride`` frames (for ``offset = context`` this is features.stack_context's
    edge padding, for ``offset = 0`` the post-filter's stretches, padded at the end).
    """
    rows = []
    for _, first, n in takes:
        starts = np.arange(0, n if offset else max(1, n - size + stride), stride)
        idx = np.clip(starts[:, None] - offset + np.arange(size)[None, :], 0, n - 1) + first
        rows.append(idx)
    return np.concatenate(rows).astype(np.int64)


def make_streams(takes: list[dataset.Take], speech_norm: features.Standardiser,
                 motion_norm: features.Standardiser, context: int) -> Streams:
    names, first = [], 0
    for t in takes:
        names.append((t.name, first, t.n_frames))
        first += t.n_frames
    speech = np.concatenate([speech_norm.apply(t.speech) for t in takes])
    motion = np.concatenate([motion_norm.apply(t.motion.reshape(t.n_frames, MOTION_DIM)) for t in takes])
    return Streams(torch.from_numpy(speech), torch.from_numpy(motion),
                   torch.from_numpy(take_windows(names, 2 * context + 1, context)), names)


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


def project_all(data: Callable[[torch.Tensor], torch.Tensor], n: int, mean: torch.Tensor,
                proj: torch.Tensor, chunk: int = 8192) -> torch.Tensor:
    """``(n, m)`` float32: every window minus ``mean`` times ``proj``, computed in chunks."""
    out = torch.empty(n, proj.shape[1])
    for a in range(0, n, chunk):
        rows = torch.arange(a, min(n, a + chunk))
        out[a: a + len(rows)] = (data(rows) - mean) @ proj
    return out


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


class Trainer:
    """Runs (or resumes) the three stages for one system and writes the outputs to ``out``."""

    def __init__(self, model_cfg: ModelConfig, train_cfg: TrainConfig, train_takes: list[dataset.Take],
                 valid_takes: list[dataset.Take], out: str | Path, *, data_info: dict | None = None,
                 card: dict | None = None, progress: bool = True, log: Callable[[str], None] = print):
        if not train_takes:
            raise DatasetError("no training takes")
        kinds = {t.kind for t in train_takes + valid_takes}
        if kinds != {model_cfg.speech_kind}:
            raise DatasetError(f"takes hold {sorted(kinds)} features but the model needs {model_cfg.speech_kind!r}")
        self.model_cfg, self.cfg = model_cfg.validate(), train_cfg
        self.out = Path(out)
        self.progress, self.log = progress, log
        self.data_info = data_info or {}
        self.card = card or {}
        torch.set_num_threads(max(1, int(train_cfg.threads)))
        keep_freed_memory()
        self.speech_norm = features.Standardiser.fit(np.concatenate([t.speech for t in train_takes]))
        self.motion_norm = features.Standardiser.fit(
            np.concatenate([t.motion.reshape(t.n_frames, MOTION_DIM) for t in train_takes]))
        c = model_cfg.context
        self.train = make_streams(train_takes, self.speech_norm, self.motion_norm, c)
        self.valid = make_streams(valid_takes, self.speech_norm, self.motion_norm, c) if valid_takes else None
        self.train_takes, self.valid_takes = train_takes, valid_takes
        torch.manual_seed(train_cfg.seed)
        self.model = GestureModel(model_cfg)
        self.stage_index = 0
        self.epoch = 0  # epochs finished in the current stage
        self.history: dict[str, list[list[float]]] = {s: [] for s in STAGES}
        self.optimiser: torch.optim.Optimizer | None = None
        self.final_losses: dict[str, dict[str, float]] = {}
        self.timing: dict[str, dict[str, float]] = {}
        self.best: dict[str, Any] = {}  # current stage: {"valid", "epoch", "state"} (select_best)
        self._resume_optimiser: dict | None = None  # Adam state of the stage being resumed

    # -- checkpoints ---------------------------------------------------------------
    def checkpoint(self) -> dict[str, Any]:
        stage = STAGES[self.stage_index] if self.stage_index < len(STAGES) else "done"
        return {
            "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
            "config": {"model": self.model_cfg.to_dict(), "train": json_ready(dataclasses.asdict(self.cfg))},
            "state": self.model.state_dict(),
            "optimiser": self.optimiser.state_dict() if self.optimiser is not None else {},
            "normalisation": {"speech": self.speech_norm.to_dict(), "motion": self.motion_norm.to_dict()},
            "progress": {"stage": stage, "epoch": self.epoch,
                         "epochs": {s: len(self.history[s]) for s in STAGES}},
            "history": self.history, "final_losses": self.final_losses, "timing": self.timing,
            "best": self.best, "data": json_ready(self.data_info), "card": json_ready(self.card),
        }

    def save(self) -> Path:
        self.out.mkdir(parents=True, exist_ok=True)
        with writing(self.out / CHECKPOINT) as tmp:  # never leave a half-written checkpoint
            torch.save(self.checkpoint(), tmp)
        return self.out / CHECKPOINT

    def resume(self, path: str | Path) -> None:
        """Continue from a checkpoint written by the same config and data."""
        ckpt = load_checkpoint(path)
        mine = self.checkpoint()
        if ckpt["config"] != mine["config"]:
            raise ModelFileError(f"{path}: written with another configuration; use a new --out folder")
        if ckpt["normalisation"] != mine["normalisation"]:
            raise ModelFileError(f"{path}: written for other training data (normalisation differs)")
        self.model = model_from_checkpoint(ckpt, path)
        stage = ckpt["progress"]["stage"]
        self.stage_index = len(STAGES) if stage == "done" else STAGES.index(stage)
        self.epoch = int(ckpt["progress"]["epoch"])
        self.history = {s: [list(map(float, row)) for row in ckpt["history"].get(s, [])] for s in STAGES}
        self.final_losses, self.timing = ckpt.get("final_losses", {}), ckpt.get("timing", {})
        self.best = ckpt.get("best", {})
        self._resume_optimiser = ckpt.get("optimiser") or None
        self.log(f"resuming {path}: stage {stage}, {self.epoch} epochs done")

    # -- stages --------------------------------------------------------------------
    def run(self) -> Path:
        """Train the remaining stages; returns the final checkpoint's path."""
        self.out.mkdir(parents=True, exist_ok=True)
        while self.stage_index < len(STAGES):
            stage = STAGES[self.stage_index]
            if self._applies(stage):
                self._run_stage(stage)
            self.stage_index += 1
            self.epoch = 0
            self.optimiser = None
            self.best = {}
            self.save()
        self._write_log()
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
        params, n_train, loss_fn, valid_fn = setup()
        opt = torch.optim.Adam(params, lr=self.cfg.lr)
        if self._resume_optimiser:
            opt.load_state_dict(self._resume_optimiser)
            self._resume_optimiser = None
        self.optimiser = opt
        epochs = self.cfg.epochs(stage)
        bar = _bar(range(self.epoch, epochs), self.progress, f"{self.model_cfg.system} {stage}", epochs, self.epoch)
        t0, seen = time.perf_counter(), 0
        for epoch in bar:
            self.model.train()
            total, count = 0.0, 0
            for rows in batches(n_train, self.cfg.batch_size, self.cfg.seed, self.stage_index, epoch):
                opt.zero_grad(set_to_none=True)
                loss = loss_fn(rows)
                loss.backward()
                opt.step()
                total += loss.item() * len(rows)
                count += len(rows)
            seen += count
            self.model.eval()
            with torch.no_grad():
                valid = float(valid_fn()) if valid_fn is not None else float("nan")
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
        last = self.history[stage][-1] if self.history[stage] else [0, float("nan"), float("nan")]
        self.final_losses[stage] = {"train": last[1], "valid": last[2], "epoch": last[0]}
        if self.cfg.select_best and self.best:
            # Validation picks the epoch: the held-out numbers are then selection, not test, numbers.
            self.model.load_state_dict(self.best["state"])
            row = self.history[stage][self.best["epoch"] - 1]
            self.final_losses[stage] = {"train": row[1], "valid": row[2], "epoch": row[0]}
        self.model.eval()
        plot_losses(self.history[stage], stage, self.model_cfg.system, self.out / f"loss_{stage}.png")

    # stage 1 ------------------------------------------------------------------------
    def _setup_dcccae(self):
        m, c, cfg = self.model, self.model_cfg, self.cfg
        tr, va = self.train, self.valid
        n = len(tr.windows)
        # CCA partners: the other modality's window, whitened on its leading components.
        sy_mean, sy_proj = whitening_projection(tr.motion_windows, n, c.speech_ae.cca_target_dim, cfg.seed,
                                                cfg.max_pca_rows)
        targets = {"speech": project_all(tr.motion_windows, n, sy_mean, sy_proj)}
        valid_targets = {"speech": project_all(va.motion_windows, len(va.windows), sy_mean, sy_proj)} if va else {}
        params = list(m.speech_ae.parameters())
        if c.system == "d-dcccae":
            sx_mean, sx_proj = whitening_projection(tr.speech_windows, n, c.motion_ae.cca_target_dim,
                                                    cfg.seed + 1, cfg.max_pca_rows)
            targets["motion"] = project_all(tr.speech_windows, n, sx_mean, sx_proj)
            if va:
                valid_targets["motion"] = project_all(va.speech_windows, len(va.windows), sx_mean, sx_proj)
            params += list(m.motion_ae.parameters())

        def loss_on(streams, tg, rows):
            x = streams.speech_windows(rows)
            h = m.speech_ae.encoder(x)
            a = c.speech_ae
            loss = m.speech_ae.decoder.mse(h, x) - a.cca_weight * cca_correlation(h, tg["speech"][rows], a.cca_ridge)
            if c.system == "d-dcccae":
                y = streams.motion_windows(rows)
                g = m.motion_ae.encoder(y)
                b = c.motion_ae
                loss = loss + m.motion_ae.decoder.mse(g, y) - b.cca_weight * cca_correlation(g, tg["motion"][rows],
                                                                                             b.cca_ridge)
            return loss

        valid_fn = (lambda: loss_on(va, valid_targets, torch.arange(len(va.windows)))) if va and len(va.windows) > 1 else None
        return params, n, lambda rows: loss_on(tr, targets, rows), valid_fn

    # stage 2 ------------------------------------------------------------------------
    @torch.no_grad()
    def _codes(self, streams: Streams) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Frozen inputs and embedding targets of the regression for every window."""
        m, c = self.model, self.model_cfg
        n, chunk = len(streams.windows), 4096
        xs, gs = [], []
        for a in range(0, n, chunk):
            rows = torch.arange(a, min(n, a + chunk))
            xs.append(m.speech_code(streams.speech_windows(rows)))
            if c.system == "d-dcccae":
                gs.append(m.motion_ae.encoder(streams.motion_windows(rows)))
        return torch.cat(xs), (torch.cat(gs) if gs else None)

    def _setup_regression(self):
        m, c = self.model, self.model_cfg
        tr, va = self.train, self.valid
        code, g = self._codes(tr)
        vcode, vg = self._codes(va) if va else (None, None)
        params = list(m.regression.parameters())
        if c.system == "d-dcccae":
            params += list(m.motion_ae.decoder.parameters())  # fine-tuned (paper §3.1)

        def loss_on(streams, code, g, rows):
            y = streams.motion_windows(rows)
            if c.system != "d-dcccae":
                return m.regression.mse(code[rows], y)
            pred = m.regression(code[rows])
            loss = m.motion_ae.decoder.mse(pred, y)
            return loss + c.regression.embed_weight * F.mse_loss(pred, g[rows])

        valid_fn = (lambda: loss_on(va, vcode, vg, torch.arange(len(va.windows)))) if va else None
        return params, len(tr.windows), lambda rows: loss_on(tr, code, g, rows), valid_fn

    # stage 3 ------------------------------------------------------------------------
    def _predictions(self, streams: Streams) -> torch.Tensor:
        """Stage-2 output for every take of ``streams``, overlap-added: ``(F, 135)`` standardised."""
        parts = [predict_sequence(self.model, streams.speech[first:first + n].numpy(), postfilter=False)
                 for _, first, n in streams.takes]
        return torch.from_numpy(np.concatenate(parts))

    def _setup_postfilter(self):
        m, p = self.model, self.model_cfg.postfilter
        tr, va = self.train, self.valid
        pred = self._predictions(tr)
        idx = torch.from_numpy(take_windows(tr.takes, p.window, 0, self.cfg.postfilter_stride))
        if va:
            vpred = self._predictions(va)
            vidx = torch.from_numpy(take_windows(va.takes, p.window, 0, p.hop))

        def loss_on(pred, motion, idx, rows):
            x = pred[idx[rows]].reshape(len(rows), -1)
            y = motion[idx[rows]].reshape(len(rows), -1)
            pf = m.postfilter  # MSE(filter_windows(x), y); residual: filter_windows(x) = x + AE(x)
            return pf.decoder.mse(pf.encoder(x), y - x if self.model_cfg.postfilter.residual else y)

        valid_fn = (lambda: loss_on(vpred, va.motion, vidx, torch.arange(len(vidx)))) if va else None
        return list(m.postfilter.parameters()), len(idx), lambda rows: loss_on(pred, tr.motion, idx, rows), valid_fn

    def _write_log(self) -> None:
        log = {"system": self.model_cfg.system, "final_losses": self.final_losses, "timing": self.timing,
               "epochs": {s: len(self.history[s]) for s in STAGES}, "data": self.data_info,
               "train_frames": int(len(self.train.motion)),
               "valid_frames": int(len(self.valid.motion)) if self.valid else 0}
        write_text(self.out / "train_log.json", json.dumps(json_ready(log), indent=1) + "\n")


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
          log: Callable[[str], None] = print) -> Path:
    """Train one system on a corpus folder (GENEA 2020 layout or WAV+BVH pairs).

    config: a TOML preset path (or the two configs); system overrides ``model.system``
    (for "mfcc" also ``speech_kind``). resume: continue ``out/checkpoint.pt`` if present.
    Returns the checkpoint path; export it with :func:`ddcccae_core.research.export.export_model`.
    """
    check_output_dir(out)  # before the corpus is read and the stages run
    model_cfg, train_cfg = load_config(config) if isinstance(config, (str, Path)) else config
    card = load_card(config) if isinstance(config, (str, Path)) else {}
    if system is not None:
        model_cfg = dataclasses.replace(model_cfg, system=system,
                                        speech_kind="mfcc" if system == "mfcc" else model_cfg.speech_kind)
    model_cfg = model_cfg.validate()
    takes = dataset.load_corpus(data, kind=model_cfg.speech_kind, progress=progress)
    train_takes, valid_takes = dataset.split_validation(takes, train_cfg.validation_seconds, mirror=train_cfg.mirror)
    info = {"corpus": str(Path(data)), "takes": [t.name for t in takes],
            "train_frames": int(sum(t.n_frames for t in train_takes)),
            "valid_frames": int(sum(t.n_frames for t in valid_takes)),
            "mirror": train_cfg.mirror, "fps": 20,
            # The training manifest (runtime.training_manifest): which seconds of which take
            # the model saw, so a study on the same takes can say so (docs/stimuli.md, "Leakage").
            "trained_on": [_trained_on(t, train_cfg.validation_seconds) for t in takes]}
    trainer = Trainer(model_cfg, train_cfg, train_takes, valid_takes, out, data_info=info, card=card,
                      progress=progress, log=log)
    ckpt = Path(out) / CHECKPOINT
    if resume and ckpt.exists():
        trainer.resume(ckpt)
    return trainer.run()
