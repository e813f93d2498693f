"""A plan expanded into the study: one render job per (segment, condition) plus the
attention checks, the blinded key, and every participant's pages (page and video order
randomised per participant). Jobs are plain JSON-able dicts (:data:`JOB_FIELDS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..common.errors import StudyError
from .ids import _segment_text, blinded_id, rng
from .leakage import leakage
from .plan import FORMAT_VERSION, KEY_FORMAT, Condition, Plan, Segment


def _mismatch(plan: Plan) -> list[int]:
    """donor[i]: the segment whose natural motion plays over segment i's speech (a seeded
    derangement; the donor's motion range never overlaps segment i's own range)."""
    n, lead = len(plan.segments), plan.render["lead_in_s"]
    r = rng(plan.seed, "mismatch")

    def ok(i: int, j: int) -> bool:
        a, b = plan.segments[i], plan.segments[j]
        if i == j:
            return False
        lo, hi = _donor_range(plan, a, b)
        own_lo, own_hi = a.start_s - lead + a.bvh_offset_s, a.end_s + a.bvh_offset_s
        return not (a.bvh == b.bvh and lo < own_hi and own_lo < hi)

    order = list(range(n))
    for _ in range(2000):
        r.shuffle(order)
        if all(ok(i, order[i]) for i in range(n)):
            return list(order)
    raise StudyError(f"{plan.source}: mismatched condition: no way to give every segment the motion of "
                     "another, non-overlapping segment (add segments or spread them out)")


def _donor_range(plan: Plan, seg: Segment, donor: Segment) -> tuple[float, float]:
    """The donor's motion for ``seg``'s video length, from the donor's own video start,
    moved earlier if it would run past the end of the donor's BVH."""
    length = seg.duration_s + plan.render["lead_in_s"]
    lo = donor.start_s - plan.render["lead_in_s"] + donor.bvh_offset_s
    total = plan.durations[donor.bvh]
    if lo + length > total:
        lo = max(0.0, total - length)
    return lo, lo + length


def _motion(plan: Plan, seg: Segment, cond: Condition, donor: Segment | None) -> dict:
    lead = plan.render["lead_in_s"]
    if cond.kind == "natural":
        return {"kind": "bvh", "bvh": str(seg.bvh), "start_s": round(seg.start_s - lead + seg.bvh_offset_s, 6),
                "end_s": round(seg.end_s + seg.bvh_offset_s, 6)}
    if cond.kind == "mismatched":
        lo, hi = _donor_range(plan, seg, donor)
        return {"kind": "bvh", "bvh": str(donor.bvh), "start_s": round(lo, 6), "end_s": round(hi, 6)}
    if cond.kind == "model":
        out = {"kind": "model", "model": str(cond.model), "context_s": cond.context_s, "style": cond.style,
               "library": str(cond.library) if cond.library else None}
        if cond.style == "matched":
            out.update(rest=cond.rest, pause_seconds=cond.pause_seconds)
        return out
    if cond.model:
        return {"kind": "mean_pose", "model": str(cond.model)}
    return {"kind": "mean_pose", "bvh": str(cond.bvh or seg.bvh)}


def _job(plan: Plan, vid: str, seg: Segment, motion: dict, overlay: dict | None,
         framing: list[dict]) -> dict:
    start = seg.start_s - plan.render["lead_in_s"]
    return {
        "id": vid, "output": f"videos/{vid}.mp4", "duration_s": round(seg.end_s - start, 6),
        "audio": {"path": str(seg.audio), "start_s": round(start, 6), "end_s": round(seg.end_s, 6)},
        "with_audio": plan.with_audio, "motion": motion, "overlay": overlay, "render": dict(plan.render),
        "framing": [dict(m) for m in framing],
    }


def _framing(plan: Plan, seg: Segment, donor: Segment | None) -> list[dict]:
    """The motions the camera of ``seg``'s videos is framed on: every captured motion its
    conditions show (natural, the mismatched donor's, the mean pose), plus the segment's
    natural motion when it has a BVH, each once. Model output is left out: it is computed
    only in its own job, and its range is that of the capture it learnt from (or, matched,
    is drawn from); the camera's margin covers the rest (docs/stimuli.md)."""
    found: list[dict] = []
    conds = list(plan.conditions)
    if seg.bvh is not None:
        conds.append(Condition(name="", kind="natural"))
    for cond in conds:
        if cond.kind == "model" or (cond.kind == "mismatched" and donor is None):
            continue
        if cond.kind in ("natural", "mean_pose") and seg.bvh is None and not (cond.bvh or cond.model):
            continue
        motion = _motion(plan, seg, cond, donor)
        if motion not in found:
            found.append(motion)
    return found


@dataclass
class Study:
    """A plan expanded: ``jobs`` (render list), ``key`` (id -> meaning) and ``pages``."""

    plan: Plan
    jobs: list[dict]
    key: dict
    pages: dict  # participant id -> [{"id": "page-01", "videos": [ids in viewing order]}, ...]
    warnings: list = field(default_factory=list)  # "warning: ..." lines (leakage) for plan to print


