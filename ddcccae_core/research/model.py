"""The D-DCCCAE networks in torch (training and export only; Blender never imports this).

Paper §2 (Lu et al., GENEA 2020): three modules, all over standardised features at 20 fps.

- Two DCCCAEs over 7-frame windows (t±3, ``context = 3``): the speech autoencoder (f, p)
  on ``(7·Dx,)`` speech windows and the motion autoencoder (g, q) on ``(7·135,)`` motion
  windows. Each minimises its reconstruction error minus λ times the deep-CCA correlation
  of its embedding with the *other* modality's window (two separate spaces, eq. 1).
- A feed-forward regression from the speech embedding f(X) to the motion embedding g(Y),
  one frame at a time; the motion decoder q turns its output into a 7-frame motion window.
- A post-filter autoencoder over 30-frame windows of the overlap-added prediction.

The baselines of the paper's Table 2 are the same code with parts left out (``system``):

- ``"mfcc"`` (M_MFCC): regression from the raw MFCC window straight to the motion window;
- ``"dcccae"`` (M_DCCCAE): speech DCCCAE embedding -> regression -> motion window;
- ``"d-dcccae"`` (M_D-DCCCAE): speech embedding -> regression -> motion embedding -> q.

Every component's sizes are a frozen dataclass (:class:`ModelConfig`), stored in the
checkpoint and in ``model.json`` so the networks can be rebuilt without the training code.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from ..speech import features
from ..common import limits
from ..common.errors import ModelFileError, RangeError

SYSTEMS = ("mfcc", "dcccae", "d-dcccae")
SPEECH_DIMS = {"mfcc": 39, "wave": 500}  # features.mfcc / features.waveform_frames widths
MOTION_DIM = 135  # 45 joints x 3
ACTIVATIONS = ("tanh", "relu")


@dataclass(frozen=True)
class AutoencoderConfig:
    """A DCCCAE over one modality's (2·context+1)-frame windows."""

    hidden: tuple[int, ...] = (256,)  # encoder hidden widths; the decoder mirrors them
    embed: int = 32  # embedding width (one vector per frame t, describing t±context)
    activation: str = "tanh"  # between layers; the embedding and the output are linear
    cca_weight: float = 1.0  # λ in eq. 1, on the *mean* canonical correlation (scale-free)
    cca_ridge: float = 1e-3  # added to both covariance diagonals (embeddings are ~unit scale)
    cca_target_dim: int = 64  # principal components of the other modality's window (see train)


@dataclass(frozen=True)
class RegressionConfig:
    """Frame-wise feed-forward map from the speech side to the motion side."""

    hidden: tuple[int, ...] = (256, 256)
    activation: str = "tanh"
    embed_weight: float = 1.0  # d-dcccae: weight of ‖r(f(X)) − g(Y)‖² next to ‖q(r(f(X))) − Y‖²


@dataclass(frozen=True)
class PostFilterConfig:
    """Autoencoder over ``window``-frame stretches of the overlap-added motion."""

    enabled: bool = True
    window: int = 30  # frames (1.5 s at 20 fps), paper §3.1
    hop: int = 10  # frames between windows at inference (training uses every frame)
    hidden: tuple[int, ...] = (512,)
    embed: int = 64
    activation: str = "tanh"
    # False: the paper's plain autoencoder. True: output = input + AE(input), the AE's last
    # layer starting at zero, so an early-stopped post-filter is near the identity instead
    # of near noise (measured on BEAT: the plain AE stopped at epoch 5 raised jerk 12x).
    residual: bool = False


