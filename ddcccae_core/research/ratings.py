"""Analysis of MUSHRA-style ratings: the paper's Table 3 layout, pairwise tests, a box plot.

Input: result files from the offline rating page (:mod:`ddcccae_core.study.rating_page`) or
HEMVIP-style results, both ``{"participant" | "userId", "trials": [{"page" | "id",
"stimuli": [{"video", "score", "attention_check"?}]}]}`` (one session per file, or a list of
sessions). HEMVIP's results (:mod:`~.hemvip`) are read as HEMVIP saves them: a session as
its finish page posts it (``sessionJSON=...`` or the JSON alone), or its database export
(``tools/export_data.py``'s ``output.json``, a list of sessions; those of another ``testId``
are ignored and counted). Each trial's ``responses[]`` hold ``stimulus`` (the blinded id, or
an attention check in the flavour's form) and ``score`` (a string); non-``video`` trials are
skipped and counted with the reason (``Ratings.trials_skipped``). The participant is the
plan's, found from the page ids (:func:`~.hemvip.page_id`); HEMVIP's own ``userId`` (a
Prolific id) is kept beside it, and is one person: of several sessions with one ``userId``
only the first complete one counts, the others are dropped and listed
(``Ratings.sessions_dropped``). Plus the study's key (``key.json``
from ``python -m ddcccae_core plan``), which maps each blinded video id to its condition and
marks the attention checks.

Attention checks: a stimulus is a check if the key says so (``attention_check.expected``)
or the result entry carries ``attention_check`` (its expected score, or ``true`` with the
expected score in the key). A participant whose score on any check is more than the
tolerance (default 3, HEMVIP's) away from the expected score is dropped entirely; checks
themselves never enter the statistics.

Statistics (as in GENEA 2020, at the 0.01 level unless told otherwise), per condition over
all its ratings:

- median with a distribution-free confidence interval from order statistics: the interval
  ``[x_(k), x_(n-k+1)]`` with the largest ``k`` such that ``P(B <= k-1) <= alpha/2`` for
  ``B ~ Binomial(n, 1/2)``, so its coverage is at least ``1 - alpha`` (undefined, NaN, when
  ``n`` is too small: ``n < 8`` at 0.01);
- mean with a t-based interval: ``mean ± t(1 - alpha/2, n-1) · s / sqrt(n)`` (``s`` with
  ``ddof=1``). Both treat ratings as independent, as the paper's Table 3 does;
- pairwise two-sided Wilcoxon signed-rank tests between every two conditions on paired
  ratings: the two conditions' scores by the same participant on the same page (same
  segment), with SciPy's default handling of zero differences (dropped); p-values are
  corrected with Holm-Bonferroni over all pairs and compared with ``alpha_pairwise``
  (0.05 by default).

This module never runs inside Blender: it uses SciPy and Matplotlib (imported lazily).
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..common import limits
from ..common.errors import StudyError
from ..common.files import check_output_dir, check_output_path, read_json, write_text, writing
from ..study import KEY_FORMAT, hemvip

ALPHA = 0.01           # Table 3's confidence level
ALPHA_PAIRWISE = 0.05  # family-wise level of the Holm-Bonferroni corrected tests
TABLE_COLUMNS = ["condition", "n", "median", "median_ci_low", "median_ci_high", "mean", "mean_ci"]


@dataclass
class Ratings:
    """Ratings that passed the checks: one row per (participant, page, video)."""

    participant: list[str] = field(default_factory=list)
    page: list[str] = field(default_factory=list)
    condition: list[str] = field(default_factory=list)
    score: list[float] = field(default_factory=list)
    conditions: list[str] = field(default_factory=list)  # table order (the key's)
    participants_kept: list[str] = field(default_factory=list)
    participants_dropped: dict = field(default_factory=dict)  # participant -> reason
    hemvip_users: dict = field(default_factory=dict)  # participant -> HEMVIP's userId (Prolific id)
    sessions_ignored: int = 0  # sessions of another HEMVIP test in the exports given
    sessions_dropped: list = field(default_factory=list)  # later sessions of a HEMVIP userId seen before
    trials_skipped: dict = field(default_factory=dict)  # reason -> how many trials were skipped for it

    def scores(self, condition: str) -> np.ndarray:
        return np.array([s for c, s in zip(self.condition, self.score) if c == condition], dtype=np.float64)


# ----------------------------------------------------------------------------- reading


def load_key(path) -> dict:
    """The study key (``key.json``): ``{"conditions": [...], "stimuli": {id: {...}}}``."""
    path = Path(path)
    key = read_json(path, "key file (pass the key.json written by `plan` with --key)", StudyError)
    if not isinstance(key, dict) or key.get("format") != KEY_FORMAT or not isinstance(key.get("stimuli"), dict):
        raise StudyError(f"{path}: not a study key (format {KEY_FORMAT!r} expected)")
    for vid, info in key["stimuli"].items():
        where = f"{path}: stimulus {vid!r}"
        if not isinstance(info, dict):
            raise StudyError(f"{where}: expected an object with 'condition', got {type(info).__name__}")
        if not isinstance(info.get("condition"), str) or not info["condition"]:
            raise StudyError(f"{where}: 'condition' must be a condition name, got {info.get('condition')!r}")
        check = info.get("attention_check")
        if check is not None:
            if not isinstance(check, dict):
                raise StudyError(f"{where}: 'attention_check' must be null or an object, got {check!r}")
            for field_ in ("expected", "tolerance"):
                if field_ in check:
                    limits.check_number(check[field_], f"{where}: attention_check.{field_}", 0, 100)
    pages = key.get("pages")
    if pages is not None:  # participant -> [{"id": page, "videos": [ids]}] (master's "at" needs it)
        if not isinstance(pages, dict):
            raise StudyError(f"{path}: 'pages' must be an object of participant -> pages, got {type(pages).__name__}")
        for pid, plist in pages.items():
            if not isinstance(plist, list) or not all(
                    isinstance(p, dict) and isinstance(p.get("id"), str) and isinstance(p.get("videos"), list)
                    and all(isinstance(v, str) for v in p["videos"]) for p in plist):
                raise StudyError(f"{path}: pages of participant {pid!r} must be a list of "
                                 "{\"id\": page, \"videos\": [ids]} objects")
    conditions = key.get("conditions")
    if conditions is not None:
        if not isinstance(conditions, list) or not all(isinstance(c, str) and c for c in conditions):
            raise StudyError(f"{path}: 'conditions' must be a list of condition names, got {conditions!r}")
        twice = sorted({c for c in conditions if conditions.count(c) > 1})
        if twice:
            raise StudyError(f"{path}: condition {twice[0]!r} is listed twice in 'conditions'")
        unknown = sorted({s["condition"] for s in key["stimuli"].values()} - set(conditions))
        if unknown:
            raise StudyError(f"{path}: stimuli of condition {unknown[0]!r}, which 'conditions' does not list")
    return key


def _read_results(path: Path):
    """A results file's JSON, or the session of a saved HEMVIP form post (``sessionJSON=...``)."""
    prefix = b"sessionJSON="
    try:
        with open(path, "rb") as fh:
            posted = fh.read(len(prefix)) == prefix and path.stat().st_size <= limits.JSON_MAX_BYTES
    except OSError:
        posted = False  # read_json says why
    if not posted:
        return read_json(path, "results file", StudyError)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise StudyError(f"{path}: cannot read the results file ({err})") from None
    return hemvip.parse_posted(text, path)  # a saved form post, within read_json's bounds


