"""Objective metrics: MSE, local CCA (the paper's Tables 1-2) and the GENEA numerical measures.

numpy only. Definitions, with the choices made where the sources are silent, are in
``docs/metrics.md``; the short version:

- :func:`mse`: mean squared error on motion standardised with the *training set's*
  per-dimension statistics (the paper's Table 2 values of ~1.0 only make sense there).
- :func:`local_cca`: CCA computed separately over consecutive local segments of a take
  (``segment`` frames each, 10 s at 20 fps) and averaged; each stream is first reduced to
  its ``max_dims`` leading principal components so that e.g. a 7 x 500 stacked waveform on a
  200-frame segment does not trivially reach 1.0.
- :func:`average_jerk`, :func:`average_acceleration`: mean norm of the 3rd / 2nd finite
  difference of joint positions, scaled by the frame rate to units/s^3 and units/s^2 (GENEA 2020
  ``calk_jerk_or_acceleration.py``).
- :func:`speed_values`, :func:`acceleration_values`, :func:`histogram`, :func:`shared_edges`,
  :func:`hellinger`: the GENEA "histogram of moving distance" comparison.
- :func:`wrist_amplitude`: per-axis standard deviation of the wrists over the shoulder width
  (compared as a ratio to natural motion's by the evaluation).
"""

from __future__ import annotations

import numpy as np

from ..common.errors import FeatureError
from ..speech import vad
from ..motion.skeleton import JOINT_INDEX, WRIST_JOINTS, wrist_speed  # noqa: F401 (wrist_speed: a measure here too)
from ..common.limits import MODEL_FPS

#: Default local-CCA segment length in frames (10 s at 20 fps).
LOCAL_CCA_SEGMENT = 200
#: Default number of principal components each stream keeps before the per-segment CCA.
LOCAL_CCA_MAX_DIMS = 8
#: Default ridge on each covariance, relative to its mean variance (trace / dims).
LOCAL_CCA_RIDGE = 1e-3

#: GENEA 2020 speed-histogram edges: 0..1 cm/frame in steps of 0.05 at 20 fps, i.e. 0..20 cm/s.
GENEA_SPEED_EDGES = np.arange(0.0, 21.0, 1.0)


# --------------------------------------------------------------------------- validation

def _as_2d(name: str, a, *, min_rows: int = 1) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2:
        raise FeatureError(f"{name}: expected a (T, D) array, got shape {a.shape}")
    if a.shape[0] < min_rows or a.shape[1] < 1:
        raise FeatureError(f"{name}: need at least {min_rows} frames and 1 dimension, got shape {a.shape}")
    if not np.isfinite(a).all():
        bad = int(np.argwhere(~np.isfinite(a))[0, 0])
        raise FeatureError(f"{name}: non-finite value (NaN/Inf) at frame {bad}")
    return a


def _as_positions(name: str, positions, *, min_frames: int) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[-1] != 3:
        raise FeatureError(f"{name}: expected positions of shape (T, J, 3), got {p.shape}")
    if p.shape[0] < min_frames:
        raise FeatureError(f"{name}: need at least {min_frames} frames, got {p.shape[0]}")
    if not np.isfinite(p).all():
        bad = int(np.argwhere(~np.isfinite(p))[0, 0])
        raise FeatureError(f"{name}: non-finite position (NaN/Inf) at frame {bad}")
    return p


def _check_fps(fps: float) -> float:
    fps = float(fps)
    if not np.isfinite(fps) or fps <= 0:
        raise FeatureError(f"frame rate must be a positive number, got {fps}")
    return fps


# --------------------------------------------------------------------------- MSE

