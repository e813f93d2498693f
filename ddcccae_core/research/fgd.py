"""Fréchet Gesture Distance (FGD) the GENEA 2022 way: a 1-D convolutional autoencoder on motion
windows, trained on the corpus's training split, and the Fréchet distance of window embeddings.

Research tooling (torch): never imported by the add-on or the numpy runtime, and left out of
the extension zip (``blender_manifest.toml``). Definitions and every difference from the
reference code (GENEA 2022 ``FGD/``, Yoon et al. 2020) are in ``docs/metrics.md``.

Data: motion is the model stream ``(T, 45, 3)`` Hips-relative joint positions (corpus units,
cm), 20 fps, flattened to 135 and standardised with the *training split's* per-dimension mean
and std (:class:`Normaliser`). A window is ``N`` consecutive frames ``(N, 135)``; windows are
cut from each part on its own (none straddles a cut) with stride ``N // 2`` (:func:`windows`).

- :func:`frechet`: ``||mu_a - mu_b||^2 + tr(Ca + Cb - 2 (Ca Cb)^(1/2))`` of two sample sets,
  exact (no ``sqrtm``; see the function), for 32-d embeddings and for raw 4050-d windows alike.
- :func:`train_encoder`: the autoencoder for one seed; :func:`encoders` trains or reuses
  ``seeds`` of them, saved as ``encoder_w{N}_seed{S}.npz`` + ``.json`` (settings, training
  data fingerprint, sha256 of the weights) in a folder beside the results.
- :func:`score`: FGD (feature space, mean and sd over encoder seeds, bootstrap interval over
  windows) and FGD in raw pose space of test motion against reference motion.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

from ..common.errors import FeatureError, ModelFileError
from ..common.files import read_json, write_bytes, write_text

#: Version of the encoder file layout and of the network below; a change retrains.
FORMAT = 1
#: Joint-position dimensions of a frame (45 joints x 3).
DIMS = 135

Report = Callable[[str], None]


@dataclass(frozen=True)
class Settings:
    """Everything that decides an encoder and the windows it scores (stored with each encoder).

    window: frames per window N (20 fps: 30 = 1.5 s, GENEA 2022's shortest).
    stride: frames between scored windows (GENEA: N // 2); 0 means N // 2.
    train_stride: frames between the windows the autoencoder is trained on (more, overlapping
        windows than GENEA's N // 2: the bundled take's training split is 39 s).
    latent: embedding size (GENEA: 32). epochs, batch, lr: Adam training (GENEA: 50, 64, 5e-4).
    mirror: also train on the left/right mirror images of the training parts.
    """

    window: int = 30
    stride: int = 0
    train_stride: int = 3
    latent: int = 32
    epochs: int = 40
    batch: int = 64
    lr: float = 5e-4
    mirror: bool = True

    @property
    def scored_stride(self) -> int:
        return self.stride or self.window // 2

    def check(self) -> "Settings":
        if not (8 <= self.window <= 600 and self.window % 2 == 0):
            raise FeatureError(f"FGD window must be an even number of frames in 8..600, got {self.window}")
        for name, lo, hi in (("stride", 0, self.window), ("train_stride", 1, self.window),
                             ("latent", 2, 256), ("epochs", 1, 10000), ("batch", 2, 4096)):
            v = getattr(self, name)
            if not (isinstance(v, int) and lo <= v <= hi):
                raise FeatureError(f"FGD {name} must be an integer in {lo}..{hi}, got {v!r}")
        if not (0 < self.lr < 1):
            raise FeatureError(f"FGD lr must be in (0, 1), got {self.lr}")
        return self


# --------------------------------------------------------------------------- windows, normalisation

@dataclass(frozen=True)
class Normaliser:
    """Per-dimension mean and std ``(135,)`` of the training split's frames (std floored: the
    BEAT capture's still spine joints have none, and must not blow up)."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, motions: Sequence[np.ndarray]) -> "Normaliser":
        flat = np.concatenate([_flat(m) for m in motions]).astype(np.float64)
        std = flat.std(axis=0)
        floor = max(float(std.max()) * 1e-3, 1e-6)
        return cls(flat.mean(axis=0), np.where(std > floor, std, 1.0))

    def apply(self, motion: np.ndarray) -> np.ndarray:
        return ((_flat(motion) - self.mean) / self.std).astype(np.float32)


def _flat(motion) -> np.ndarray:
    m = np.asarray(motion)
    if m.ndim == 3:
        m = m.reshape(len(m), -1)
    if m.ndim != 2 or m.shape[1] != DIMS:
        raise FeatureError(f"FGD needs motion of shape (T, 45, 3) or (T, 135), got {np.shape(motion)}")
    if not np.isfinite(m).all():
        bad = int(np.argwhere(~np.isfinite(m))[0, 0])
        raise FeatureError(f"FGD: non-finite value (NaN/Inf) in motion at frame {bad}")
    return m


def windows(motions: Sequence[np.ndarray], norm: Normaliser, window: int, stride: int) -> np.ndarray:
    """Standardised windows ``(W, window, 135)`` float32 of every motion ``(T, 45, 3)``; each
    motion is cut on its own, starts ``0, stride, ...`` up to the last window that fits."""
    out = []
    for m in motions:
        x = norm.apply(m)
        starts = np.arange(0, len(x) - window + 1, stride)
        if len(starts):
            out.append(x[starts[:, None] + np.arange(window)])
    return np.concatenate(out) if out else np.zeros((0, window, DIMS), np.float32)


# --------------------------------------------------------------------------- Fréchet distance

def frechet(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance of Gaussians fitted to sample sets ``a (n, d)`` and ``b (m, d)``.

    ``||mu_a - mu_b||^2 + tr Ca + tr Cb - 2 tr (Ca Cb)^(1/2)`` with unbiased covariances (as
    ``np.cov``). The trace of the matrix square root is computed exactly without ``sqrtm``:
    with ``A``, ``B`` the centred samples over ``sqrt(n - 1)``, ``sqrt(m - 1)``, the non-zero
    eigenvalues of ``Ca Cb = A'A B'B`` are the squared singular values of ``A B'``, so
    ``tr (Ca Cb)^(1/2)`` is the nuclear norm of ``A B'`` (``n x m``; used when ``d`` exceeds
    the sample counts, e.g. raw 4050-d windows), or equivalently the sum of the square roots of
    the eigenvalues of ``Ca^(1/2) Cb Ca^(1/2)`` (symmetric, ``d x d``; used otherwise). Both are
    >= 0 up to rounding. Needs at least 2 samples in each set.
    """
    a = np.asarray(a, dtype=np.float64).reshape(len(a), -1)
    b = np.asarray(b, dtype=np.float64).reshape(len(b), -1)
    if len(a) < 2 or len(b) < 2 or a.shape[1] != b.shape[1]:
        raise FeatureError(f"FGD needs at least 2 windows of the same size on each side, got {a.shape} and {b.shape}")
    da, db = a - a.mean(axis=0), b - b.mean(axis=0)
    diff = a.mean(axis=0) - b.mean(axis=0)
    d = a.shape[1]
    if d > min(len(a), len(b)):
        A, B = da / math.sqrt(len(a) - 1), db / math.sqrt(len(b) - 1)
        tr_a, tr_b = float((A * A).sum()), float((B * B).sum())
        cross = float(np.linalg.svd(A @ B.T, compute_uv=False).sum())
    else:
        ca, cb = da.T @ da / (len(a) - 1), db.T @ db / (len(b) - 1)
        w, v = np.linalg.eigh(ca)
        root = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
        tr_a, tr_b = float(np.trace(ca)), float(np.trace(cb))
        cross = float(np.sqrt(np.clip(np.linalg.eigvalsh(root @ cb @ root), 0.0, None)).sum())
    return float(diff @ diff + tr_a + tr_b - 2.0 * cross)


# --------------------------------------------------------------------------- the autoencoder

def _block(c_in: int, c_out: int, kernel: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv1d(c_in, c_out, kernel, stride=stride, padding=(kernel - 1) // 2),
                         nn.BatchNorm1d(c_out), nn.LeakyReLU(0.2))


class EmbeddingNet(nn.Module):
    """1-D convolutional autoencoder over ``(B, N, 135)`` windows -> ``(B, latent)`` and back.

    Encoder: three conv blocks (135 -> 64 -> 64 -> 64, the last halving time), a conv to 32
    channels, flattened, two linear layers to ``latent``; decoder: linear layers to
    ``64 x N/2``, upsampling, two convs back to 135 channels. Narrower than GENEA's (128
    channels first) because the corpora here are minutes, not hours.
    """

    def __init__(self, window: int, latent: int = 32):
        super().__init__()
        half = window // 2
        self.half = half
        self.encoder = nn.Sequential(_block(DIMS, 64), _block(64, 64), _block(64, 64, 4, 2),
                                     nn.Conv1d(64, 32, 3, padding=1))
        self.to_latent = nn.Sequential(nn.Linear(32 * half, 128), nn.BatchNorm1d(128), nn.LeakyReLU(0.2),
                                       nn.Linear(128, latent))
        self.from_latent = nn.Sequential(nn.Linear(latent, 128), nn.BatchNorm1d(128), nn.LeakyReLU(0.2),
                                         nn.Linear(128, 64 * half))
        self.decoder = nn.Sequential(nn.Upsample(scale_factor=2), _block(64, 64), nn.Conv1d(64, DIMS, 3, padding=1))

    def embed(self, x: torch.Tensor) -> torch.Tensor:
        h = self.encoder(x.transpose(1, 2))
        return self.to_latent(h.flatten(1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = self.embed(x)
        h = self.from_latent(z).view(len(z), 64, self.half)
        return z, self.decoder(h).transpose(1, 2)


def _loss(recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """GENEA's: L1 of the poses plus L1 of the frame-to-frame differences (per window, summed)."""
    pose = (recon - target).abs().mean(dim=(1, 2))
    vel = ((recon[:, 1:] - recon[:, :-1]) - (target[:, 1:] - target[:, :-1])).abs().mean(dim=(1, 2))
    return (pose + vel).sum()


@dataclass
class Encoder:
    """A trained autoencoder with the normaliser and settings it belongs to.

    sha256: of the weights file's arrays (:func:`weights_sha256`); path: where it is stored
    (None when it only lives in memory).
    """

    net: EmbeddingNet
    norm: Normaliser
    settings: Settings
    seed: int
    data_sha256: str
    sha256: str
    path: Path | None = None

    def embed(self, wins: np.ndarray) -> np.ndarray:
        """``(W, N, 135)`` standardised windows -> ``(W, latent)`` float64 (eval mode, batches of 512)."""
        self.net.eval()
        out = []
        with torch.no_grad():
            for a in range(0, len(wins), 512):
                out.append(self.net.embed(torch.from_numpy(np.ascontiguousarray(wins[a:a + 512]))).numpy())
        return np.concatenate(out).astype(np.float64) if out else np.zeros((0, self.settings.latent))


def data_fingerprint(motions: Sequence[np.ndarray]) -> str:
    """sha256 of the training motions (float32 bytes, their shapes, in order): the split an encoder belongs to."""
    h = hashlib.sha256()
    for m in motions:
        a = np.ascontiguousarray(m, dtype=np.float32)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def weights_sha256(state: dict[str, np.ndarray]) -> str:
    """sha256 over the weight arrays (name, shape, dtype, float32 bytes), sorted by name."""
    h = hashlib.sha256()
    for name in sorted(state):
        a = np.ascontiguousarray(state[name])
        h.update(f"{name}:{a.shape}:{a.dtype}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _state(net: EmbeddingNet) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy().copy() for k, v in net.state_dict().items()}


def train_encoder(train_motions: Sequence[np.ndarray], settings: Settings = Settings(), *, seed: int = 0,
                  norm: Normaliser | None = None, mirrored: Sequence[np.ndarray] = (), threads: int = 1) -> Encoder:
    """Train one autoencoder on the training split's motions ``[(T, 45, 3), ...]``.

    mirrored: extra training motions (the mirror images) used when ``settings.mirror``; the
    normaliser comes from ``train_motions`` only (the GENEA way: the natural training data).
    Seeded (torch, numpy shuffles); deterministic for one seed on one machine and thread count.
    threads: torch threads while training (batches of 64 small windows: measured on the shared
    2-core machine under load, 0.04 s a step on one thread against 0.20 s on two).
    """
    settings.check()
    norm = norm or Normaliser.fit(train_motions)
    used = list(train_motions) + (list(mirrored) if settings.mirror else [])
    wins = windows(used, norm, settings.window, settings.train_stride)
    if len(wins) < 2:
        raise FeatureError(f"the training split is too short for FGD windows of {settings.window} frames "
                           f"({settings.window / 20:g} s)")
    previous = torch.get_num_threads()
    torch.set_num_threads(max(1, int(threads)))
    try:
        net = _fit(wins, settings, seed)
    finally:
        torch.set_num_threads(previous)
    return Encoder(net, norm, settings, seed, data_fingerprint(train_motions), weights_sha256(_state(net)))


def _fit(wins: np.ndarray, settings: Settings, seed: int) -> EmbeddingNet:
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    net = EmbeddingNet(settings.window, settings.latent)
    opt = torch.optim.Adam(net.parameters(), lr=settings.lr, betas=(0.5, 0.999))
    data = torch.from_numpy(wins)
    batch = min(settings.batch, len(wins))
    net.train()
    for _ in range(settings.epochs):
        order = rng.permutation(len(wins))
        for a in range(0, len(order) - batch + 1, batch):  # drop_last, as GENEA (BatchNorm needs > 1)
            x = data[order[a:a + batch]]
            opt.zero_grad()
            _, recon = net(x)
            _loss(recon, x).backward()
            opt.step()
    net.eval()
    return net


def _meta(enc: Encoder) -> dict:
    return {"format": FORMAT, "settings": asdict(enc.settings), "seed": enc.seed,
            "data_sha256": enc.data_sha256, "weights_sha256": enc.sha256,
            "note": "FGD autoencoder (ddcccae_core.fgd); weights in the .npz beside this file"}


def save_encoder(enc: Encoder, folder: Path) -> Path:
    """Write ``encoder_w{N}_seed{S}.npz`` (weights + normaliser, float arrays) and its ``.json``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / f"encoder_w{enc.settings.window}_seed{enc.seed}"
    state = _state(enc.net)
    buf = io.BytesIO()
    np.savez(buf, **{f"net.{k}": v for k, v in state.items()}, norm_mean=enc.norm.mean, norm_std=enc.norm.std)
    write_bytes(stem.with_suffix(".npz"), buf.getvalue())
    write_text(stem.with_suffix(".json"), json.dumps(_meta(enc), indent=1) + "\n")
    enc.path = stem.with_suffix(".npz")
    return enc.path


def load_encoder(path: Path) -> Encoder:
    """Read an encoder written by :func:`save_encoder`; ModelFileError when the weights' sha256
    differs from the recorded one or the files are unreadable."""
    path = Path(path)
    try:
        meta = read_json(path.with_suffix(".json"), "FGD encoder description", ModelFileError)
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        settings = Settings(**meta["settings"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ModelFileError(f"{path}: not a readable FGD encoder ({err})") from None
    state = {k[4:]: v for k, v in arrays.items() if k.startswith("net.")}
    if weights_sha256(state) != meta.get("weights_sha256"):
        raise ModelFileError(f"{path}: the weights do not match their recorded sha256")
    net = EmbeddingNet(settings.window, settings.latent)
    net.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
    net.eval()
    return Encoder(net, Normaliser(arrays["norm_mean"], arrays["norm_std"]), settings, int(meta["seed"]),
                   meta["data_sha256"], meta["weights_sha256"], path)


def encoders(train_motions: Sequence[np.ndarray], settings: Settings = Settings(), *, seeds: int = 3,
             folder: Path | None = None, mirrored: Sequence[np.ndarray] = (),
             report: Report | None = None) -> list[Encoder]:
    """``seeds`` encoders (seeds 0..seeds-1) for this training split and these settings.

    folder: where encoders are kept; one whose settings, format and training-data fingerprint
    match is reused (its weights checked against their sha256), any other is retrained and
    overwritten, with a note to ``report``. Without a folder they are trained in memory.
    """
    settings.check()
    note = report or (lambda msg: None)
    fingerprint = data_fingerprint(train_motions)
    norm = Normaliser.fit(train_motions)
    out = []
    for seed in range(int(seeds)):
        path = None if folder is None else Path(folder) / f"encoder_w{settings.window}_seed{seed}.npz"
        if path is not None and path.exists():
            try:
                enc = load_encoder(path)
                meta = json.loads(path.with_suffix(".json").read_text(encoding="utf-8"))
                if (meta.get("format") == FORMAT and enc.settings == settings and enc.data_sha256 == fingerprint):
                    out.append(enc)
                    continue
                note(f"{path.name}: made for other settings or another training split; retraining")
            except ModelFileError as err:
                note(f"{err}; retraining")
        enc = train_encoder(train_motions, settings, seed=seed, norm=norm, mirrored=mirrored)
        if folder is not None:
            save_encoder(enc, Path(folder))
        out.append(enc)
    return out


# --------------------------------------------------------------------------- scoring

@dataclass
class Score:
    """FGD of one test motion set against the reference.

    fgd: feature-space FGD, mean over encoder seeds (and over ``runs`` of a seeded system);
    fgd_sd: sd over encoder seeds; run_sd: sd over the system's runs (NaN for one run);
    low, high: 95 % normal bootstrap interval over windows, ``fgd ± 1.96 sd`` of the FGD of
        resampled reference and test windows;
    fgd_raw: FGD on the standardised windows themselves (raw pose space, no encoder);
    n_reference, n_test: window counts.
    """

    fgd: float
    fgd_sd: float
    run_sd: float
    low: float
    high: float
    fgd_raw: float
    n_reference: int
    n_test: int


def score(encs: Sequence[Encoder], reference: Sequence[np.ndarray], runs: Sequence[Sequence[np.ndarray]], *,
          bootstrap: int = 200, seed: int = 0, raw: bool = True) -> Score:
    """FGD of test motion against reference motion.

    reference: natural motions ``[(T, 45, 3), ...]`` (the validation parts); runs: one list of
    motions per run of the system (seeds), each covering the same parts. Windows use each
    encoder's normaliser and ``settings.scored_stride``. The bootstrap draws reference and test
    window indices with replacement (the same draw for every encoder and run); the interval is
    the mean FGD ± 1.96 sd of the resampled values. FeatureError when either side has fewer than 2 windows.
    """
    s = encs[0].settings
    norm = encs[0].norm
    ref_w = windows(reference, norm, s.window, s.scored_stride)
    test_w = [windows(r, norm, s.window, s.scored_stride) for r in runs]
    if len(ref_w) < 2 or any(len(t) < 2 for t in test_w):
        short = min([len(ref_w)] + [len(t) for t in test_w])
        raise FeatureError(f"FGD needs at least 2 windows of {s.window} frames ({s.window / 20:g} s) on each side; "
                           f"got {short}")
    ref_z = [e.embed(ref_w) for e in encs]
    test_z = [[e.embed(t) for t in test_w] for e in encs]
    table = np.array([[frechet(tz, rz) for tz in tzs] for rz, tzs in zip(ref_z, test_z)])  # (encoders, runs)
    rng = np.random.default_rng(seed)
    boot = []
    n_ref, n_test = len(ref_w), len(test_w[0])
    for _ in range(int(bootstrap)):
        i, j = rng.integers(0, n_ref, n_ref), rng.integers(0, n_test, n_test)
        boot.append(np.mean([frechet(tz[j], rz[i]) for rz, tzs in zip(ref_z, test_z) for tz in tzs]))
    mean = float(table.mean())
    # normal interval from the bootstrap's spread: resampled window sets hold duplicates, which
    # biases their Fréchet distance upwards (on the bundled take with a 10 s reference the whole
    # 2.5-97.5 % percentile range of the floor lay above the floor itself), so the percentiles are
    # not an interval of it
    half = 1.959964 * float(np.std(boot)) if boot else math.nan
    low, high = max(mean - half, 0.0), mean + half  # a Fréchet distance is >= 0
    fgd_raw = float(np.mean([frechet(t.reshape(len(t), -1), ref_w.reshape(n_ref, -1)) for t in test_w])) if raw \
        else math.nan
    return Score(mean, float(table.mean(axis=1).std()) if len(encs) > 1 else math.nan,
                 float(table.mean(axis=0).std()) if len(runs) > 1 else math.nan,
                 float(low), float(high), fgd_raw, n_ref, n_test)


def shaped_noise(train_motions: Sequence[np.ndarray], norm: Normaliser, settings: Settings, n: int, *,
                 seed: int = 0) -> np.ndarray:
    """``n`` noise windows ``(n, N, 135)`` (standardised units) with the training windows' own
    covariance: random Gaussian combinations of the centred training windows.

    The validity check adds these, scaled, to natural windows ("natural + heavy noise", in the
    directions the motion itself uses; :data:`scoring.HEAVY_NOISE`). White noise is no test of an
    encoder: a 32-d embedding of 4050-d windows sees little of it (docs/metrics.md, measured).
    """
    w = windows(train_motions, norm, settings.window, settings.train_stride).reshape(-1, settings.window * DIMS)
    w = w - w.mean(axis=0)
    z = np.random.default_rng(seed).standard_normal((int(n), len(w))) / math.sqrt(max(len(w) - 1, 1))
    return (z @ w).reshape(int(n), settings.window, DIMS).astype(np.float32)


def score_windows(encs: Sequence[Encoder], reference: np.ndarray, test: np.ndarray) -> float:
    """Feature-space FGD of standardised test windows against reference windows, mean over encoders."""
    return float(np.mean([frechet(e.embed(test), e.embed(reference)) for e in encs]))