def _sessions(path: Path, test_id: str | None = None) -> tuple[list[dict], int]:
    sessions, ignored = hemvip.sessions_of(_read_results(path), path, test_id)
    for i, s in enumerate(sessions):
        if not isinstance(s, dict) or not isinstance(s.get("trials"), list):
            raise StudyError(f"{path}: session {i + 1} has no 'trials' list (not a ratings file)")
    return sessions, ignored


def _expected(entry: dict, info: dict, where: str) -> tuple[float, float] | None:
    """(expected score, tolerance) if this stimulus is an attention check, else None."""
    flag = entry.get("attention_check")
    check = info.get("attention_check")
    if flag in (None, False) and not check:
        return None
    tolerance = float(check.get("tolerance", 3.0)) if check else 3.0
    if isinstance(flag, (int, float)) and not isinstance(flag, bool):
        return float(flag), tolerance
    if check and "expected" in check:
        return float(check["expected"]), tolerance
    raise StudyError(f"{where}: attention check without an expected score (neither the entry nor the key gives one)")


def collect(result_paths, key: dict, *, test_id: str | None = None) -> Ratings:
    """Read result files, check them against the key, drop attention checks and the
    participants who failed one. Raises :class:`StudyError` naming the file, participant,
    trial and video for anything malformed (unknown video, score outside 0-100, ...).
    ``test_id``: HEMVIP's test whose sessions count (default the key's study name)."""
    stimuli = key["stimuli"]
    out = Ratings(conditions=list(key.get("conditions") or sorted({s["condition"] for s in stimuli.values()})))
    seen: dict[str, str] = {}
    test_id = test_id if test_id is not None else key.get("study")
    loaded = []
    for path in map(Path, result_paths):
        sessions, ignored = _sessions(path, test_id)
        out.sessions_ignored += ignored
        loaded.append((path, sessions))
    users = _first_complete_sessions(loaded, key)
    for path, sessions in loaded:
        for si, session in enumerate(sessions, 1):
            user = session.get("userId") if hemvip.is_session(session) else None
            if isinstance(user, str) and user in users and users[user] != (str(path), si):
                first_path, first_si = users[user]
                out.sessions_dropped.append(
                    f"session {si} of {path} (HEMVIP userId {user}): the same person as session {first_si} of "
                    f"{first_path}, kept as their first complete session")
                continue
            from_hemvip = hemvip.is_session(session)
            pid = session.get("participant")
            if not isinstance(pid, str):  # HEMVIP: 'participant' is the questionnaire
                pid = (hemvip.participant_of(session, path, si) if from_hemvip else None) or session.get("userId")
            if not isinstance(pid, str) or not pid:
                raise StudyError(f"{path}: session {si} has no participant id ('participant' or 'userId')")
            if from_hemvip and isinstance(session.get("userId"), str):
                out.hemvip_users[pid] = session["userId"]
            if pid in seen:
                raise StudyError(f"{path}: participant {pid} also appears in {seen[pid]}")
            seen[pid] = str(path)
            rows, failed = [], None
            for ti, trial in enumerate(session["trials"], 1):
                if not isinstance(trial, dict):
                    raise StudyError(f"{path}: participant {pid}, trial {ti}: not an object")
                kind = trial.get("type")
                if kind not in (None, "video"):  # HEMVIP's other pages (pairwise 'videopc',
                    # questionnaires): not ratings, counted with the reason
                    reason = (f"type {kind!r} is no rating page" if isinstance(kind, str) else
                              f"type {json.dumps(kind)[:40]} is not a page type (a {type(kind).__name__})")
                    out.trials_skipped[reason] = out.trials_skipped.get(reason, 0) + 1
                    continue
                entries = trial.get("stimuli", trial.get("responses"))
                if not isinstance(entries, list):
                    raise StudyError(f"{path}: participant {pid}, trial {ti}: no 'stimuli' list")
                page = str(trial.get("page", trial.get("id", ti)))
                for entry in entries:
                    vid = entry.get("video", entry.get("stimulus")) if isinstance(entry, dict) else None
                    where = f"{path}: participant {pid}, trial {ti}, video {vid!r}"
                    if not isinstance(vid, str):
                        raise StudyError(f"{where}: the video id must be a string (the blinded id)")
                    if from_hemvip:  # the blinded id behind HEMVIP's attention-check names
                        vid = hemvip.resolve_stimulus(vid, page, pid, key, where)
                    if vid not in stimuli:
                        raise StudyError(f"{where}: not in the key (results of another study?)")
                    score = entry.get("score")
                    if isinstance(score, str):
                        try:
                            score = float(score)  # HEMVIP stores slider values as strings
                        except ValueError:
                            pass
                    if (isinstance(score, bool) or not isinstance(score, (int, float))
                            or not math.isfinite(score) or not 0 <= score <= 100):
                        raise StudyError(f"{where}: score must be a number from 0 to 100, got {score!r}")
                    check = _expected(entry, stimuli[vid], where)
                    if check is not None:
                        expected, tol = check
                        if abs(score - expected) > tol and failed is None:
                            failed = f"attention check failed: rated {score:g}, asked for {expected:g} (page {page})"
                        continue
                    rows.append((page, stimuli[vid]["condition"], float(score)))
            if failed:
                out.participants_dropped[pid] = failed
                continue
            out.participants_kept.append(pid)
            for page, cond, score in rows:
                out.participant.append(pid)
                out.page.append(page)
                out.condition.append(cond)
                out.score.append(score)
    if not seen:
        raise StudyError("no results files given")
    return out