@dataclass(frozen=True)
class ModelConfig:
    """The whole system: which parts exist and how big each one is."""

    system: str = "d-dcccae"  # one of SYSTEMS
    speech_kind: str = "wave"  # "wave" (500-sample 4 kHz frames) or "mfcc" (MFCC12_E_D_A)
    context: int = 3  # window = t-context .. t+context (7 frames)
    speech_ae: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    motion_ae: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    regression: RegressionConfig = field(default_factory=RegressionConfig)
    postfilter: PostFilterConfig = field(default_factory=PostFilterConfig)

    @property
    def width(self) -> int:
        """Frames per DCCCAE window (7)."""
        return 2 * self.context + 1

    @property
    def speech_dim(self) -> int:
        return SPEECH_DIMS[self.speech_kind]

    def validate(self) -> "ModelConfig":
        try:
            limits.check_fields(self, {"context": (0, limits.MAX_CONTEXT_FRAMES)}, "[model]")
            for name in ("speech_ae", "motion_ae", "regression", "postfilter"):
                limits.check_fields(getattr(self, name), _PART_RANGES, f"[model.{name}]")
        except RangeError as err:
            raise ModelFileError(str(err)) from None
        if self.system not in SYSTEMS:
            raise ModelFileError(f"unknown system {self.system!r}; expected one of {', '.join(SYSTEMS)}")
        if self.speech_kind not in SPEECH_DIMS:
            raise ModelFileError(f"unknown speech_kind {self.speech_kind!r}; expected 'wave' or 'mfcc'")
        if self.system == "mfcc" and self.speech_kind != "mfcc":
            raise ModelFileError("system 'mfcc' (M_MFCC) needs speech_kind = 'mfcc'")
        if self.context < 0:
            raise ModelFileError(f"context must be >= 0, got {self.context}")
        for name in ("speech_ae", "motion_ae", "regression", "postfilter"):
            part = getattr(self, name)
            if part.activation not in ACTIVATIONS:
                raise ModelFileError(f"{name}.activation {part.activation!r} is not one of {ACTIVATIONS}")
        if self.postfilter.window < 1 or not 1 <= self.postfilter.hop <= self.postfilter.window:
            raise ModelFileError(f"postfilter needs 1 <= hop <= window, got hop {self.postfilter.hop}, "
                                 f"window {self.postfilter.window}")
        return self

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON/TOML types (tuples become lists)."""
        return json_ready(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ModelConfig":
        """Inverse of :meth:`to_dict`; unknown keys raise ModelFileError naming them."""
        parts = {"speech_ae": AutoencoderConfig, "motion_ae": AutoencoderConfig,
                 "regression": RegressionConfig, "postfilter": PostFilterConfig}
        if not isinstance(d, dict):
            raise ModelFileError(f"[model] must be a table, got {d!r}")
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key in parts:
                kwargs[key] = _dataclass_from(parts[key], value, f"model.{key}")
            elif key in {f.name for f in dataclasses.fields(cls)}:
                kwargs[key] = value
            else:
                raise ModelFileError(f"unknown model setting {key!r}")
        return cls(**kwargs).validate()


#: Allowed ranges of the numeric settings of the model's parts (docs/limits.md).
_PART_RANGES = {"embed": (1, limits.MAX_LAYER_WIDTH), "cca_target_dim": (1, limits.MAX_LAYER_WIDTH),
                "cca_weight": (0, 1e6), "cca_ridge": (0, 1e3), "embed_weight": (0, 1e6),
                "window": (1, limits.MAX_POSTFILTER_WINDOW), "hop": (1, limits.MAX_POSTFILTER_WINDOW)}


def _dataclass_from(kind, values: dict[str, Any], where: str):
    if not isinstance(values, dict):
        raise ModelFileError(f"[{where}] must be a table, got {values!r}")
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ModelFileError(f"unknown setting(s) in [{where}]: {', '.join(unknown)}")
    return kind(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def json_ready(value):
    """Tuples -> lists, numpy scalars -> Python, recursively (for json.dump / checkpoints)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


# --------------------------------------------------------------------------------------
# networks