def mse(pred, target, *, std=None) -> float:
    """Mean squared error between predicted and ground-truth motion.

    pred, target: same shape, e.g. ``(T, 45, 3)`` positions or ``(T, 135)`` flattened, in the
    corpus's units. std: the *training set's* per-dimension standard deviation, broadcastable to
    the trailing dimensions (``(45, 3)`` or ``(135,)``); the error is then measured in training
    standard deviations, as in the paper's Table 2 (the mean cancels in the difference). Without
    ``std`` the error is in squared corpus units. Returns the mean over every element.
    """
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    if p.shape != t.shape:
        raise FeatureError(f"mse: prediction shape {p.shape} differs from target shape {t.shape}")
    if p.size == 0:
        raise FeatureError("mse: empty arrays")
    if not (np.isfinite(p).all() and np.isfinite(t).all()):
        raise FeatureError("mse: non-finite value (NaN/Inf) in prediction or target")
    diff = p - t
    if std is not None:
        s = np.asarray(std, dtype=np.float64)
        try:
            np.broadcast_shapes(s.shape, p.shape[1:])
        except ValueError:
            raise FeatureError(f"mse: std of shape {s.shape} does not fit frames of shape {p.shape[1:]}") from None
        if not (np.isfinite(s).all() and (s > 0).all()):
            raise FeatureError("mse: std must be finite and positive (floor constant dimensions first)")
        diff = diff / s
    return float(np.mean(diff * diff))


# --------------------------------------------------------------------------- local CCA

def principal_scores(a, max_dims: int | None = LOCAL_CCA_MAX_DIMS) -> np.ndarray:
    """Standardise columns over the whole input and keep the leading principal components.

    a: ``(T, D)``. Returns ``(T, k)`` float64, ``k = min(D, max_dims, numerical rank)``
    (``max_dims=None``: all); constant columns (e.g. BEAT's still spine joints) carry no
    variance and drop out here. This is step 1-2 of :func:`local_cca`: reducing once and then
    calling it with ``max_dims=None`` gives the same value (CCA is invariant to invertible
    linear maps of either stream), which saves the reduction when one stream is reused.
    """
    # one float64 working copy, standardised in place (a 10-min take of stacked waveform is 3500 wide)
    a = np.array(_as_2d("principal_scores", a), dtype=np.float64, copy=True)
    a -= a.mean(axis=0)
    sd = a.std(axis=0)
    keep = sd > 1e-8 * max(float(sd.max()), 1e-300)
    if not keep.all():
        a = a[:, keep]
    a /= sd[keep]
    if a.shape[1] == 0:
        return a
    n, d = a.shape
    want = d if max_dims is None else min(d, int(max_dims))
    if min(n, d) > 4 * want + 64:
        basis, s = _leading_subspace(a, want)
    else:
        _, s, vt = np.linalg.svd(a, full_matrices=False)
        basis = vt.T
    rank = int(np.sum(s > s[0] * 1e-6)) if s[0] > 0 else 0
    return a @ basis[:, :min(rank, want)]


def _leading_subspace(a: np.ndarray, k: int, *, first_check: int = 8, step: int = 4,
                      max_blocks: int = 16, tol: float = 1e-6):
    """Leading ``k`` right singular vectors of ``a`` (T, D) by block Krylov iteration.

    Raw-waveform features have a nearly flat spectrum (the top singular values of a stacked
    4 kHz waveform lie within 10 %), where plain subspace iteration needs ~40 passes and a full
    SVD of 12000 x 3500 takes ~50 s. Block Krylov with Rayleigh-Ritz (Musco & Musco 2015)
    converges in ~12 blocks on such data: blocks are added until the Ritz subspace stops moving
    (smallest cosine of the principal angles to the previous estimate above ``1 - tol``), at
    most ``max_blocks`` (white noise has no leading subspace to converge to). The products with
    ``a`` run in float32 (twice as fast; the subspace, not the scores, comes from them). The
    start is seeded, so the result is deterministic.
    Returns (basis ``(D, k)`` float64 orthonormal, singular values ``(k,)``), descending.
    """
    a32 = np.asarray(a, dtype=np.float32)
    rng = np.random.default_rng(0)
    width = k + 8
    q = (a32.T @ (a32 @ rng.standard_normal((a.shape[1], width)).astype(np.float32))).astype(np.float64)
    blocks: list[np.ndarray] = []
    images: list[np.ndarray] = []          # a @ block, kept so the Ritz step needs no new product
    previous = None
    while True:
        for _ in range(2):                  # block Gram-Schmidt, twice for orthogonality in float64
            for b in blocks:
                q -= b @ (b.T @ q)
            q, _ = np.linalg.qr(q)
        blocks.append(q)
        images.append((a32 @ q.astype(np.float32)).astype(np.float64))
        n = len(blocks)
        if n >= first_check and ((n - first_check) % step == 0 or n >= max_blocks):
            ak = np.concatenate(images, axis=1)                       # a @ K, K = [blocks]
            w, v = np.linalg.eigh(ak.T @ ak)                          # Ritz values, ascending
            basis = np.concatenate(blocks, axis=1) @ v[:, ::-1][:, :k]
            if n >= max_blocks or (previous is not None
                                   and np.linalg.svd(previous.T @ basis, compute_uv=False).min() > 1.0 - tol):
                return basis, np.sqrt(np.maximum(w[::-1][:k], 0.0))
            previous = basis
        q = (a32.T @ images[-1].astype(np.float32)).astype(np.float64)


