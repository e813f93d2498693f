"""Speech -> upper-body motion with an exported model, in numpy only (runs inside Blender).

The inference chain (paper §3.1), every step at 20 fps and frame-aligned with the speech
features (see :mod:`ddcccae_core.speech.features` for the alignment at the file's start and end):

    audio (n,) float32, any rate  -> speech features (T, Dx)  [features.waveform_frames / mfcc]
    -> standardise (training statistics) -> 7-frame windows (T, 7·Dx), edge-padded
    -> speech encoder f -> regression -> motion decoder q -> (T, 7, 135) motion windows
    -> overlap-add (mean of the 7 windows covering each frame) -> (T, 135)
    -> 30-frame windows every ``hop`` frames -> post-filter autoencoder (plus its input when
       the config says ``residual``) -> overlap-add
    -> de-standardise -> positions (T, 45, 3) float32: Hips-relative, BVH axes (Y up),
       the training corpus's units (cm), joints in :data:`skeleton.JOINTS` order.

Long audio is processed in chunks of ``chunk_frames`` output frames (each with the few
frames of context its windows need), so the memory for the networks stays bounded; the
result is the same as one pass over the whole file. :class:`Generation` runs one chunk per
:meth:`Generation.step` (for a modal operator: report progress, cancel between chunks);
:func:`generate` runs them all with optional ``progress`` and ``cancel`` callbacks.

Model files (``model.json`` + ``weights.npz``, written by :mod:`ddcccae_core.research.export`) are
checked on load; anything missing or mismatched raises :class:`~.errors.ModelFileError`
naming the file. This module never imports torch (a test keeps it so).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..speech import features
from ..common import limits
from ..common.errors import FeatureError, ModelFileError
from ..common.files import parse_json
from .. import DEFAULT_MODEL_DIR
from ..motion.skeleton import JOINTS, N_JOINTS

FORMAT = "ddcccae-gestures-model"
FORMAT_VERSION = 1
MODEL_JSON = "model.json"
WEIGHTS_NPZ = "weights.npz"
FPS = limits.MODEL_FPS
MOTION_DIM = 3 * N_JOINTS  # 135

# Which networks each system runs, in order (model.json "system").
CHAINS = {
    "mfcc": ("regression",),
    "dcccae": ("speech_encoder", "regression"),
    "d-dcccae": ("speech_encoder", "regression", "motion_decoder"),
}
SPEECH_DIMS = {"wave": 500, "mfcc": 39}


class GenerationCancelled(Exception):
    """Raised by :func:`generate` when its ``cancel`` callback returned True between chunks."""


def _activate(x: np.ndarray, activation: str) -> None:
    """In-place tanh or ReLU."""
    if activation == "tanh":
        np.tanh(x, out=x)
    else:
        np.maximum(x, 0.0, out=x)


@dataclass(frozen=True)
class Dense:
    """A stack of dense layers: ``x @ kernel + bias`` with ``activation`` between layers.

    kernels[i]: ``(in, out)`` float32; biases[i]: ``(out,)`` float32. The last layer is linear.
    """

    kernels: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]
    activation: str  # "tanh" or "relu"

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """x: ``(N, in)`` float32 -> ``(N, out)`` float32."""
        last = len(self.kernels) - 1
        for i, (w, b) in enumerate(zip(self.kernels, self.biases)):
            x = x @ w
            x += b
            if i < last:
                _activate(x, self.activation)
        return x

    @property
    def in_dim(self) -> int:
        return int(self.kernels[0].shape[0])

    @property
    def out_dim(self) -> int:
        return int(self.kernels[-1].shape[1])


@dataclass(frozen=True)
class GestureModel:
    """An exported model, ready to run. Build it with :func:`load_model`.

    meta: the parsed ``model.json`` (config, provenance, metrics, model card).
    speech_norm / motion_norm: training-set standardisers, ``(Dx,)`` and ``(135,)``.
    nets: network name -> :class:`Dense` (``speech_encoder``, ``regression``, ...).
    """

    path: Path
    meta: dict
    system: str
    speech_kind: str
    context: int
    speech_norm: features.Standardiser
    motion_norm: features.Standardiser
    nets: dict[str, Dense]
    postfilter_window: int  # frames; 0 when the model has no post-filter
    postfilter_hop: int
    postfilter_residual: bool = False  # output = input + AE(input)

    @property
    def width(self) -> int:
        """Frames per DCCCAE window (2·context + 1 = 7)."""
        return 2 * self.context + 1

    def speech_features(self, samples: np.ndarray, sr: int) -> np.ndarray:
        """Mono float32 audio ``(n,)`` at ``sr`` Hz -> this model's speech features ``(T, Dx)`` at 20 fps."""
        if self.speech_kind == "mfcc":
            return features.mfcc(samples, sr)
        return features.waveform_frames(samples, sr)

    def predict_windows(self, speech_windows: np.ndarray) -> np.ndarray:
        """``(N, 7·Dx)`` standardised speech windows -> ``(N, 7·135)`` standardised motion windows."""
        x = np.ascontiguousarray(speech_windows, dtype=np.float32)
        for name in CHAINS[self.system]:
            x = self.nets[name](x)
        return x

    def predict_frames(self, speech: np.ndarray, n: int, *, chain: tuple[str, ...] | None = None) -> np.ndarray:
        """Motion windows for ``n`` frames from their padded speech: ``(n + 2w, Dx)`` -> ``(n, 7·135)``.

        ``speech`` (standardised, float32) holds the ``w = context`` frames before and after
        the ``n`` frames (edge-padded at the file's ends). Equals :meth:`predict_windows` on
        ``stack_context`` windows, but the first layer is applied as a 7-tap convolution,
        ``Σ_j speech[t + j] @ kernel_j``, so the ``(n, 7·Dx)`` stacked copy never exists.
        chain: the networks to run (default: the system's whole chain); e.g.
        ``("speech_encoder", "regression")`` gives the predicted motion embedding ``(n, embed)``.
        """
        chain = CHAINS[self.system] if chain is None else tuple(chain)
        first = self.nets[chain[0]]
        w0, dx = first.kernels[0], speech.shape[1]
        h = np.empty((n, w0.shape[1]), np.float32)
        h[:] = first.biases[0]
        for j in range(self.width):
            h += speech[j: j + n] @ w0[j * dx: (j + 1) * dx]
        if len(first.kernels) > 1:
            _activate(h, first.activation)
            h = Dense(first.kernels[1:], first.biases[1:], first.activation)(h)
        for name in chain[1:]:
            h = self.nets[name](h)
        return h

    def filter_windows(self, windows: np.ndarray) -> np.ndarray:
        """``(N, window·135)`` standardised motion stretches -> post-filtered, same shape."""
        x = np.ascontiguousarray(windows, dtype=np.float32)
        out = self.nets["postfilter_decoder"](self.nets["postfilter_encoder"](x))
        if self.postfilter_residual:
            out += x
        return out