def expand(plan: Plan) -> Study:
    """Expand a plan into its jobs, key and participant pages (deterministic given the seed)."""
    donors = _mismatch(plan) if any(c.kind == "mismatched" for c in plan.conditions) else None
    leaks, warnings = leakage(plan)
    jobs, stimuli, ids_by_segment = [], {}, []
    framings = []
    for si, seg in enumerate(plan.segments):
        ids = []
        framing = _framing(plan, seg, plan.segments[donors[si]] if donors else None)
        framings.append(framing)
        for ci, cond in enumerate(plan.conditions):
            vid = blinded_id(plan.seed, f"stimulus|{_segment_text(seg)}|{cond.name}")
            donor = plan.segments[donors[si]] if donors and cond.kind == "mismatched" else None
            motion = _motion(plan, seg, cond, donor)
            leak = leaks.get((si, ci))
            if leak is not None and leak["exclude"]:
                motion["exclude"] = leak["exclude"]  # the search goes without the segment's own capture
            jobs.append(_job(plan, vid, seg, motion, None, framing))
            stimuli[vid] = {"segment": si + 1, "audio": seg.audio.name, "start_s": seg.start_s,
                            "end_s": seg.end_s, "condition": cond.name, "attention_check": None}
            if leak is not None:
                stimuli[vid]["leakage"] = {k: v for k, v in leak.items() if k != "exclude"}
            if donor is not None:
                stimuli[vid]["motion_from_segment"] = donors[si] + 1
            ids.append(vid)
        ids_by_segment.append(ids)

    # Attention checks: a pool of extra videos, each one of the plan's stimuli with a text
    # overlay asking for a given score; participants who miss it by more than the tolerance
    # are dropped in the analysis (as in GENEA 2020).
    pool = []
    if plan.attention_per_participant:
        r = rng(plan.seed, "attention")
        n_pool = plan.attention_pool or len(plan.segments)
        for k in range(n_pool):
            si = k % len(plan.segments)
            seg, cond = plan.segments[si], r.choice(plan.conditions)
            score = r.randrange(10, 91)
            base = jobs[si * len(plan.conditions) + plan.conditions.index(cond)]
            vid = blinded_id(plan.seed, f"attention|{k}|{_segment_text(seg)}|{cond.name}|{score}")
            dur = base["duration_s"]
            overlay = {"text": plan.attention_text.format(score=score),
                       "start_s": round(0.25 * dur, 3), "end_s": round(dur, 6)}
            jobs.append(_job(plan, vid, seg, dict(base["motion"]), overlay, framings[si]))
            stimuli[vid] = {"segment": si + 1, "audio": seg.audio.name, "start_s": seg.start_s,
                            "end_s": seg.end_s, "condition": cond.name,
                            "attention_check": {"expected": score, "tolerance": plan.attention_tolerance}}
            if "leakage" in stimuli[base["id"]]:
                stimuli[vid]["leakage"] = stimuli[base["id"]]["leakage"]
            pool.append((si, vid))

    pages = _pages(plan, ids_by_segment, pool)
    # The pages are in the key too: a HEMVIP session names a master attention check only "at",
    # and its page id (hemvip.page_id) with these pages tells which check it was.
    key = {"format": KEY_FORMAT, "version": FORMAT_VERSION, "study": plan.name,
           "conditions": [c.name for c in plan.conditions], "stimuli": stimuli,
           "leakage_warnings": warnings, "pages": pages}
    return Study(plan=plan, jobs=jobs, key=key, pages=pages, warnings=warnings)


def plan_jobs(plan: Plan) -> list[dict]:
    """The render jobs of a plan (see :data:`JOB_FIELDS`); shortcut for ``expand(plan).jobs``."""
    return expand(plan).jobs


def study_key(plan: Plan) -> dict:
    """The key: ``{"conditions": [...], "stimuli": {id: {"segment", "condition", ...}}}``."""
    return expand(plan).key


def _pages(plan: Plan, ids_by_segment: list[list[str]], pool: list[tuple[int, str]]) -> dict:
    """participant id -> pages ``[{"id": "page-01", "videos": [ids]}]`` in viewing order."""
    n_seg = len(plan.segments)
    per = plan.pages_per_participant or n_seg
    width = max(2, len(str(plan.participants)))
    base_order = list(range(n_seg))
    rng(plan.seed, "segment-order").shuffle(base_order)
    out = {}
    for p in range(plan.participants):
        pid = f"{plan.participant_prefix}{p + 1:0{width}d}"
        r = rng(plan.seed, f"participant|{pid}")
        # Rotating one seeded order spreads segments evenly over participants when a
        # participant sees only some of them.
        segments = [base_order[(p * per + j) % n_seg] for j in range(per)]
        r.shuffle(segments)
        pages = [r.sample(ids_by_segment[si], len(ids_by_segment[si])) for si in segments]
        if pool:
            for k in r.sample(range(len(pages)), min(plan.attention_per_participant, len(pages))):
                # Prefer a check made from this page's segment, so it does not stand out.
                same = [vid for si, vid in pool if si == segments[k]] or [vid for _, vid in pool]
                pages[k].insert(r.randrange(len(pages[k]) + 1), r.choice(same))
        out[pid] = [{"id": f"page-{i:02d}", "videos": videos} for i, videos in enumerate(pages, 1)]
    return out
