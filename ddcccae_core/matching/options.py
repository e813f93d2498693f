"""Motion matching's options and constants: the styles, the search and blend settings
(:class:`MatchOptions`, each field checked once), and the costs that shape a search.

numpy only (runs inside Blender). Rates: 20 fps (``FPS``, the model's). ``docs/matching.md``
has the measurements behind every default.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from ..common import limits
from ..common.errors import GestureError
from ..model import runtime


STYLES = ("matched", "model")


DEFAULT_STYLE = "matched"


QUERIES = ("motion", "embedding", "both")


FPS = runtime.FPS


#: Joints whose positions and velocities describe a gesture for the search (arms and head),
#: with the weight each gets in the costs. Wrists carry a gesture, elbows its shape, the head
#: its beat.
FEATURE_JOINTS: dict[str, float] = {
    "RightHand": 1.0, "LeftHand": 1.0, "RightForeArm": 0.6, "LeftForeArm": 0.6, "Head": 0.3,
}


#: A library without these (joint_mask False) cannot be matched: they are what gestures are.
REQUIRED_JOINTS = ("RightForeArm", "RightHand", "LeftForeArm", "LeftHand")


#: Query-window frames compared, as offsets from the decision frame (the window looks ahead).
_BLOCK = 64  # decisions per distance block: fixed, so chunking never changes a result


#: At most this many library frames are cut targets per decision (a larger library uses every
#: n-th valid start; its continuations stay exact). 24,000 frames = 20 minutes at 20 fps.
CUT_TARGETS = 24_000


#: Gesture preparation starts this long before the voice, retraction this long after its end
#: (seconds; docs/matching.md, "Pauses and activity", has the measurement).
PREPARE_S = 0.2


RETRACT_S = 0.2


#: Half-life (s) of the blends into and out of rest: a retraction takes longer than a cut.
REST_HALFLIFE = 0.3


#: Share of the activity cost a continuation pays: all of it (measured: a free continuation
#: keeps playing a clip whose speed no longer fits the voice; docs/matching.md).
CONTINUE_ACTIVITY = 1.0


#: Cost of playing, at a decision, a library frame within ``hop`` frames of what another
#: character plays at the same decision (``make_generation(avoid=)``): as the reuse cost.
AVOID_COST = 2.0


#: Cost that keeps idle clips out of speech and gestures out of rest.
_MODE_COST = 1e3


@dataclass(frozen=True)
class MatchOptions:
    """How the search trades the costs off. Defaults measured on the BEAT validation part
    (``docs/matching.md``, "Measured") and frozen there.

    variety: 0..1; 0 favours long continuous clips (few cuts), 1 frequent cuts. Sets the cut
        cost between ``cut_cost_max`` (variety 0) and ``cut_cost_min`` (variety 1).
    seed: any int in 0..2**32-1; the same seed gives the same motion.
    query: "motion" (the model's output positions), "embedding" (r(f(X)) against g(Y)) or
        "both" (``embedding_weight`` of the embedding cost, the rest motion).
    hop: frames between two decisions (a clip is played for at least this long).
    window: frames of the query compared per decision (looks ahead of the decision frame).
    candidates: library windows kept per decision by match cost (top-K), plus continuations.
    beam: search states kept per decision.
    transition_weight: weight of the pose + velocity jump at a cut.
    reuse_cost, reuse_seconds: the cost of playing a window again within that time.
    jitter: standard deviation of the seeded noise on the candidates' match costs.
    blend_halflife: seconds for the inertialisation offset to halve.
    rest: rest in pauses: in a pause of at least ``pause_seconds`` the character plays the
        library's idle clips (a person standing) from ``RETRACT_S`` after the voice stops to
        ``PREPARE_S`` before it starts again; shorter pauses flow on (docs/matching.md,
        "Pauses and activity"). Needs the voice activity (``make_generation(voice=)``).
    pause_seconds: the shortest pause (s) in which the hands settle to rest, 0.3..10.
    activity_weight: weight of the activity cost, how far a candidate window's wrist speed
        (log, in library standard deviations) lies from the speed the prediction asks for.
    speech_weight: 0..1, the share of the match cost that compares the input speech (its
        MFCC, own-standardised) with the library's own speech (a library built with
        ``--speech``); 0 = motion only (the default: docs/matching.md, "Libraries with their
        speech").
    shape: 0..1, how far the match cost compares the *shape* of a window rather than its size:
        each query and library window feature is divided by its length to the power ``shape``
        (1: unit length, the cost is 2 − 2·cosine; 0: plain distances, where, when the query
        says little, the windows nearest the library's mean, the still ones, win).
    """

    variety: float = 0.5
    seed: int = 0
    query: str = "motion"
    embedding_weight: float = 0.5
    hop: int = 5
    window: int = 10
    candidates: int = 48
    beam: int = 24
    transition_weight: float = 2.0
    cut_cost_min: float = 0.05
    cut_cost_max: float = 1.5
    reuse_cost: float = 2.0
    reuse_seconds: float = 4.0
    jitter: float = 0.1
    blend_halflife: float = 0.25
    shape: float = 0.6
    rest: bool = True
    pause_seconds: float = 0.7
    activity_weight: float = 0.35
    speech_weight: float = 0.0

    @property
    def cut_cost(self) -> float:
        """The cost of one cut at this variety (linear between the two ends)."""
        return self.cut_cost_max + (self.cut_cost_min - self.cut_cost_max) * float(self.variety)

    def checked(self) -> "MatchOptions":
        """self, after checking every field's type and range (GestureError naming the field)."""
        limits.check_number(self.variety, "variety", 0.0, 1.0)
        limits.check_number(self.seed, "seed", 0, limits.SEED_MAX, integer=True)
        if self.query not in QUERIES:
            raise GestureError(f"query must be one of {', '.join(QUERIES)}, got {self.query!r}")
        if not isinstance(self.rest, (bool, np.bool_)):
            raise GestureError(f"rest must be true or false, got {self.rest!r}")
        ints = {"hop": (1, 200), "window": (1, 400), "candidates": (1, 4096), "beam": (1, 1024)}
        reals = {"embedding_weight": (0.0, 1.0), "shape": (0.0, 1.0), "transition_weight": (0.0, 1e3), "cut_cost_min": (0.0, 1e3),
                 "cut_cost_max": (0.0, 1e3), "reuse_cost": (0.0, 1e3), "reuse_seconds": (0.0, 60.0),
                 "jitter": (0.0, 10.0), "blend_halflife": (0.01, 5.0),
                 "pause_seconds": (limits.PAUSE_SECONDS_MIN, limits.PAUSE_SECONDS_MAX), "activity_weight": (0.0, 100.0),
                 "speech_weight": (0.0, 1.0)}
        for name, (lo, hi) in ints.items():
            limits.check_number(getattr(self, name), name, lo, hi, integer=True)
        for name, (lo, hi) in reals.items():
            limits.check_number(getattr(self, name), name, lo, hi)
        return self


def option_names() -> tuple[str, ...]:
    """The fields of :class:`MatchOptions`, for front ends that pass them through."""
    return tuple(f.name for f in fields(MatchOptions))