# --------------------------------------------------------------------------------------
# loading


def _fail(path: Path, msg: str) -> ModelFileError:
    return ModelFileError(f"{path}: {msg}")


def read_model_json(model_dir: str | Path) -> dict:
    """The parsed ``model.json`` of a model folder, checked for format and version."""
    path = Path(model_dir) / MODEL_JSON
    if not Path(model_dir).is_dir():
        raise ModelFileError(f"{model_dir}: not a model folder (expected {MODEL_JSON} and {WEIGHTS_NPZ} inside)")
    try:
        meta = parse_json(path.read_text(encoding="utf-8"), path, ModelFileError)
    except FileNotFoundError:
        raise _fail(path, "missing") from None
    except OSError as err:
        raise _fail(path, f"cannot read ({err.strerror or err})") from None
    except UnicodeDecodeError as err:
        raise _fail(path, f"not valid JSON ({err})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise _fail(path, f"not a D-DCCCAE Gestures model (format {meta.get('format') if isinstance(meta, dict) else None!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise _fail(path, f"format_version {meta.get('format_version')!r} is not supported "
                          f"(this version reads {FORMAT_VERSION})")
    return meta


def split_ranges(n_frames: int, validation_seconds: float, fps: float = FPS) -> tuple[list[list[int]], list[list[int]]]:
    """The paper's split of one take of ``n_frames`` frames (``dataset.split_take``, repeated
    here so that reading a model needs no dataset code): ``(train, valid)`` frame ranges
    ``[[first, end), ...]``; a take shorter than twice the validation part stays whole in
    training."""
    v = int(round(validation_seconds * fps))
    if v <= 0 or n_frames < 2 * v:
        return [[0, int(n_frames)]], []
    begin = (n_frames - v) // 2
    return [[0, begin], [begin + v, int(n_frames)]], [[begin, begin + v]]


def training_manifest(meta: dict) -> dict | None:
    """What a model was trained on: ``{"takes": [{"name", "train_s": [[start, end], ...] or
    None}], "mirrored", "source"}`` (seconds on each take's timeline; ``train_s`` None: the
    ranges are unknown and the whole take counts as trained on), or None when ``model.json``
    does not say which takes.

    ``training.manifest`` when the export wrote one; otherwise derived from
    ``training.data`` (takes, frame counts) and ``training.config.validation_seconds``:
    exact for one take (its length is train + validation frames), whole takes for several.
    """
    training = meta.get("training") if isinstance(meta, dict) else None
    if not isinstance(training, dict):
        return None
    if isinstance(training.get("manifest"), dict):
        return training["manifest"]
    data = training.get("data") if isinstance(training.get("data"), dict) else {}
    takes = data.get("takes")
    if not isinstance(takes, list) or not takes or not all(isinstance(t, str) for t in takes):
        return None
    trained_on = data.get("trained_on")
    mirror = bool(data.get("mirror", False))
    fps = float(data.get("fps", FPS))
    if isinstance(trained_on, list):  # recorded by train since the manifest exists
        return {"takes": trained_on, "mirrored": mirror, "fps": fps, "source": "training.data.trained_on"}
    seconds = (training.get("config") or {}).get("validation_seconds")
    tf, vf = data.get("train_frames"), data.get("valid_frames")
    if len(takes) == 1 and isinstance(seconds, (int, float)) and isinstance(tf, int) and isinstance(vf, int):
        n = tf // (2 if mirror else 1) + vf  # training frames count the mirror images too
        train, valid = split_ranges(n, float(seconds), fps)
        if sum(b - a for a, b in valid) == vf:
            return {"takes": [{"name": takes[0], "frames": n,
                               "train_s": [[round(a / fps, 6), round(b / fps, 6)] for a, b in train],
                               "valid_s": [[round(a / fps, 6), round(b / fps, 6)] for a, b in valid]}],
                    "mirrored": mirror, "fps": fps,
                    "source": "derived from training.data (one take: train + validation frames) and "
                              "training.config.validation_seconds"}
    return {"takes": [{"name": t, "train_s": None} for t in takes], "mirrored": mirror, "fps": fps,
            "source": "training.data.takes; the ranges are not recorded: every take counts as trained on whole"}


def trained_seconds(manifest: dict | None, take: str, start_s: float, end_s: float) -> float:
    """Seconds of ``[start_s, end_s]`` of take ``take`` (a file stem) that ``manifest``
    (:func:`training_manifest`) says the model was trained on."""
    if not isinstance(manifest, dict):
        return 0.0
    total = 0.0
    for entry in manifest.get("takes") or []:
        if not isinstance(entry, dict) or entry.get("name") != take:
            continue
        ranges = entry.get("train_s")
        if ranges is None:
            return float(end_s - start_s)
        for a, b in ranges:
            total += max(0.0, min(float(b), end_s) - max(float(a), start_s))
    return total


def _section(meta_path: Path, meta: dict, name: str) -> dict:
    value = meta.get(name)
    if not isinstance(value, dict):
        raise _fail(meta_path, f"{name!r} must be an object, got "
                               f"{'nothing' if value is None else type(value).__name__}")
    return value


def _int_field(meta_path: Path, d: dict, key: str, what: str, lo: int, hi: int) -> int:
    value = d.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise _fail(meta_path, f"{what} must be an integer from {lo} to {hi}, got {value!r}")
    return value


#: The largest magnitude a normalisation statistic may have: a motion mean or std beyond
#: 10 m is no body in centimetres, and no speech feature (MFCC, log energy, samples at full
#: scale) comes near it. A weight beyond 1e6 is a broken or hostile file, not a trained net.
MAX_NORMALISATION = {"speech": 1e4, "motion": 1e3}
MAX_WEIGHT = 1e6


def _vector(meta_path: Path, d: dict, key: str, dim: int, what: str, bound: float) -> np.ndarray:
    raw = d.get(key)
    if not isinstance(raw, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in raw):
        raise _fail(meta_path, f"{what} normalisation {key!r} missing or not a list of numbers")
    v = np.asarray(raw, dtype=np.float64)
    if v.shape != (dim,) or not np.isfinite(v).all():
        raise _fail(meta_path, f"{what} normalisation {key!r} must be {dim} finite numbers, got shape {v.shape}")
    if np.abs(v).max() > bound:
        raise _fail(meta_path, f"{what} normalisation {key!r} holds {np.abs(v).max():.3g}, beyond {bound:g} "
                               f"({'a body in cm' if what == 'motion' else 'any speech feature'})")
    return v.astype(np.float32)


def _standardiser(meta_path: Path, section: dict, dim: int, what: str) -> features.Standardiser:
    norm = section.get("normalisation") if isinstance(section, dict) else None
    if not isinstance(norm, dict):
        raise _fail(meta_path, f"{what} normalisation statistics missing")
    bound = MAX_NORMALISATION[what]
    std = _vector(meta_path, norm, "std", dim, what, bound)
    if (std <= 0).any():
        raise _fail(meta_path, f"{what} normalisation 'std' must be positive")
    return features.Standardiser(mean=_vector(meta_path, norm, "mean", dim, what, bound), std=std)


def _weight(path: Path, arrays: dict, key: str, shape: tuple) -> np.ndarray:
    """One kernel or bias of ``weights.npz``, checked: shape, dtype, finite, magnitude."""
    if key not in arrays:
        raise _fail(path, f"array {key!r} missing")
    arr = arrays[key]
    if arr.shape != shape:
        raise _fail(path, f"array {key!r} has shape {arr.shape}, expected {shape}")
    if arr.dtype not in (np.float32, np.float64):
        raise _fail(path, f"array {key!r} is {arr.dtype}; weights must be float32 or float64")
    if not np.isfinite(arr).all():
        raise _fail(path, f"array {key!r} holds NaN or Inf")
    if arr.size and np.abs(arr).max() > MAX_WEIGHT:
        raise _fail(path, f"array {key!r} holds {np.abs(arr).max():.3g}, beyond {MAX_WEIGHT:g}: not a trained network")
    return np.ascontiguousarray(arr, dtype=np.float32)


def load_model(model_dir: str | Path | None = None) -> GestureModel:
    """Load ``model.json`` + ``weights.npz`` from a folder (default: the bundled model).

    Raises ModelFileError naming the file for a missing folder or file, invalid JSON, an
    unknown format or format_version, missing or misshaped arrays, or non-finite weights.
    """
    model_dir = Path(model_dir) if model_dir is not None else DEFAULT_MODEL_DIR
    meta = read_model_json(model_dir)
    meta_path = model_dir / MODEL_JSON
    system = meta.get("system")
    speech, motion, nets_meta, config = (_section(meta_path, meta, name)
                                         for name in ("speech", "motion", "networks", "config"))
    context = _int_field(meta_path, config, "context", "config.context", 0, limits.MAX_CONTEXT_FRAMES)
    if system not in CHAINS:
        raise _fail(meta_path, f"unknown system {system!r}")
    kind = speech.get("kind")
    if kind not in SPEECH_DIMS:
        raise _fail(meta_path, f"unknown speech kind {kind!r}")
    if motion.get("joints") != list(JOINTS):
        raise _fail(meta_path, "motion joints differ from the 45 Trinity upper-body joints")
    dx = SPEECH_DIMS[kind]
    width = 2 * context + 1

    needed = list(CHAINS[system])
    if "postfilter_encoder" in nets_meta:
        needed += ["postfilter_encoder", "postfilter_decoder"]
    weights_path = model_dir / WEIGHTS_NPZ
    arrays = read_weights(weights_path)
    nets = {}
    for name in needed:
        spec = nets_meta.get(name)
        if not isinstance(spec, dict) or "sizes" not in spec:
            raise _fail(meta_path, f"network {name!r} missing from 'networks'")
        sizes = spec["sizes"]
        if (not isinstance(sizes, list) or len(sizes) < 2
                or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= limits.MAX_LAYER_WIDTH
                           for v in sizes)):
            raise _fail(meta_path, f"network {name!r}: sizes must be a list of at least two layer widths, "
                                   f"integers from 1 to {limits.MAX_LAYER_WIDTH}, got {sizes!r}")
        kernels, biases = [], []
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
            for suffix, shape, bucket in (("kernel", (a, b), kernels), ("bias", (b,), biases)):
                bucket.append(_weight(weights_path, arrays, f"{name}.{i}.{suffix}", shape))
        act = spec.get("activation", "tanh")
        if act not in ("tanh", "relu"):
            raise _fail(meta_path, f"network {name!r}: unknown activation {act!r}")
        nets[name] = Dense(tuple(kernels), tuple(biases), act)

    # The chain must fit together: speech window -> ... -> motion window.
    first = nets[needed[0]]
    if first.in_dim != width * dx:
        raise _fail(weights_path, f"{needed[0]} takes {first.in_dim} inputs, expected {width}x{dx} = {width * dx}")
    for prev, nxt in zip(CHAINS[system][:-1], CHAINS[system][1:]):
        if nets[prev].out_dim != nets[nxt].in_dim:
            raise _fail(weights_path, f"{prev} gives {nets[prev].out_dim} values but {nxt} takes {nets[nxt].in_dim}")
    if nets[CHAINS[system][-1]].out_dim != width * MOTION_DIM:
        raise _fail(weights_path, f"{CHAINS[system][-1]} gives {nets[CHAINS[system][-1]].out_dim} values, "
                                  f"expected {width}x{MOTION_DIM} = {width * MOTION_DIM}")
    pf_window = pf_hop = 0
    pf_residual = False
    if "postfilter_encoder" in nets:
        pf = config.get("postfilter", {})
        if not isinstance(pf, dict):
            raise _fail(meta_path, f"config.postfilter must be an object, got {type(pf).__name__}")
        pf_window = _int_field(meta_path, pf, "window", "config.postfilter.window", 1, limits.MAX_POSTFILTER_WINDOW)
        pf_hop = _int_field(meta_path, pf, "hop", "config.postfilter.hop", 1, limits.MAX_POSTFILTER_WINDOW)
        pf_residual = pf.get("residual", False)
        if not isinstance(pf_residual, bool):
            raise _fail(meta_path, f"config.postfilter.residual must be true or false, got {pf_residual!r}")
        if not 1 <= pf_hop <= pf_window:
            raise _fail(meta_path, f"postfilter needs 1 <= hop <= window, got {pf_hop}, {pf_window}")
        for name in ("postfilter_encoder", "postfilter_decoder"):
            dims = (nets[name].in_dim, nets[name].out_dim)
            if (name.endswith("encoder") and dims[0] != pf_window * MOTION_DIM) or \
               (name.endswith("decoder") and dims[1] != pf_window * MOTION_DIM):
                raise _fail(weights_path, f"{name} sizes {dims} do not fit a {pf_window}-frame window")

    return GestureModel(
        path=model_dir, meta=meta, system=system, speech_kind=kind, context=context,
        speech_norm=_standardiser(meta_path, speech, dx, "speech"),
        motion_norm=_standardiser(meta_path, motion, MOTION_DIM, "motion"),
        nets=nets, postfilter_window=pf_window, postfilter_hop=pf_hop, postfilter_residual=pf_residual,
    )


def read_weights(path: Path) -> dict[str, np.ndarray]:
    """Every array of a ``weights.npz`` (``allow_pickle=False``); ModelFileError naming the file."""
    if not path.is_file():
        raise _fail(path, "missing")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: npz[k] for k in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise _fail(path, f"not a readable .npz of plain arrays ({err})") from None


def read_network(model: GestureModel, name: str) -> Dense | None:
    """A network the runtime does not load (``motion_encoder`` g), read from ``weights.npz``.

    None when ``model.json`` lists no such network; ModelFileError naming the file when its
    arrays are missing or misshaped.
    """
    spec = model.meta.get("networks", {}).get(name)
    if not isinstance(spec, dict) or "sizes" not in spec:
        return None
    path = model.path / WEIGHTS_NPZ
    arrays = read_weights(path)
    sizes = [int(s) for s in spec["sizes"]]
    kernels, biases = [], []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        for suffix, shape, bucket in (("kernel", (a, b), kernels), ("bias", (b,), biases)):
            bucket.append(_weight(path, arrays, f"{name}.{i}.{suffix}", shape))
    return Dense(tuple(kernels), tuple(biases), spec.get("activation", "tanh"))


# --------------------------------------------------------------------------------------
# generation


class Generation:
    """Step-wise generation for one speech-feature sequence (one chunk per :meth:`step`).

    speech: ``(T, Dx)`` float32 features at 20 fps (from :meth:`GestureModel.speech_features`).
    After :meth:`step` has returned True, :attr:`result` holds positions ``(T, 45, 3)``.
    """

    def __init__(self, model: GestureModel, speech: np.ndarray, *, chunk_frames: int = 2048):
        speech = np.asarray(speech)
        dx = SPEECH_DIMS[model.speech_kind]
        if speech.ndim != 2 or speech.shape[1] != dx:
            raise FeatureError(f"speech features must be (T, {dx}) for a {model.speech_kind!r} model, "
                               f"got {speech.shape}")
        if speech.shape[0] == 0:
            raise FeatureError("no speech frames: the audio is shorter than one 20 fps feature frame")
        if not np.isfinite(speech).all():
            raise FeatureError("speech features hold NaN or Inf")
        if chunk_frames < 1:
            raise ValueError("chunk_frames must be >= 1")
        self.model = model
        self.speech = speech  # raw features; each chunk is standardised when it runs
        self.n_frames = int(speech.shape[0])
        self.chunk_frames = int(chunk_frames)
        self._frame_out = np.empty((self.n_frames, MOTION_DIM), np.float32)
        self._next = 0  # next output frame of the frame stage
        self._pf_windows: np.ndarray | None = None
        self._pf_next = 0
        self.result: np.ndarray | None = None
        n_pf = self._n_postfilter_chunks()
        self.total_steps = -(-self.n_frames // self.chunk_frames) + n_pf
        self.steps_done = 0

    @property
    def progress(self) -> float:
        """Fraction of the work done, 0..1."""
        return self.steps_done / self.total_steps if self.total_steps else 1.0

    @property
    def done(self) -> bool:
        return self.result is not None

    def _n_postfilter_chunks(self) -> int:
        if not self.model.postfilter_window:
            return 0
        # Count the windows the way features.frame_windows lays them out (a 1-channel dry run).
        probe = np.zeros((self.n_frames, 1), np.float32)
        n_windows = len(features.frame_windows(probe, self.model.postfilter_window, self.model.postfilter_hop))
        per = max(1, self.chunk_frames // self.model.postfilter_hop)
        return -(-n_windows // per)

    def step(self) -> bool:
        """Run one chunk; True once the result is ready."""
        if self.result is not None:
            return True
        if self._next < self.n_frames:
            self._frame_chunk()
        elif self.model.postfilter_window:
            self._postfilter_chunk()
        self.steps_done += 1
        if self._next >= self.n_frames and (not self.model.postfilter_window or self._pf_done):
            self._finish()
        return self.result is not None

    def _frame_chunk(self) -> None:
        # Output frames [a, b) need windows [a-w, b+w), which need speech frames [a-2w, b+2w);
        # inside the file those are real neighbours, at its ends the same edge padding as
        # features.stack_context gives one pass over the whole file.
        m, w, T = self.model, self.model.context, self.n_frames
        a = self._next
        b = min(T, a + self.chunk_frames)
        wa, wb = max(0, a - w), min(T, b + w)
        idx = np.clip(np.arange(wa - w, wb + w), 0, T - 1)
        speech = m.speech_norm.apply(self.speech[idx])  # (wb-wa+2w, Dx) float32
        windows = m.predict_frames(speech, wb - wa)
        merged = features.unstack_context(windows.reshape(wb - wa, m.width, MOTION_DIM))
        self._frame_out[a:b] = merged[a - wa: b - wa]
        self._next = b

    def _postfilter_chunk(self) -> None:
        m = self.model
        if self._pf_windows is None:
            self._pf_windows = features.frame_windows(self._frame_out, m.postfilter_window, m.postfilter_hop)
            self._pf_filtered = np.empty_like(self._pf_windows)
        n = len(self._pf_windows)
        per = max(1, self.chunk_frames // m.postfilter_hop)
        i, j = self._pf_next, min(n, self._pf_next + per)
        block = self._pf_windows[i:j].reshape(j - i, -1)
        self._pf_filtered[i:j] = m.filter_windows(block).reshape(j - i, m.postfilter_window, MOTION_DIM)
        self._pf_next = j

    @property
    def _pf_done(self) -> bool:
        return self._pf_windows is not None and self._pf_next >= len(self._pf_windows)

    def _finish(self) -> None:
        m = self.model
        out = self._frame_out
        if m.postfilter_window:
            out = features.overlap_add(self._pf_filtered, m.postfilter_hop, self.n_frames)
        positions = m.motion_norm.invert(out).astype(np.float32, copy=False)
        self.result = np.ascontiguousarray(positions.reshape(self.n_frames, N_JOINTS, 3))
        self._pf_windows = self._pf_filtered = None


def generate_from_features(model: GestureModel, speech: np.ndarray, *, chunk_frames: int = 2048,
                           progress: Callable[[float], None] | None = None,
                           cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Speech features ``(T, Dx)`` at 20 fps -> positions ``(T, 45, 3)`` float32 (see module doc).

    progress(fraction) is called after every chunk; cancel() is asked before every chunk
    and, when it returns True, GenerationCancelled is raised.
    """
    job = Generation(model, speech, chunk_frames=chunk_frames)
    while True:
        if cancel is not None and cancel():
            raise GenerationCancelled(f"cancelled after {job.steps_done} of {job.total_steps} chunks")
        finished = job.step()
        if progress is not None:
            progress(job.progress)
        if finished:
            return job.result


def generate(model: GestureModel, samples: np.ndarray, sr: int, *, chunk_frames: int = 2048,
             progress: Callable[[float], None] | None = None,
             cancel: Callable[[], bool] | None = None) -> np.ndarray:
    """Mono audio ``(n,)`` float32 at ``sr`` Hz -> positions ``(T, 45, 3)`` float32 at 20 fps.

    T is the number of 20 fps speech-feature frames of the audio. Raises AudioError /
    FeatureError (from :mod:`features`) for audio that cannot be used.
    """
    return generate_from_features(model, model.speech_features(samples, sr),
                                  chunk_frames=chunk_frames, progress=progress, cancel=cancel)


def mean_pose(model: GestureModel, n_frames: int) -> np.ndarray:
    """The mean-pose anchor: the model's training-set mean pose for ``n_frames`` frames, ``(T, 45, 3)`` float32."""
    if n_frames < 1:
        raise FeatureError(f"mean_pose needs at least one frame, got {n_frames}")
    pose = model.motion_norm.mean.reshape(1, N_JOINTS, 3).astype(np.float32)
    return np.repeat(pose, int(n_frames), axis=0)