class MLP(nn.Module):
    """Linear layers ``sizes[0] -> ... -> sizes[-1]`` with ``activation`` between them.

    The last layer is linear (embeddings and standardised outputs are unbounded).
    ``layers[i]`` is exported as ``(in, out)`` kernels; see :func:`mlp_arrays`.
    """

    def __init__(self, sizes: list[int], activation: str):
        super().__init__()
        self.sizes = [int(s) for s in sizes]
        self.activation = activation
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(self.sizes[:-1], self.sizes[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layers[-1](self.hidden(x))

    def hidden(self, x: torch.Tensor) -> torch.Tensor:
        """The last layer's input: every layer but the last, each followed by the activation."""
        act = torch.tanh if self.activation == "tanh" else torch.relu
        for layer in self.layers[:-1]:
            x = act(layer(x))
        return x

    def mse(self, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``F.mse_loss(self(x), target)`` without forming ``self(x)`` (see :func:`linear_mse`)."""
        return linear_mse(self.hidden(x), self.layers[-1], target)


class Autoencoder(nn.Module):
    """Encoder ``in -> hidden -> embed`` and the mirrored decoder ``embed -> ... -> in``."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], embed: int, activation: str):
        super().__init__()
        self.encoder = MLP([in_dim, *hidden, embed], activation)
        self.decoder = MLP([embed, *reversed(hidden), in_dim], activation)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (N, in_dim) -> (embedding (N, embed), reconstruction (N, in_dim))."""
        h = self.encoder(x)
        return h, self.decoder(h)


class GestureModel(nn.Module):
    """All networks of one system (see the module docstring for which exist).

    Inputs and outputs are standardised: speech windows ``(N, 7·Dx)`` and motion windows
    ``(N, 7·135)`` flattened frame-major (frame t-3's features first).
    """

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config.validate()
        c = self.config
        sx, sy = c.width * c.speech_dim, c.width * MOTION_DIM
        if c.system != "mfcc":
            a = c.speech_ae
            self.speech_ae = Autoencoder(sx, a.hidden, a.embed, a.activation)
        if c.system == "d-dcccae":
            a = c.motion_ae
            self.motion_ae = Autoencoder(sy, a.hidden, a.embed, a.activation)
        r = c.regression
        r_in = sx if c.system == "mfcc" else c.speech_ae.embed
        r_out = c.motion_ae.embed if c.system == "d-dcccae" else sy
        self.regression = MLP([r_in, *r.hidden, r_out], r.activation)
        if c.postfilter.enabled:
            p = c.postfilter
            self.postfilter = Autoencoder(p.window * MOTION_DIM, p.hidden, p.embed, p.activation)
            if p.residual:
                nn.init.zeros_(self.postfilter.decoder.layers[-1].weight)
                nn.init.zeros_(self.postfilter.decoder.layers[-1].bias)

    def speech_code(self, speech_windows: torch.Tensor) -> torch.Tensor:
        """(N, 7·Dx) standardised speech windows -> the regression's input (N, r_in)."""
        if self.config.system == "mfcc":
            return speech_windows
        return self.speech_ae.encoder(speech_windows)

    def predict_windows(self, speech_windows: torch.Tensor) -> torch.Tensor:
        """(N, 7·Dx) speech windows -> (N, 7·135) standardised motion windows (before overlap-add)."""
        out = self.regression(self.speech_code(speech_windows))
        if self.config.system == "d-dcccae":
            out = self.motion_ae.decoder(out)
        return out

    def filter_windows(self, motion_windows: torch.Tensor) -> torch.Tensor:
        """(N, window·135) overlap-added motion stretches -> the post-filter's (N, window·135)."""
        out = self.postfilter(motion_windows)[1]
        return out + motion_windows if self.config.postfilter.residual else out

    def networks(self) -> dict[str, MLP]:
        """Name -> MLP of every network the runtime runs or exports (stable names)."""
        nets: dict[str, MLP] = {}
        if self.config.system != "mfcc":
            nets["speech_encoder"] = self.speech_ae.encoder
            nets["speech_decoder"] = self.speech_ae.decoder
        if self.config.system == "d-dcccae":
            nets["motion_encoder"] = self.motion_ae.encoder
            nets["motion_decoder"] = self.motion_ae.decoder
        nets["regression"] = self.regression
        if self.config.postfilter.enabled:
            nets["postfilter_encoder"] = self.postfilter.encoder
            nets["postfilter_decoder"] = self.postfilter.decoder
        return nets


def mlp_arrays(name: str, mlp: MLP) -> dict[str, np.ndarray]:
    """``{name}.{i}.kernel`` (in, out) and ``{name}.{i}.bias`` (out,) float32 arrays of an MLP.

    Kernels are stored transposed from torch's (out, in) so numpy computes ``x @ kernel``
    on C-contiguous memory.
    """
    out = {}
    for i, layer in enumerate(mlp.layers):
        out[f"{name}.{i}.kernel"] = np.ascontiguousarray(layer.weight.detach().cpu().numpy().T, np.float32)
        out[f"{name}.{i}.bias"] = np.ascontiguousarray(layer.bias.detach().cpu().numpy(), np.float32)
    return out


# --------------------------------------------------------------------------------------
# the CCA term


def linear_mse(z: torch.Tensor, layer: nn.Linear, target: torch.Tensor) -> torch.Tensor:
    """``F.mse_loss(layer(z), target)`` (mean over all elements) without forming ``layer(z)``.

    z: ``(N, k)`` input of ``layer`` (weight W ``(D, k)``, bias b ``(D,)``); target x: ``(N, D)``.
    Expands ``‖zWᵀ + b − x‖² = Σ z∘(z·WᵀW − 2·xW) + 2·Σz·Wᵀb + N‖b‖² − 2·b·Σx + ‖x‖²``:
    the wide ``(N, D)`` reconstruction, its difference to x and their backward passes are
    never materialised (two ``(N, D)×(D, k)`` products instead of three, no ``(N, D)``
    temporaries) — about 2× faster for 3500-d windows (bench/bench_train.py). Value and
    gradients equal the direct form up to float32 rounding; the scalar is accumulated in
    float64 (per-row partials), because its terms are larger than the loss they cancel to.
    """
    w, b = layer.weight, layer.bias
    n, d = target.shape
    rows = ((z @ (w.T @ w) - 2 * (target @ w)) * z).sum(dim=1).double()
    sq = torch.linalg.vector_norm(target, dim=1).double().square()  # per row: float32 dot loses 1e-5
    total = (rows.sum() + 2 * (z.sum(dim=0) @ (w.T @ b)).double() + n * (b @ b).double()
             - 2 * (b @ target.sum(dim=0)).double() + sq.sum())
    return (total / (n * d)).to(z.dtype)


def cca_correlation(h1: torch.Tensor, h2: torch.Tensor, ridge: float = 1e-3,
                    top_k: int | None = None) -> torch.Tensor:
    """Mean of the top-k canonical correlations between two views (deep CCA, Andrew et al. 2013).

    h1: ``(N, d1)``, h2: ``(N, d2)`` — N paired samples (rows), any scale. Returns a scalar
    tensor in [0, 1) with the dtype of h1; differentiable with respect to both views.

    Formulation (chosen for finite gradients, see docs/model.md): covariances with ``ridge``
    on the diagonal, Σ11 = L1 L1ᵀ and Σ22 = L2 L2ᵀ by Cholesky, and
    T = L1⁻¹ Σ12 L2⁻ᵀ by two triangular solves. T has the same singular values as
    Σ11^-1/2 Σ12 Σ22^-1/2 (L⁻¹ differs from Σ^-1/2 by an orthogonal factor), and those are
    the canonical correlations. No eigendecomposition is differentiated: the eigh route's
    backward divides by eigenvalue gaps and by sqrt of near-zero eigenvalues, which is
    NaN for rank-deficient, constant or tiny embeddings; the Cholesky factor of a
    ridge-regularised covariance always exists, and the backward of ``svdvals`` is
    U·diag(g)·Vᵀ, finite even for repeated or zero singular values. Computed in float64.
    """
    if h1.ndim != 2 or h2.ndim != 2 or h1.shape[0] != h2.shape[0]:
        raise ValueError(f"cca_correlation needs (N, d1) and (N, d2), got {tuple(h1.shape)} and {tuple(h2.shape)}")
    n = h1.shape[0]
    if n < 2:
        raise ValueError(f"cca_correlation needs at least 2 samples, got {n}")
    dtype = h1.dtype
    a = h1.double() - h1.double().mean(dim=0, keepdim=True)
    b = h2.double() - h2.double().mean(dim=0, keepdim=True)
    s11 = a.T @ a / (n - 1) + ridge * torch.eye(a.shape[1], dtype=torch.float64, device=a.device)
    s22 = b.T @ b / (n - 1) + ridge * torch.eye(b.shape[1], dtype=torch.float64, device=b.device)
    s12 = a.T @ b / (n - 1)
    l1 = torch.linalg.cholesky(s11)
    l2 = torch.linalg.cholesky(s22)
    left = torch.linalg.solve_triangular(l1, s12, upper=False)  # L1⁻¹ Σ12
    t = torch.linalg.solve_triangular(l2, left.T, upper=False).T  # (L2⁻¹ (L1⁻¹Σ12)ᵀ)ᵀ = L1⁻¹ Σ12 L2⁻ᵀ
    sv = torch.linalg.svdvals(t)  # descending
    k = min(sv.shape[0], top_k) if top_k else sv.shape[0]
    return (sv[:k].sum() / k).to(dtype)


@torch.no_grad()
def predict_sequence(model: GestureModel, speech_std: np.ndarray, *, postfilter: bool = True) -> np.ndarray:
    """The whole chain in torch for one take: ``(T, Dx)`` standardised speech -> ``(T, 135)``.

    Output is standardised motion (de-standardise with the motion statistics). The window
    glue (edge-padded 7-frame stacking, overlap-add) is :mod:`features`', shared with the
    numpy runtime; the networks are torch's. ``postfilter=False`` stops after the first
    overlap-add (what the post-filter learns to map from).
    """
    c = model.config
    model.eval()
    windows = features.stack_context(np.asarray(speech_std, np.float32), c.context)
    x = torch.from_numpy(np.ascontiguousarray(windows.reshape(len(windows), -1)))
    y = model.predict_windows(x).numpy().reshape(len(windows), c.width, MOTION_DIM)
    out = features.unstack_context(y)
    if postfilter and c.postfilter.enabled:
        p = c.postfilter
        stretches = features.frame_windows(out, p.window, p.hop)
        z = torch.from_numpy(np.ascontiguousarray(stretches.reshape(len(stretches), -1), dtype=np.float32))
        filtered = model.filter_windows(z).numpy().reshape(stretches.shape)
        out = features.overlap_add(filtered, p.hop, len(out))
    return np.asarray(out, dtype=np.float32)
