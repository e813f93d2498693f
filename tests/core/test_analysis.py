"""Table 1 on the real BEAT take: the function, the files it writes, the command line, bad input."""

import csv
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from ddcccae_core.research import analysis
from ddcccae_core.common.errors import DatasetError
from tests.support import FIXTURES, ROOT

BEAT = FIXTURES / "beat_scott"


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    """The BEAT pair as a one-take corpus in the GENEA 2020 layout."""
    root = tmp_path_factory.mktemp("corpus")
    for sub, ext in (("Audio", "wav"), ("Motion", "bvh")):
        (root / "Training_data" / sub).mkdir(parents=True)
        os.symlink(BEAT / f"2_scott_0_1_1.{ext}", root / "Training_data" / sub / f"Recording_001.{ext}")
    return root


@pytest.fixture(scope="module")
def table(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("table")
    rows = analysis.run_analyse(corpus, out, progress=False)
    return rows, out


def test_table1_rows_are_finite_correlations(table):
    rows, _ = table
    assert [(r.label, r.width) for r in rows] == [
        ("Wave-form", 1), ("Wave-form", 3), ("Wave-form", 5), ("Wave-form", 7),
        ("MFCC", 1), ("MFCC", 3), ("MFCC", 5), ("MFCC", 7)]
    for r in rows:
        for v in (r.train, r.valid, r.chance):
            assert math.isfinite(v) and 0.0 <= v <= 1.0, r
        # 38.8 s of training in two parts of 19.4 s: two 10 s segments each; 25 s of validation: three
        assert (r.train_segments, r.valid_segments) == (4, 3)
    # MFCC carries more about the motion than the shifted (mismatched) pairing of the same streams
    mfcc = [r for r in rows if r.label == "MFCC"]
    assert np.mean([r.train - r.chance for r in mfcc]) > 0.05


def test_table1_files(table):
    rows, out = table
    md = (out / "table1.md").read_text()
    assert "| Feature | Width | CCA Train | CCA Valid |" in md
    assert f"| MFCC | 1 | {rows[4].train:.3f} | {rows[4].valid:.3f} |" in md
    assert "train 38.8 s in 2 part(s), valid 25.0 s in 1 part(s)" in md
    with open(out / "table1.csv", newline="") as f:
        lines = list(csv.DictReader(f))
    assert len(lines) == 8 and lines[0]["feature"] == "Wave-form" and lines[7]["width"] == "7"
    assert float(lines[7]["cca_valid"]) == pytest.approx(rows[7].valid, abs=1e-6)


def test_extra_streams_become_rows(corpus):
    # a stand-in for a model's embedding: the motion itself, which must correlate perfectly
    perfect = analysis.Stream("motion itself", 1, "mfcc", lambda take: take.motion.reshape(take.n_frames, -1))
    rows = analysis.run_analyse(corpus, None, progress=False, extra=[perfect], widths=(1,))
    assert [r.label for r in rows] == ["Wave-form", "MFCC", "motion itself"]
    assert rows[-1].train == pytest.approx(1.0, abs=1e-3) and rows[-1].valid == pytest.approx(1.0, abs=1e-3)


def test_cli_writes_the_table(corpus, tmp_path):
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "ddcccae_core", "analyse", "--data", str(corpus),
                           "--out", str(out), "--quiet"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert "| Wave-form | 1 |" in proc.stdout
    assert (out / "table1.md").is_file() and (out / "table1.csv").is_file()


def test_cli_empty_folder_is_one_line_and_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "ddcccae_core", "analyse", "--data", str(tmp_path), "--quiet"],
                          cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(tmp_path) in lines[0]


def test_even_width_is_refused():
    with pytest.raises(DatasetError, match="odd"):
        analysis.stacked_speech(None, 4)


def test_takes_too_short_for_validation_give_n_a(tmp_path):
    # 40 s of capture (< 2 x 25 s): the take stays whole in training, validation is empty
    from dataclasses import replace
    from ddcccae_core.motion import bvh
    full = bvh.read_bvh(BEAT / "2_scott_0_1_1.bvh")
    bvh.write_bvh(tmp_path / "short.bvh", replace(full, motion=full.motion[:600]))
    os.symlink(BEAT / "2_scott_0_1_1.wav", tmp_path / "short.wav")
    notes = []
    rows = analysis.run_analyse(tmp_path, tmp_path / "out", progress=False, widths=(1,), report=notes.append)
    assert all(math.isnan(r.valid) and r.valid_segments == 0 and 0 <= r.train <= 1 for r in rows)
    md = (tmp_path / "out" / "table1.md").read_text()
    assert "| n/a |" in md and "1 take(s) shorter than 2 x 25 s kept whole in train" in md
    assert any("speech is 64.0 s but motion 40.0 s" in n for n in notes)