def _complete(session: dict, key: dict) -> bool:
    """Whether a HEMVIP session rated every page the key gives its participant (every video
    of it); without pages in the key, whether it rated any video page."""
    videos = [t for t in session["trials"] if isinstance(t, dict) and t.get("type") in (None, "video")
              and isinstance(t.get("responses"), list)]
    pid = None
    for t in videos:
        if isinstance(t.get("id"), str) and hemvip.PAGE_SEPARATOR in t["id"]:
            pid = t["id"].rsplit(hemvip.PAGE_SEPARATOR, 1)[0]
    pages = (key.get("pages") or {}).get(pid) if pid else None
    if not pages:
        return bool(videos)
    rated = {t["id"].rsplit(hemvip.PAGE_SEPARATOR, 1)[1]: len(t["responses"]) for t in videos
             if isinstance(t.get("id"), str) and hemvip.PAGE_SEPARATOR in t["id"]}
    return all(rated.get(p["id"], 0) >= len(p["videos"]) for p in pages)


def _first_complete_sessions(loaded, key: dict) -> dict:
    """HEMVIP userId -> (file, session number) of the session of that person that counts: the
    first complete one in the order given (files in order, sessions in file order: HEMVIP's
    export lists them as saved), else the first. One person who reloads the page or takes the
    test twice has several sessions (with a config each) and must weigh once."""
    first, complete = {}, {}
    for path, sessions in loaded:
        for si, s in enumerate(sessions, 1):
            user = s.get("userId") if hemvip.is_session(s) else None
            if not isinstance(user, str) or not user:
                continue
            first.setdefault(user, (str(path), si))
            if user not in complete and _complete(s, key):
                complete[user] = (str(path), si)
    return {user: complete.get(user, where) for user, where in first.items()}