def segment_starts(n_frames: int, segment: int) -> tuple[np.ndarray, int]:
    """First frames and common length of the local-CCA segments of a take.

    ``n = ceil(n_frames / segment)`` segments of exactly ``segment`` frames, their starts spread
    evenly from frame 0 to ``n_frames - segment`` so that every frame is covered and neighbours
    overlap by less than one segment. Equal lengths keep the values of takes of different
    durations comparable (the level a CCA reaches by chance depends on the segment length).
    A take shorter than ``segment`` is one segment of all its frames.
    Returns ``(starts (n,) int64, length)``.
    """
    n_frames, segment = int(n_frames), int(segment)
    if n_frames <= segment:
        return np.zeros(1, dtype=np.int64), n_frames
    n = -(-n_frames // segment)
    return np.round(np.linspace(0, n_frames - segment, n)).astype(np.int64), segment


def local_cca_segments(x, y, *, segment: int = LOCAL_CCA_SEGMENT, max_dims: int | None = LOCAL_CCA_MAX_DIMS,
                       ridge: float = LOCAL_CCA_RIDGE, n_components: int = 1) -> np.ndarray:
    """Canonical correlations of each local segment (see :func:`local_cca`).

    x: ``(T, Dx)``, y: ``(T, Dy)``, frame-aligned (same T, any rate). Returns ``(n_segments,)``
    float64: per segment, the mean of its ``n_components`` largest canonical correlations, in [0, 1].
    """
    x = _as_2d("local_cca x", x)
    y = _as_2d("local_cca y", y)
    if x.shape[0] != y.shape[0]:
        raise FeatureError(f"local_cca: x has {x.shape[0]} frames but y has {y.shape[0]}")
    if int(segment) < 3:
        raise FeatureError(f"local_cca: segment must be at least 3 frames, got {segment}")
    if ridge < 0 or not np.isfinite(ridge):
        raise FeatureError(f"local_cca: ridge must be >= 0, got {ridge}")
    if x.shape[0] < 3:
        raise FeatureError(f"local_cca: need at least 3 frames, got {x.shape[0]}")
    xs, ys = principal_scores(x, max_dims), principal_scores(y, max_dims)
    starts, length = segment_starts(x.shape[0], segment)
    kx, ky = xs.shape[1], ys.shape[1]
    k = min(kx, ky, int(n_components))
    if k < 1:
        # a stream without any variance has no correlation with anything
        return np.zeros(len(starts))

    # All segments at once: (S, L, K) gathered frames, centred per segment, batched covariances.
    z = np.concatenate([xs, ys], axis=1)[starts[:, None] + np.arange(length)]
    z = z - z.mean(axis=1, keepdims=True)
    cov = np.einsum("slk,slm->skm", z, z) / length
    cxx, cyy, cxy = cov[:, :kx, :kx], cov[:, kx:, kx:], cov[:, :kx, kx:]

    def inv_sqrt(c: np.ndarray) -> np.ndarray:
        dim = c.shape[-1]
        scale = np.trace(c, axis1=1, axis2=2) / dim                      # mean variance per segment
        c = c + (ridge * scale + 1e-12)[:, None, None] * np.eye(dim)
        w, v = np.linalg.eigh(c)
        w = np.maximum(w, 1e-12 * np.maximum(scale, 1e-300)[:, None])
        return (v / np.sqrt(w)[:, None, :]) @ np.swapaxes(v, 1, 2)

    m = inv_sqrt(cxx) @ cxy @ inv_sqrt(cyy)
    rho = np.linalg.svd(m, compute_uv=False)[:, :k]                    # descending
    return np.clip(rho, 0.0, 1.0).mean(axis=1)


def local_cca(x, y, *, segment: int = LOCAL_CCA_SEGMENT, max_dims: int | None = LOCAL_CCA_MAX_DIMS,
              ridge: float = LOCAL_CCA_RIDGE, n_components: int = 1) -> float:
    """Local canonical correlation between two frame-aligned streams of one take.

    x: ``(T, Dx)`` (e.g. stacked speech features), y: ``(T, Dy)`` (e.g. 135-d motion), same T.
    Each stream is standardised over the take and reduced to its ``max_dims`` leading principal
    components (``None``: keep all); the take is cut into segments of ``segment`` frames
    (:func:`segment_starts`: consecutive, evenly spread, covering every frame); in each segment the canonical correlations are
    computed with a ridge of ``ridge`` x mean variance on both covariances; the result is the mean
    over segments of the ``n_components`` largest correlations (default: the first). In [0, 1].
    Raises FeatureError on mismatched lengths, wrong rank, NaN/Inf or fewer than 3 frames.
    """
    return float(local_cca_segments(x, y, segment=segment, max_dims=max_dims, ridge=ridge,
                                    n_components=n_components).mean())


# --------------------------------------------------------------------------- GENEA numerical measures

def average_jerk(positions, fps: float = MODEL_FPS) -> float:
    """Average jerk: mean over joints and frames of ``|| d^3 p / dt^3 ||``, in units/s^3.

    positions: ``(T, J, 3)`` joint positions (any units, e.g. cm), sampled at ``fps`` Hz, T >= 4.
    The derivative is the plain 3rd finite difference times ``fps**3`` (GENEA 2020 definition).
    """
    fps = _check_fps(fps)
    p = _as_positions("average_jerk", positions, min_frames=4)
    return float(np.linalg.norm(np.diff(p, n=3, axis=0), axis=-1).mean() * fps ** 3)


def average_acceleration(positions, fps: float = MODEL_FPS) -> float:
    """Average acceleration: mean over joints and frames of ``|| d^2 p / dt^2 ||``, in units/s^2.

    positions: ``(T, J, 3)`` at ``fps`` Hz, T >= 3; 2nd finite difference times ``fps**2``.
    """
    fps = _check_fps(fps)
    p = _as_positions("average_acceleration", positions, min_frames=3)
    return float(np.linalg.norm(np.diff(p, n=2, axis=0), axis=-1).mean() * fps ** 2)


def speed_values(positions, fps: float = MODEL_FPS) -> np.ndarray:
    """Joint speeds ``|| dp/dt ||`` between adjacent frames, in units/s: ``(T - 1, J)``."""
    fps = _check_fps(fps)
    p = _as_positions("speed_values", positions, min_frames=2)
    return np.linalg.norm(np.diff(p, n=1, axis=0), axis=-1) * fps


def acceleration_values(positions, fps: float = MODEL_FPS) -> np.ndarray:
    """Joint acceleration magnitudes ``|| d^2p/dt^2 ||``, in units/s^2: ``(T - 2, J)``."""
    fps = _check_fps(fps)
    p = _as_positions("acceleration_values", positions, min_frames=3)
    return np.linalg.norm(np.diff(p, n=2, axis=0), axis=-1) * fps ** 2


def shared_edges(*values, n_bins: int = 20, quantile: float = 0.99) -> np.ndarray:
    """Histogram edges shared by every motion being compared.

    values: arrays of magnitudes (e.g. from :func:`speed_values` of the reference and of a
    system). The edges run from 0 to the ``quantile`` of all values pooled (so a few outlier
    frames do not squeeze every other value into the first bin) in ``n_bins`` equal bins.
    Returns ``(n_bins + 1,)`` float64.
    """
    if not values:
        raise FeatureError("shared_edges: no values given")
    pooled = np.concatenate([np.asarray(v, dtype=np.float64).ravel() for v in values])
    if pooled.size == 0 or not np.isfinite(pooled).all():
        raise FeatureError("shared_edges: values are empty or contain NaN/Inf")
    top = float(np.quantile(pooled, quantile))
    if top <= 0:
        top = float(pooled.max()) or 1.0
    return np.linspace(0.0, top, int(n_bins) + 1)


def histogram(values, edges) -> np.ndarray:
    """Counts of ``values`` in the bins ``edges`` (``(B + 1,)`` increasing): ``(B,)`` float64.

    As in the GENEA scripts (``np.histogram``), values outside the edges are not counted; the
    last bin includes its right edge.
    """
    edges = np.asarray(edges, dtype=np.float64)
    if edges.ndim != 1 or edges.size < 2 or not (np.diff(edges) > 0).all():
        raise FeatureError(f"histogram: edges must be 1-D and strictly increasing, got {edges!r}")
    counts, _ = np.histogram(np.asarray(values, dtype=np.float64).ravel(), bins=edges)
    return counts.astype(np.float64)


def hellinger(hist_a, hist_b) -> float:
    """Hellinger distance between two histograms over the same bins, in [0, 1].

    Each histogram is normalised to sum 1; ``H = sqrt(1 - sum_i sqrt(p_i q_i))``
    (GENEA ``hellinger_distance.py``): 0 for identical shapes, 1 for disjoint support.
    """
    a = np.asarray(hist_a, dtype=np.float64)
    b = np.asarray(hist_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise FeatureError(f"hellinger: histograms must be 1-D of the same length, got {a.shape} and {b.shape}")
    if (a < 0).any() or (b < 0).any() or not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise FeatureError("hellinger: histogram counts must be finite and non-negative")
    if a.sum() <= 0 or b.sum() <= 0:
        raise FeatureError("hellinger: a histogram is empty (every value fell outside the bin edges?)")
    bc = np.sum(np.sqrt((a / a.sum()) * (b / b.sum())))
    return float(np.sqrt(max(0.0, 1.0 - bc)))



#: Joints whose per-axis spread :func:`wrist_amplitude` measures, and the two that give the
#: shoulder width (the upper-arm joints: Trinity's ``*Shoulder`` joints are the clavicles'
#: roots and sit together on the spine).
SHOULDER_JOINTS = ("RightArm", "LeftArm")


def wrist_amplitude(positions) -> float:
    """Wrist amplitude: mean over both wrists and the 3 axes of the wrist position's standard
    deviation over the frames, divided by the mean shoulder width. Dimensionless.

    positions: ``(T, 45, 3)`` model-space positions (Hips-relative, any units), T >= 2.
    Dividing by the shoulder width makes bodies of any size (and any units) comparable;
    the evaluation reports it as a ratio to natural motion's (1 = the capture's amplitude).
    """
    from ..motion.skeleton import N_JOINTS

    p = _as_positions("wrist_amplitude", positions, min_frames=2)
    if p.shape[1] != N_JOINTS:
        raise FeatureError(f"wrist_amplitude: expected the {N_JOINTS} model joints, got {p.shape[1]}")
    wrists = p[:, [JOINT_INDEX[j] for j in WRIST_JOINTS]]
    a, b = (JOINT_INDEX[j] for j in SHOULDER_JOINTS)
    width = float(np.linalg.norm(p[:, a] - p[:, b], axis=-1).mean())
    if not width > 0:
        raise FeatureError("wrist_amplitude: the shoulders coincide (shoulder width 0)")
    return float(wrists.std(axis=0).mean() / width)


# --------------------------------------------------------------------------------------
# Speech-following measures (docs/metrics.md, "Motion that follows the speech")

#: A pause frame: its log RMS energy lies more than ln 30 below the file's 95th percentile ...
PAUSE_BELOW = float(np.log(30.0))
#: ... in a run of at least this many seconds.
PAUSE_MIN_S = 1.0
#: Envelopes are moving means over this many seconds.
ENVELOPE_S = 0.5




def longest_still(positions, moving, *, threshold: float = 1e-3) -> int:
    """The longest run of frames (20 fps) in which a joint that ``moving`` ``(45,)`` bool marks
    moves less than ``threshold`` cm per frame: a frozen pose shows as a long run."""
    p = _as_positions("positions", positions, min_frames=2).astype(np.float64)
    still = np.sqrt((np.diff(p, axis=0) ** 2).sum(axis=2))[:, np.asarray(moving, bool)] < threshold
    return max((b - a for col in still.T for a, b in vad.runs(col)), default=0)


def log_energy(samples, sr: int, n_frames: int) -> np.ndarray:
    """``(n_frames,)`` log RMS energy of the 50 ms frames ``[t/20, t/20 + 0.05)`` of mono audio."""
    x = np.asarray(samples, dtype=np.float64).reshape(-1)
    hop = sr / 20.0
    out = np.full(int(n_frames), np.log(1e-10))
    for t in range(int(n_frames)):
        f = x[int(round(t * hop)):int(round((t + 1) * hop))]
        if len(f):
            out[t] = 0.5 * np.log(np.mean(f * f) + 1e-20)
    return out


def energy_pauses(energy) -> np.ndarray:
    """``(T,)`` bool: frames in pauses (energy more than ln 30 below the 95th percentile, runs
    of at least 1 s at 20 fps)."""
    e = np.asarray(energy, dtype=np.float64)
    low = e < np.percentile(e, 95.0) - PAUSE_BELOW
    out = np.zeros(len(e), bool)
    for a, b in vad.pauses(~low, PAUSE_MIN_S):  # runs of low frames, 1 s and longer
        out[a:b] = True
    return out


def _moving_mean(x: np.ndarray, n: int) -> np.ndarray:
    k = np.ones(max(1, n)) / max(1, n)
    return np.convolve(x, k, mode="valid")


def speech_following(positions, energy) -> dict:
    """How motion follows the voice. positions ``(T, 45, 3)`` cm at 20 fps; energy ``(T,)``
    (:func:`log_energy` of the same audio). Returns ``pause_ratio`` (mean wrist speed in
    pauses ≥ 1 s ÷ elsewhere; NaN without such pauses), ``energy_correlation`` (Pearson r of the
    0.5 s moving means of wrist speed and log energy), ``pause_speed`` and ``speech_speed``
    (cm per frame)."""
    v = wrist_speed(positions)
    e = np.asarray(energy, dtype=np.float64)[: len(v) + 1]
    pause = energy_pauses(e)[1:len(v) + 1]
    n = int(round(ENVELOPE_S * 20))
    ev, ee = _moving_mean(v, n), _moving_mean(e[1:len(v) + 1], n)
    r = float(np.corrcoef(ev, ee)[0, 1]) if len(ev) > 2 and ev.std() > 0 and ee.std() > 0 else float("nan")
    sp = float(v[pause].mean()) if pause.any() else float("nan")
    ss = float(v[~pause].mean()) if (~pause).any() else float("nan")
    return {"pause_ratio": sp / ss if pause.any() and ss > 0 else float("nan"),
            "energy_correlation": r, "pause_speed": sp, "speech_speed": ss}


def same_moment_fraction(generated: np.ndarray, natural: np.ndarray, first_frame: int, *,
                         within: int = 10) -> float:
    """How much of ``generated`` replays the capture of the same moment (docs/stimuli.md,
    "Leakage"): the fraction of its frames whose nearest frame of ``natural`` (Euclidean
    over all joints) lies within ``within`` frames of the same time.

    generated: ``(T, 45, 3)`` motion whose frame ``i`` shows time ``first_frame + i`` of
    ``natural`` ``(N, 45, 3)`` (the whole take, same rate and space). A matcher that does
    not see the answer scores about ``(2 within + 1) / N`` (chance); one replaying the
    capture, near 1.
    """
    g = np.asarray(generated, dtype=np.float64).reshape(len(generated), -1)
    n = np.asarray(natural, dtype=np.float64).reshape(len(natural), -1)
    if len(g) == 0 or len(n) == 0 or g.shape[1] != n.shape[1]:
        raise FeatureError(f"same_moment_fraction needs two non-empty motions of one skeleton, got "
                           f"{np.shape(generated)} and {np.shape(natural)}")
    nearest = np.empty(len(g), np.int64)
    nn = (n ** 2).sum(axis=1)
    for a in range(0, len(g), 2048):  # bounded (chunk x N) distance blocks
        block = g[a:a + 2048]
        nearest[a:a + 2048] = (nn[None, :] - 2.0 * block @ n.T).argmin(axis=1)
    moment = int(first_frame) + np.arange(len(g))
    return float(np.mean(np.abs(nearest - moment) <= int(within)))
