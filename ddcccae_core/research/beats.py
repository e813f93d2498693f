"""Beat consistency (BC, BEAT 2022 / EMAGE 2024) and diversity (L1div) of upper-body motion.

numpy (and scipy for local minima); the audio onsets come from ``librosa`` (research
environment only, imported inside :func:`audio_onsets`). Definitions and the differences from
the references are in ``docs/metrics.md``.

- Audio onsets: ``librosa.onset.onset_detect(y, sr, units="time")`` with librosa's defaults
  (hop 512 samples), as BEAT and EMAGE call it; seconds from the start of the audio.
- Motion beats, per joint: local minima of the joint's speed (central difference, cm/s at
  frame ``t``, time ``t / fps``) that are strict minima over ``order`` frames on each side and
  where the joint moves: its largest speed within those ``order`` frames is at least
  ``threshold`` cm/s (a still joint has no beats).
- BC: for every audio onset, ``exp(-d^2 / (2 sigma^2))`` with ``d`` the distance to the
  joint's nearest motion beat; the mean over onsets, then over the joints (a joint without any
  beat scores 0 for every onset). In [0, 1], 1 = a beat on every onset.
- L1div: mean over frames, joints and axes of ``|p - mean over frames of p|`` (corpus units, cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..common.errors import AudioError, FeatureError
from ..motion.skeleton import JOINT_INDEX

#: EMAGE's upper-body joints (spine, neck, head, collars, shoulders, elbows, wrists), in
#: Trinity names: the fingers are left out, as there.
BEAT_JOINTS = ("Spine", "Spine1", "Spine2", "Spine3", "Neck", "Head",
               "RightShoulder", "RightArm", "RightForeArm", "RightHand",
               "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand")
SIGMA = 0.3      # s (BEAT, EMAGE)
ORDER = 4        # frames each side at 20 fps = 0.2 s (EMAGE: 7 at 30 fps = 0.23 s)
THRESHOLD = 5.0  # cm/s: a minimum counts where the joint moves faster than this around it


@dataclass(frozen=True)
class Variant:
    """The settings a BC value depends on (printed beside it)."""

    sigma: float = SIGMA
    order: int = ORDER
    threshold: float = THRESHOLD
    joints: tuple[str, ...] = BEAT_JOINTS

    def describe(self, fps: float = 20.0) -> str:
        return (f"BC: sigma {self.sigma:g} s, motion beats = speed minima over ±{self.order} frames "
                f"({self.order / fps:g} s) moving >= {self.threshold:g} cm/s, {len(self.joints)} joints, "
                f"averaged over audio onsets (librosa onset_detect defaults), then over joints")


def audio_onsets(samples: np.ndarray, sr: int) -> np.ndarray:
    """Onset times ``(K,)`` float64 seconds of mono audio ``(n,)`` (librosa's onset detector)."""
    import librosa  # research environment only

    y = np.asarray(samples, dtype=np.float32)
    if y.ndim != 1 or len(y) == 0 or not np.isfinite(y).all():
        raise AudioError(f"onsets need finite mono audio, got shape {y.shape}")
    return np.asarray(librosa.onset.onset_detect(y=y, sr=int(sr), units="time"), dtype=np.float64)


def _positions(positions) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (45, 3):
        raise FeatureError(f"expected positions of shape (T, 45, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise FeatureError(f"non-finite position (NaN/Inf) at frame {int(np.argwhere(~np.isfinite(p))[0, 0])}")
    return p


def joint_speed(positions, fps: float = 20.0, joints=BEAT_JOINTS) -> np.ndarray:
    """Central-difference speed ``(T, J)`` in units/s at every frame (edges repeat their neighbour)."""
    p = _positions(positions)[:, [JOINT_INDEX[j] for j in joints]]
    if len(p) < 3:
        raise FeatureError(f"beats need at least 3 frames, got {len(p)}")
    v = np.linalg.norm(p[2:] - p[:-2], axis=-1) * (fps / 2.0)
    return np.concatenate([v[:1], v, v[-1:]])


def motion_beats(positions, fps: float = 20.0, variant: Variant = Variant()) -> list[np.ndarray]:
    """Beat times in seconds, one ``(B_j,)`` array per joint of ``variant.joints``."""
    from scipy.signal import argrelextrema

    v = joint_speed(positions, fps, variant.joints)
    k = int(variant.order)
    if k < 1:
        raise FeatureError(f"beat order must be at least 1 frame, got {variant.order}")
    out = []
    pad = np.pad(v, ((k, k), (0, 0)), mode="edge")
    peak = np.lib.stride_tricks.sliding_window_view(pad, 2 * k + 1, axis=0).max(axis=-1)  # (T, J)
    for j in range(v.shape[1]):
        idx = argrelextrema(v[:, j], np.less, order=k)[0]
        idx = idx[peak[idx, j] >= variant.threshold]
        out.append(idx / float(fps))
    return out


def onset_scores(onsets: np.ndarray, beats: list[np.ndarray], sigma: float = SIGMA) -> np.ndarray:
    """``(J, K)``: for every joint's beat times and every onset, ``exp(-d^2 / 2 sigma^2)`` with
    ``d`` the distance to the joint's nearest beat (0 for a joint without beats)."""
    onsets = np.asarray(onsets, dtype=np.float64)
    if not sigma > 0:
        raise FeatureError(f"BC sigma must be positive, got {sigma}")
    out = np.zeros((len(beats), len(onsets)))
    for j, b in enumerate(beats):
        if len(b) == 0 or len(onsets) == 0:
            continue
        b = np.sort(b)
        i = np.searchsorted(b, onsets)
        d = np.minimum(np.abs(onsets - b[np.clip(i - 1, 0, len(b) - 1)]), np.abs(onsets - b[np.clip(i, 0, len(b) - 1)]))
        out[j] = np.exp(-d * d / (2.0 * sigma * sigma))
    return out


def consistency(onsets: np.ndarray, beats: list[np.ndarray], sigma: float = SIGMA) -> float:
    """BC of onset times ``(K,)`` and per-joint beat times: mean over joints of the mean over
    onsets of ``exp(-d^2 / 2 sigma^2)``. NaN without onsets or joints."""
    scores = onset_scores(onsets, beats, sigma)
    return float(scores.mean()) if scores.size else float("nan")


def _part_onsets(positions: np.ndarray, onsets, fps: float) -> np.ndarray:
    onsets = np.asarray(onsets, dtype=np.float64)
    return onsets[(onsets >= 0) & (onsets <= (len(positions) - 1) / fps)]


def pooled_consistency(parts, onsets, fps: float = 20.0, variant: Variant = Variant()) -> float:
    """BC over several parts: motions ``[(T_i, 45, 3)]`` with their onset times ``[(K_i,)]`` (s from
    each part's start); every onset of every part weighs the same. NaN without onsets."""
    rows = [onset_scores(_part_onsets(p, o, fps), motion_beats(p, fps, variant), variant.sigma)
            for p, o in zip(parts, onsets)]
    rows = [r for r in rows if r.size]
    return float(np.concatenate(rows, axis=1).mean()) if rows else float("nan")


def beat_consistency(positions, onsets: np.ndarray, fps: float = 20.0, variant: Variant = Variant()) -> float:
    """BC of motion ``(T, 45, 3)`` at ``fps`` against onset times (s, same time origin); onsets
    after the motion's end are ignored."""
    p = _positions(positions)
    return consistency(_part_onsets(p, onsets, fps), motion_beats(p, fps, variant), variant.sigma)


def l1_diversity(positions) -> float:
    """L1div: mean absolute deviation of the joint positions from their mean over the frames
    (``(T, 45, 3)``, corpus units: cm for BEAT and Trinity). A still pose gives 0 (to rounding)."""
    p = _positions(positions)
    return float(np.abs(p - p.mean(axis=0)).mean())