# ----------------------------------------------------------------------------- statistics


def median_ci(x, alpha: float = ALPHA) -> tuple[float, float, float]:
    """(median, low, high): the order-statistic confidence interval of the median (see the
    module docstring); low/high are NaN when ``n`` is too small for the level."""
    from scipy.stats import binom

    x = np.sort(np.asarray(x, dtype=np.float64))
    n = len(x)
    if n == 0:
        return math.nan, math.nan, math.nan
    med = float(np.median(x))
    j = np.arange(n + 1)
    ok = np.nonzero(binom.cdf(j, n, 0.5) <= alpha / 2)[0]  # j = k - 1
    if len(ok) == 0:
        return med, math.nan, math.nan
    k = int(ok[-1]) + 1
    return med, float(x[k - 1]), float(x[n - k])


def mean_ci(x, alpha: float = ALPHA) -> tuple[float, float]:
    """(mean, half-width) of the t-based ``1 - alpha`` interval; half-width NaN if n < 2."""
    from scipy.stats import t

    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    if n == 0:
        return math.nan, math.nan
    if n < 2:
        return float(x.mean()), math.nan
    return float(x.mean()), float(t.ppf(1 - alpha / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))


def holm(pvalues) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values (same order as given): the i-th smallest becomes
    ``max_{j<=i} min(1, (m - j + 1) p_(j))``; reject where adjusted < alpha. NaN stays NaN
    and does not count towards m."""
    p = np.asarray(pvalues, dtype=np.float64)
    out = np.full_like(p, np.nan)
    idx = np.nonzero(~np.isnan(p))[0]
    order = idx[np.argsort(p[idx], kind="stable")]
    m, running = len(order), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def paired(r: Ratings, a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    """Scores of conditions ``a`` and ``b`` given by the same participant on the same page
    (the mean if a page holds a condition twice), in matching order."""
    cells: dict[tuple[str, str], dict[str, list[float]]] = {}
    for pid, page, cond, score in zip(r.participant, r.page, r.condition, r.score):
        if cond in (a, b):
            cells.setdefault((pid, page), {}).setdefault(cond, []).append(score)
    xs, ys = [], []
    for cell in cells.values():
        if a in cell and b in cell:
            xs.append(float(np.mean(cell[a])))
            ys.append(float(np.mean(cell[b])))
    return np.array(xs), np.array(ys)


def pairwise_tests(r: Ratings, alpha: float = ALPHA_PAIRWISE) -> list[dict]:
    """Every pair of conditions: ``{"a", "b", "n_pairs", "median_difference", "statistic",
    "p", "p_holm", "significant"}`` (Wilcoxon signed-rank, Holm-Bonferroni corrected)."""
    from scipy.stats import wilcoxon

    conds = [c for c in r.conditions if len(r.scores(c))]
    rows = []
    for i, a in enumerate(conds):
        for b in conds[i + 1:]:
            x, y = paired(r, a, b)
            d = x - y
            if len(d) == 0:
                stat, p = math.nan, math.nan
            elif not np.any(d):
                stat, p = 0.0, 1.0  # identical ratings: no evidence of a difference
            else:
                res = wilcoxon(x, y)
                stat, p = float(res.statistic), float(res.pvalue)
            rows.append({"a": a, "b": b, "n_pairs": int(len(d)),
                         "median_difference": float(np.median(d)) if len(d) else math.nan,
                         "statistic": stat, "p": p})
    for row, ph in zip(rows, holm([row["p"] for row in rows])):
        row["p_holm"] = float(ph)
        row["significant"] = bool(ph < alpha) if not math.isnan(ph) else False
    return rows


def summary_table(r: Ratings, alpha: float = ALPHA) -> list[dict]:
    """One row per condition (key order): the :data:`TABLE_COLUMNS`."""
    rows = []
    for cond in r.conditions:
        x = r.scores(cond)
        med, lo, hi = median_ci(x, alpha)
        mean, half = mean_ci(x, alpha)
        rows.append({"condition": cond, "n": int(len(x)), "median": med, "median_ci_low": lo,
                     "median_ci_high": hi, "mean": mean, "mean_ci": half})
    return rows


# ----------------------------------------------------------------------------- output


def _fmt(v, digits=1) -> str:
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _g(v) -> str:
    return "—" if math.isnan(v) else f"{v:g}"


def table_markdown(rows: list[dict], alpha: float = ALPHA) -> str:
    """Table 3's layout: ``Median ∈ [low, high]`` and ``Mean ± half-width`` per condition."""
    lines = [f"| Condition | n | Median ({1 - alpha:.0%} CI) | Mean ({1 - alpha:.0%} CI) |",
             "|---|---:|---|---|"]
    for row in rows:
        if row["n"] == 0:
            lines.append(f"| {row['condition']} | 0 | – | – |")
            continue
        med = f"{_g(row['median'])} ∈ [{_g(row['median_ci_low'])}, {_g(row['median_ci_high'])}]"
        mean = f"{row['mean']:.1f} ± {_fmt(row['mean_ci']) or '—'}"
        lines.append(f"| {row['condition']} | {row['n']} | {med} | {mean} |")
    return "\n".join(lines) + "\n"


