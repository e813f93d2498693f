"""``report.html``: one self-contained page beside ``evaluation.csv``, with the PNGs it shows.

Research tooling (matplotlib, Agg backend). The page has no script and loads nothing but the
PNG files beside it (relative links), so it opens offline and a paper can reuse the images:

- ``speed_histograms.png``: joint-speed histograms of every system against natural motion;
- ``bc_raster.png``: audio onsets and each system's motion beats over one segment;
- ``fgd_bars.png``: FGD per system with its bootstrap interval, and the natural floor;
- ``contact_sheet.png``: the positions of one segment per system, front view.

Every table cell carries ``data-column`` / ``data-value`` (the CSV's number), which the test
compares with ``evaluation.csv``.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from . import beats, metrics
from ..common.files import atomic_path, write_text
from ..motion.skeleton import JOINT_INDEX, PARENTS

#: Table columns: (CSV name, heading, digits).
COLUMNS = (("fgd", "FGD", 3), ("fgd_sd", "± seeds", 3), ("fgd_low", "FGD low", 3), ("fgd_high", "FGD high", 3),
           ("fgd_raw", "FGD raw", 1), ("bc", "BC", 3), ("bc_sd", "BC sd", 3), ("l1div", "L1div (cm)", 2),
           ("jerk", "Jerk (cm/s³)", 1), ("hellinger_speed", "H(speed)", 3), ("wrist_amplitude", "Wrist ampl.", 3))
IMAGES = ("speed_histograms.png", "bc_raster.png", "fgd_bars.png", "contact_sheet.png")
SEGMENT_S = 6.0  # seconds shown in the raster and the contact sheet


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")


def _first(outputs: dict, label: str) -> np.ndarray:
    return outputs[label][0][0]  # first run, first validation part


def speed_histograms(path: Path, labels: Sequence[str], outputs: dict, natural: str) -> None:
    import matplotlib.pyplot as plt

    nat = np.concatenate([metrics.speed_values(m).ravel() for m in outputs[natural][0]])
    edges = np.linspace(0.0, float(np.percentile(nat, 99.0)) * 1.5 + 1e-6, 31)
    others = [lb for lb in labels if lb != natural]
    cols = min(3, max(1, len(others)))
    rows = math.ceil(len(others) / cols) or 1
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 2.8 * rows), squeeze=False)
    for ax, label in zip(axes.ravel(), others):
        v = np.concatenate([metrics.speed_values(m).ravel() for m in outputs[label][0]])
        ax.hist(nat, bins=edges, density=True, histtype="stepfilled", color="0.8", label="natural")
        ax.hist(np.clip(v, 0, edges[-1]), bins=edges, density=True, histtype="step", lw=1.6, color="C0", label=label)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("joint speed (cm/s)", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7)
    for ax in axes.ravel()[len(others):]:
        ax.axis("off")
    fig.suptitle("Joint-speed histograms on the validation parts (grey: natural motion)", fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def bc_raster(path: Path, labels: Sequence[str], outputs: dict, onsets: np.ndarray | None,
              variant: beats.Variant) -> None:
    import matplotlib.pyplot as plt

    n = int(SEGMENT_S * 20)
    fig, ax = plt.subplots(figsize=(10, 0.45 * (len(labels) + 1) + 1.0))
    if onsets is not None:
        o = onsets[onsets < SEGMENT_S]
        ax.vlines(o, -0.5, len(labels) - 0.5, color="0.85", lw=1.0, zorder=0)
        ax.plot(o, np.full(len(o), len(labels)), "|", color="k", ms=12, label="audio onsets")
    wrists = beats.Variant(variant.sigma, variant.order, variant.threshold, ("RightHand", "LeftHand"))
    for i, label in enumerate(labels):
        m = _first(outputs, label)[:n]
        for j, b in enumerate(beats.motion_beats(m, variant=wrists)):
            ax.plot(b, np.full(len(b), len(labels) - 1 - i + (0.15 if j else -0.15)), "v" if j else "^",
                    color=f"C{j}", ms=5, label=("right wrist beats" if j == 0 else "left wrist beats") if i == 0 else None)
    ax.set_yticks(range(len(labels) + 1), [*reversed(labels), "onsets"], fontsize=8)
    ax.set_xlim(0, SEGMENT_S)
    ax.set_xlabel("seconds from the start of the first validation part")
    ax.set_title("Audio onsets (librosa) and motion beats (wrist-speed minima) over one segment", fontsize=10)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=3, frameon=False)  # off the rows
    _save(fig, path)
    plt.close(fig)


def fgd_bars(path: Path, rows: Sequence[dict]) -> None:
    import matplotlib.pyplot as plt

    scored = [r for r in rows if r.get("fgd") is not None]
    fig, ax = plt.subplots(figsize=(8, 0.5 * len(scored) + 1.2))
    floor = next((r for r in scored if r.get("kind") == "natural"), None)
    if floor is not None and floor.get("fgd_low") is not None:
        ax.axvspan(floor["fgd_low"], floor["fgd_high"], color="0.88", label="floor interval")
        ax.axvline(floor["fgd"], color="k", lw=1.0, label="floor (natural)")
    y = np.arange(len(scored))[::-1]
    values = [r["fgd"] for r in scored]
    lo = [r["fgd"] - (r.get("fgd_low") or r["fgd"]) for r in scored]
    hi = [(r.get("fgd_high") or r["fgd"]) - r["fgd"] for r in scored]
    ax.barh(y, values, color=["0.5" if r.get("kind") == "natural" else "C0" for r in scored])
    ax.errorbar(values, y, xerr=[np.maximum(lo, 0), np.maximum(hi, 0)], fmt="none", ecolor="k", capsize=3)
    ax.set_yticks(y, [r["label"] for r in scored], fontsize=8)
    ax.set_xlabel("FGD (feature space; bars: mean over encoder seeds, whiskers: 95 % bootstrap interval)")
    ax.legend(fontsize=7)
    _save(fig, path)
    plt.close(fig)


def contact_sheet(path: Path, labels: Sequence[str], outputs: dict, frames: int = 6) -> None:
    import matplotlib.pyplot as plt

    n = int(SEGMENT_S * 20)
    picks = np.linspace(0, n - 1, frames).round().astype(int)
    fig, axes = plt.subplots(len(labels), frames, figsize=(1.6 * frames, 1.9 * len(labels)), squeeze=False)
    shown = np.concatenate([_first(outputs, lb)[:n, :, :2].reshape(-1, 2) for lb in labels])
    lo, hi = shown.min(axis=0), shown.max(axis=0)
    pad = 0.1 * (hi - lo)
    for i, label in enumerate(labels):
        m = _first(outputs, label)
        for k, t in enumerate(picks):
            ax = axes[i, k]
            p = m[min(t, len(m) - 1)]
            for j, parent in enumerate(PARENTS):
                if parent >= 0:
                    ax.plot([p[j, 0], p[parent, 0]], [p[j, 1], p[parent, 1]], "-", color="C0", lw=1.2)
            ax.plot(p[JOINT_INDEX["Head"], 0], p[JOINT_INDEX["Head"], 1], "o", color="C3", ms=4)
            ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
            ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if k == 0:
                ax.set_ylabel(label, fontsize=7)
            if i == 0:
                ax.set_title(f"{t / 20:.1f} s", fontsize=8)
    fig.suptitle("Positions over one segment, front view (BVH x right, y up)", fontsize=10)
    _save(fig, path)
    plt.close(fig)


def _value(row: dict, name: str, digits: int) -> str:
    v = row.get(name)
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return '<td data-column="{0}" data-value="">n/a</td>'.format(name)
    return f'<td data-column="{name}" data-value="{v!r}">{v:.{digits}f}</td>'


def write_report(out: Path, rows: Sequence[dict], outputs: dict, ref, valid_parts, *, title: str) -> Path:
    """Write the four PNGs and ``report.html`` into ``out``.

    rows: ``evaluation.csv``'s rows (dicts, in order); outputs: ``{label: [per run: [validation-part
    motions]]}``; ref: the :class:`scoring.Reference` (onsets, BC variant, FGD settings).
    """
    import matplotlib

    matplotlib.use("Agg")
    from . import scoring

    out = Path(out)
    labels = [r["label"] for r in rows if r["label"] in outputs]
    natural = next(r["label"] for r in rows if r.get("kind") == "natural")
    aligned = [lb for lb in labels if len(_first(outputs, lb)) == len(outputs[natural][0][0])]
    speed_histograms(out / IMAGES[0], labels, outputs, natural)
    bc_raster(out / IMAGES[1], aligned, outputs, None if ref.onsets is None else ref.onsets[0], ref.variant)
    if any(r.get("fgd") is not None for r in rows):
        fgd_bars(out / IMAGES[2], rows)
    contact_sheet(out / IMAGES[3], aligned, outputs)
    cols = [c for c in COLUMNS if any(c[0] in r for r in rows)]
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in cols)
    body = "\n".join("<tr><th>{}</th><td>{}</td>{}<td>{}</td></tr>".format(
        html.escape(r["label"]), html.escape(str(r.get("kind", ""))),
        "".join(_value(r, c, d) for c, _, d in cols), html.escape(str(r.get("fgd_vs_floor", ""))))
        for r in rows)
    notes = scoring.describe(ref) + "\n" + scoring.resolution(rows)
    figures = "\n".join(f'<figure><img src="{name}" alt="{name}"><figcaption>{name}</figcaption></figure>'
                        for name in IMAGES if (out / name).exists())
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>
body {{ font: 14px/1.4 sans-serif; margin: 2em; max-width: 1100px; }}
table {{ border-collapse: collapse; font-size: 12px; }}
td, th {{ border: 1px solid #bbb; padding: 3px 6px; text-align: right; }}
tbody th {{ text-align: left; }}
img {{ max-width: 100%; border: 1px solid #ddd; }}
pre {{ white-space: pre-wrap; background: #f6f6f6; padding: 0.8em; }}
</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Every system on the validation parts of the corpus; the numbers are those of <code>evaluation.csv</code>.</p>
<table id="measures"><thead><tr><th>system</th><th>kind</th>{head}<th>FGD vs floor</th></tr></thead>
<tbody>
{body}
</tbody></table>
<pre>{html.escape(notes.strip())}</pre>
{figures}
</body></html>
"""
    return write_text(out / "report.html", page)
