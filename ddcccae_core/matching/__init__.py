"""Motion matching: the D-DCCCAE prediction renders itself from real captured motion.

numpy only (runs inside Blender). The model (:mod:`runtime`) predicts *when and where* the
body moves; this module finds, in a :class:`~.library.MotionLibrary` of real capture, the
stretches of motion that move that way and plays them with seamless blends, so the output
has the amplitude and texture of the capture. ``docs/matching.md`` has the design, the
costs, the measured numbers and the limits. All positions are model space: ``(T, 45, 3)``
float32, Hips-relative, BVH axes (Y up), centimetres, 20 fps.

The pipeline for one speech-feature sequence ``(T, Dx)``:

1. **Query.** The model's output ``(T, 45, 3)`` (:class:`runtime.Generation`; its post-filter
   runs when the model has one) and/or its predicted motion embedding r(f(X)) ``(T, 32)``.
   Per frame: positions and velocities of the arms and head (``FEATURE_JOINTS``), or the
   embedding; each side standardised with **its own** statistics (the model moves with ~1/8
   of the capture's amplitude; matching raw amplitude would pick the stillest library frames).
   The library side is the same features of the library (g(Y) of its 7-frame windows for the
   embedding), computed once per generation.
2. **Search.** A decision every ``hop`` frames: which library frame to play the next ``hop``
   frames from. Per decision the ``candidates`` library windows nearest to the query window
   (``window`` frames looked ahead) are found in bounded chunks of query x library distances,
   plus the continuations of the states kept. A beam (Viterbi over the pruned candidates with
   each state's recent path) minimises match cost + transition cost (pose and velocity of
   the frame a cut leaves against the frame it enters) + a cut cost (set by ``variety``;
   continuing a clip costs nothing) + a reuse cost (a window played within the last
   ``reuse_seconds``). A small seeded jitter on the candidates' match costs makes seeds differ.
   Continuation never crosses a clip boundary (``library.clip_starts``); joints with
   ``joint_mask`` False take no part in any cost.
3. **Blending.** Inertialisation: at each cut the jump in position and velocity between the
   motion being left and the motion entered becomes an offset that decays with a critically
   damped spring (half-life ``blend_halflife``), so position and velocity stay continuous.
   A final limiter keeps every joint's speed at or below the library's maximum for that joint.

:func:`make_generation` returns a step-wise object with the :class:`runtime.Generation`
interface (progress, cancel between steps); :func:`generate` runs it with callbacks.
"""

from __future__ import annotations

from .activity import rest_frames
from .controls import library_loop, random_selection
from .generation import MatchedGeneration, apply_amplitude, generate, make_generation, run
from .options import (
    DEFAULT_STYLE,
    FPS,
    QUERIES,
    STYLES,
    MatchOptions,
    option_names,
)

__all__ = ["DEFAULT_STYLE", "FPS", "QUERIES", "STYLES", "MatchOptions",
           "MatchedGeneration", "apply_amplitude", "generate", "library_loop", "make_generation", "option_names",
           "random_selection", "rest_frames", "run"]