def _csv(rows: list[dict], columns: list[str], digits: int) -> str:
    """CSV text of ``columns`` of each row; floats with ``digits`` decimals."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: (_fmt(row[k], digits) if isinstance(row[k], float) else row[k]) for k in columns})
    return buf.getvalue()


def table_csv(rows: list[dict]) -> str:
    return _csv(rows, TABLE_COLUMNS, 4)


def pairwise_markdown(rows: list[dict], alpha: float = ALPHA_PAIRWISE) -> str:
    lines = [f"Wilcoxon signed-rank tests on paired ratings (same participant, same page), "
             f"Holm-Bonferroni corrected, alpha = {alpha:g}.", "",
             "| A | B | pairs | median A−B | W | p | p (Holm) | significant |", "|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['a']} | {r['b']} | {r['n_pairs']} | {_fmt(r['median_difference'])} | "
                     f"{_fmt(r['statistic'])} | {_fmt(r['p'], 4)} | {_fmt(r['p_holm'], 4)} | "
                     f"{'yes' if r['significant'] else 'no'} |")
    return "\n".join(lines) + "\n"


def pairwise_csv(rows: list[dict]) -> str:
    return _csv(rows, ["a", "b", "n_pairs", "median_difference", "statistic", "p", "p_holm", "significant"], 6)


def box_plot(r: Ratings, path, *, title: str = "") -> Path:
    """A box plot of every condition's ratings (0-100, band labels on the right) as PNG."""
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    conds = [c for c in r.conditions if len(r.scores(c))]
    fig, ax = plt.subplots(figsize=(1.2 * max(len(conds), 3) + 1.5, 4.0), dpi=100)
    try:
        ax.boxplot([r.scores(c) for c in conds], tick_labels=conds, showmeans=True)
        ax.set_ylim(0, 100)
        ax.set_yticks(range(0, 101, 20))
        ax.set_ylabel("rating")
        ax.grid(axis="y", alpha=0.3)
        right = ax.twinx()
        right.set_ylim(0, 100)
        right.set_yticks([10, 30, 50, 70, 90], ["Bad", "Poor", "Fair", "Good", "Excellent"])
        ax.set_title(title or f"{len(r.participants_kept)} participants")
        fig.tight_layout()
        path = Path(path)
        with writing(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
    return path


def leakage_notes(key: dict) -> list[str]:
    """What the key says about leakage (``stimuli.leakage``, docs/stimuli.md), one line per
    condition and finding: segments whose library held the rated capture (excluded from the
    search, or kept with ``allow_overlap``) and segments the model was trained on. Empty
    for keys written before the check existed or without model conditions."""
    per: dict[str, dict[int, dict]] = {}
    for info in key.get("stimuli", {}).values():
        if isinstance(info, dict) and info.get("attention_check") is None and isinstance(info.get("leakage"), dict):
            per.setdefault(info["condition"], {})[info.get("segment")] = info["leakage"]
    lines = []
    for cond, segs in per.items():
        n = len(segs)
        lib = [s["library"] for s in segs.values() if isinstance(s.get("library"), dict)]
        held = [x for x in lib if x.get("holds_segment")]
        excluded = sum(1 for x in held if x.get("excluded"))
        if excluded:
            lines.append(f"{cond}: its library held the rated segment's own capture in {excluded} of {n} "
                         "segments; the search went without it")
        if len(held) > excluded:
            lines.append(f"{cond}: its library held the rated segment's own capture in {len(held) - excluded} of "
                         f"{n} segments and kept it (allow_overlap): its ratings there may be of replayed capture")
        trained = [s.get("model_trained_on_s") for s in segs.values()]
        hit = [t for t in trained if isinstance(t, (int, float)) and t > 0]
        if hit:
            lines.append(f"{cond}: its model was trained on {len(hit)} of {n} segments "
                         f"({sum(hit):.2f} s of their videos): not a test on unseen speech there")
    return lines


def _no_nan(v):
    """NaN -> null, so summary.json is strict JSON."""
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, dict):
        return {k: _no_nan(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_no_nan(x) for x in v]
    return v


def run_ratings(result_paths, *, key_path, out, alpha: float = ALPHA,
                alpha_pairwise: float = ALPHA_PAIRWISE, test_id: str | None = None, report=print) -> dict:
    """``python -m ddcccae_core ratings``: write ``table.md``, ``table.csv``, ``pairwise.md``,
    ``pairwise.csv``, ``boxplot.png`` and ``summary.json`` into ``out``; returns the summary."""
    for name, a in (("alpha", alpha), ("alpha_pairwise", alpha_pairwise)):
        limits.check_number(a, name, limits.ALPHA_MIN, limits.ALPHA_MAX)
    out = check_output_dir(out)  # before the work, not after it
    for name in ("table.md", "table.csv", "pairwise.md", "pairwise.csv", "boxplot.png", "summary.json"):
        check_output_path(out / name, what="--out", inputs=[key_path, *result_paths], create_parent=True)
    key = load_key(key_path)
    r = collect(result_paths, key, test_id=test_id)
    if not r.score:
        raise StudyError("no ratings left after dropping attention checks and the participants who failed them "
                         f"({len(r.participants_dropped)} dropped)")
    table = summary_table(r, alpha)
    tests = pairwise_tests(r, alpha_pairwise)
    notes = leakage_notes(key)
    write_text(out / "table.md", table_markdown(table, alpha)
               + ("\nLeakage (docs/stimuli.md):\n\n" + "".join(f"- {n}\n" for n in notes) if notes else ""))
    write_text(out / "table.csv", table_csv(table))
    write_text(out / "pairwise.md", pairwise_markdown(tests, alpha_pairwise))
    write_text(out / "pairwise.csv", pairwise_csv(tests))
    box_plot(r, out / "boxplot.png", title=f"{key.get('study', 'study')}: {len(r.participants_kept)} participants")
    summary = {"study": key.get("study"), "participants_kept": r.participants_kept,
               "participants_dropped": r.participants_dropped, "hemvip_users": r.hemvip_users,
               "sessions_ignored": r.sessions_ignored, "sessions_dropped": r.sessions_dropped,
               "trials_skipped": r.trials_skipped, "alpha": alpha, "alpha_pairwise": alpha_pairwise,
               "table": table, "pairwise": tests, "leakage": notes}
    write_text(out / "summary.json", json.dumps(_no_nan(summary), indent=2) + "\n")
    report(table_markdown(table, alpha).rstrip())
    for pid, why in r.participants_dropped.items():
        report(f"dropped {pid}: {why}")
    if r.sessions_ignored:
        report(f"ignored {r.sessions_ignored} sessions of other HEMVIP tests (not testId {test_id or key.get('study')!r})")
    for line in r.sessions_dropped:
        report(f"dropped {line}")
    report(f"{len(r.sessions_dropped)} duplicate sessions dropped (one HEMVIP userId, one participant)")
    skipped = sum(r.trials_skipped.values())
    report(f"{skipped} trials skipped" + (": " + "; ".join(f"{n} because {why}" for why, n in
                                                          r.trials_skipped.items()) if skipped else ""))
    report(f"{len(r.participants_kept)} participants kept, {len(r.participants_dropped)} dropped; "
           f"wrote {out}/table.md, table.csv, pairwise.md, pairwise.csv, boxplot.png, summary.json")
    return summary
