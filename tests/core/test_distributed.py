"""Training on several ranks (torch.distributed over gloo) is the one-process training.

Real processes on this machine: ``python -m ddcccae_core train --nproc-per-node 2`` starts
two ranks under torchrun's agent, on the real BEAT pair with the tiny preset. What is
compared, and why the bounds are what they are:

The two runs compute the same per-window quantities (row-wise layers on the same weights
and windows; the CCA in float64 on the same gathered codes) and differ only in the order in
which the B windows' terms of each sum over the batch are added: one process adds all B in
its BLAS's order; two ranks each add their B/2 and gloo adds the two partial sums (DDP's
division by 2 is exact). A float32 sum of terms that each went through at most n roundings
is, in any order, within γ_n·Σ|terms| of the exact sum (tests/rounding.py, Higham §3.1),
so two orders differ by at most **2·γ_n·Σ|terms|** with n = B + K: the batch (B windows)
plus the longest reduction inside one term (K: a layer's input width, 7·500 = 3500 for
the speech autoencoder, and linear_mse's sums over the output width).

- One step (``test_one_step…``): every gradient component against that bound, with the
  *shadow* Σ_b|term_b| computed window by window (tests/core/ddp_step.py); the CCA of the
  gathered global batch is bit-identical to the one-process CCA (the same float64
  operations on the same rows in the same order).
- A few epochs (``test_two_ranks_train…``): Adam turns gradient differences into weight
  differences non-linearly (a component whose gradient is near zero can flip the sign of
  its first step). The bound is propagated through the same training: a one-process run in
  which every step's every gradient component is pushed by its worst-case rounding error
  2·γ_n·Σ_b|term_b| (random sign, the shadow computed window by window at every step).
  Its distance from the plain run is the spread that rounding of the derived worst-case
  size produces in this training; the two-rank run, whose per-step differences are far
  below the worst case (the one-step test measures how far), must stay within it.
  Losses: plus the evaluation's own rounding, 2·γ_n·|loss| per epoch.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ddcccae_core.research import distributed, train
from ddcccae_core.research.model import cca_correlation
from tests.rounding import gamma_worst
from tests.support import FIXTURES, ROOT

DATA = FIXTURES / "beat_scott"
TINY = ROOT / "presets" / "train" / "tiny.toml"
PYTHON = sys.executable
#: No launch here waits longer (the tiny preset trains in about 10 s on two ranks).
RUN_TIMEOUT_S = 300
#: The longest reduction inside one term of a tiny-preset gradient (the speech window, 7·500).
K_TINY = 7 * 500


def _env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR",
                                                             "MASTER_PORT", "TORCHELASTIC_RUN_ID")}
    env.update({"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", **extra})
    return env


def _train(*args, env=None, timeout=RUN_TIMEOUT_S) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "ddcccae_core", "train", *map(str, args)], cwd=ROOT, env=env or _env(),
                          capture_output=True, text=True, timeout=timeout)


def _tiny_args(out, *extra):
    return ["--config", TINY, "--data", DATA, "--out", out, "--quiet", *extra]


def _error_lines(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith("error:")]


def _load(path):
    return torch.load(path, weights_only=True)


# --------------------------------------------------------------------------------------
# one step


def test_one_step_on_two_ranks_is_the_one_process_step(tmp_path):
    out = tmp_path / "step.npz"
    done = subprocess.run([PYTHON, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           str(ROOT / "tests" / "core" / "ddp_step.py"), str(out)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-3000:]
    d = np.load(out, allow_pickle=False)
    B = int(d["batch"])
    bound = 2 * gamma_worst(B + K_TINY)
    # the CCA on the gathered global batch: the one-process value exactly, on every rank
    assert (d["two_cca_per_rank"] == d["one_terms"][1]).all(), (d["two_cca_per_rank"], d["one_terms"])
    # the shares' weighted MSEs sum to the whole batch's MSE (float32 sums over B·D elements
    # in another order: 2·γ_(B·D)·|MSE|, every term non-negative, so the shadow is the MSE)
    assert abs(d["two_terms"][0] - d["one_terms"][0]) <= 2 * gamma_worst(B * K_TINY) * abs(d["one_terms"][0])
    worst = 0.0
    for key in d.files:
        if not key.startswith("one_") or key == "one_terms":
            continue
        name = key[4:]
        one, two, shadow = d[f"one_{name}"], d[f"two_{name}"], d[f"shadow_{name}"]
        diff = np.abs(two.astype(np.float64) - one)
        assert (diff <= bound * shadow + 1e-30).all(), (name, float((diff / (shadow + 1e-30)).max()), bound)
        worst = max(worst, float((diff / np.maximum(shadow, 1e-30)).max()))
    print(f"\none stage-1 step, B = {B}: max |Δgradient| / Σ|terms| = {worst:.3g}; bound 2·γ_(B+K) = {bound:.3g}")


# --------------------------------------------------------------------------------------
# the per-window arrays, sharded through the cache folder


def test_sharded_per_window_arrays_are_the_one_process_arrays_bit_for_bit(tmp_path):
    out = tmp_path / "arrays.npz"
    done = subprocess.run([PYTHON, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           str(ROOT / "tests" / "core" / "shard_arrays.py"), str(out), str(tmp_path / "cache"),
                           str(tmp_path / "run")], cwd=ROOT, env=_env(), capture_output=True, text=True,
                          timeout=RUN_TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-3000:]
    d = np.load(out, allow_pickle=False)
    names = sorted(k[len("sharded_"):] for k in d.files if k.startswith("sharded_"))
    # the CCA targets of both autoencoders, the regression's inputs and embedding targets, the
    # predictions: each for the training and the validation windows
    assert len(names) == 10, names
    calls = d["calls_per_rank"]
    assert (calls > 0).all() and calls.sum() == d["calls_one_process"], calls  # every chunk once, on one rank
    for name in names:
        sharded, memory = d[f"sharded_{name}"], d[f"memory_{name}"]
        # the same chunk (or take) through the same float32 operations at one thread each: the
        # same bits, whichever rank computed it
        assert sharded.shape == memory.shape and sharded.dtype == memory.dtype == np.float32, name
        assert np.array_equal(sharded, memory), (name, float(np.abs(sharded - memory).max()))
    print(f"\nsharded arrays: chunks or takes per rank {calls.tolist()}, all 10 arrays equal bit for bit")
    assert list(d["scratch_left"]) == ["False"]  # the run's scratch folder is gone


# --------------------------------------------------------------------------------------
# a few epochs


class WorstCaseRounding:
    """A Trainer.on_gradients hook: adds to every gradient component ±2·γ_n·Σ_b|term_b| (random
    sign), the shadow from one backward per window of the batch (the stage's loss as the trainer
    computes it; stage 1's CCA term through window b's code with ∂C/∂h_b held fixed)."""

    def __init__(self, trainer: train.Trainer, seed: int = 1):
        self.t = trainer
        self.gen = torch.Generator().manual_seed(seed)
        self.targets = None

    def _stage1_targets(self):
        t, c, tr = self.t, self.t.model_cfg, self.t.train
        n = len(tr.windows)
        sy = train.whitening_projection(tr.motion_windows, n, c.speech_ae.cca_target_dim, t.cfg.seed,
                                        t.cfg.max_pca_rows)
        sx = train.whitening_projection(tr.speech_windows, n, c.motion_ae.cca_target_dim, t.cfg.seed + 1,
                                        t.cfg.max_pca_rows)
        return sy, sx

    def terms(self, stage, rows, module):
        """Window b's term of the batch loss, for each b (a generator of scalars)."""
        B, m, c, tr = len(rows), self.t.model, self.t.model_cfg, self.t.train
        if stage != "dcccae":
            for b in range(B):  # a mean over the batch: window b's term is its own mean / B
                yield module.loss(rows[b:b + 1]).sum() / B
            return
        if self.targets is None:
            self.targets = self._stage1_targets()
        (my, py), (mx, px) = self.targets
        x, y = tr.speech_windows(rows), tr.motion_windows(rows)
        with torch.enable_grad():
            h = m.speech_ae.encoder(x).detach().requires_grad_(True)
            g = m.motion_ae.encoder(y).detach().requires_grad_(True)
            cca = c.speech_ae.cca_weight * cca_correlation(h, (y - my) @ py, c.speech_ae.cca_ridge) \
                + c.motion_ae.cca_weight * cca_correlation(g, (x - mx) @ px, c.motion_ae.cca_ridge)
            dh, dg = torch.autograd.grad(cca, [h, g])
        for b in range(B):
            xb, yb = x[b:b + 1], y[b:b + 1]
            hb, gb = m.speech_ae.encoder(xb), m.motion_ae.encoder(yb)
            yield (m.speech_ae.decoder.mse(hb, xb) + m.motion_ae.decoder.mse(gb, yb)) / B \
                - (hb * dh[b:b + 1]).sum() - (gb * dg[b:b + 1]).sum()

    def __call__(self, stage, rows, module):
        params = [p for p in module.parameters()]
        grads = [p.grad.clone() for p in params]
        shadow = [torch.zeros_like(p) for p in params]
        for term in self.terms(stage, rows, module):
            for s, gp in zip(shadow, torch.autograd.grad(term, params, allow_unused=True)):
                if gp is not None:
                    s += gp.abs()
        err = 2 * gamma_worst(len(rows) + K_TINY)
        for p, g, s in zip(params, grads, shadow):
            sign = torch.randint(0, 2, p.shape, generator=self.gen).to(p.dtype) * 2 - 1
            p.grad = g + err * s * sign


def _one_process(out, hook: bool):
    from ddcccae_core.research import dataset

    model_cfg, train_cfg = train.load_config(TINY)
    takes = dataset.load_corpus(DATA, kind=model_cfg.speech_kind)
    parts, valid = dataset.split_validation(takes, train_cfg.validation_seconds)
    t = train.Trainer(model_cfg, train_cfg, parts, valid, out, progress=False, log=lambda m: None)
    if hook:
        t.on_gradients = WorstCaseRounding(t)
    return _load(t.run())


def _max_dw(a, b) -> float:
    return max(float((a["state"][k].double() - b["state"][k].double()).abs().max()) for k in a["state"])


def _max_dloss(a, b) -> float:
    return max(abs(ra[i] - rb[i]) for s in train.STAGES for ra, rb in zip(a["history"][s], b["history"][s])
               for i in (1, 2))


def test_two_ranks_train_the_one_process_model_within_the_propagated_rounding_bound(tmp_path):
    done = _train(*_tiny_args(tmp_path / "two", "--nproc-per-node", 2))
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("wrote") == 1  # the launcher's line, not one per rank
    two = _load(tmp_path / "two" / train.CHECKPOINT)
    one = _one_process(tmp_path / "one", hook=False)
    spread = _one_process(tmp_path / "perturbed", hook=True)
    bound_w = _max_dw(one, spread)
    loss_scale = max(abs(r[i]) for s in train.STAGES for r in one["history"][s] for i in (1, 2))
    bound_loss = _max_dloss(one, spread) + 2 * gamma_worst(256 + K_TINY) * loss_scale
    dw, dloss = _max_dw(one, two), _max_dloss(one, two)
    print(f"\nN=2 vs N=1, tiny preset, 3 epochs per stage: max |Δweight| {dw:.3g} (bound {bound_w:.3g}), "
          f"max |Δloss| per epoch {dloss:.3g} (bound {bound_loss:.3g})")
    for s in train.STAGES:
        print(f"  {s}: N=1 train/valid " + " ".join(f"{r[1]:.6f}/{r[2]:.6f}" for r in one["history"][s])
              + "\n" + " " * (len(s) + 4) + "N=2 train/valid " + " ".join(f"{r[1]:.6f}/{r[2]:.6f}"
                                                                         for r in two["history"][s]))
    assert 0 < bound_w < 1e-3  # the propagated rounding spread is small, and not zero
    assert dw <= bound_w and dloss <= bound_loss
    assert [len(two["history"][s]) for s in train.STAGES] == [3, 3, 3]
    # train_log.json: the world size and every rank's own share and pace per stage
    import json

    log = json.loads((tmp_path / "two" / "train_log.json").read_text())
    assert log["world_size"] == 2
    for stage in train.STAGES:
        ranks = log["rank_timing"][stage]
        assert [r["rank"] for r in ranks] == [0, 1]
        assert all(r["seconds"] > 0 and r["windows_per_second"] > 0 for r in ranks)
        # each rank saw its share of every batch (within one window per batch of an even split);
        # together, every window of every epoch
        if stage != "postfilter":
            assert sum(r["windows"] for r in ranks) == 3 * log["train_frames"]
        assert abs(ranks[0]["windows"] - ranks[1]["windows"]) <= 3 * math.ceil(log["train_frames"] / 256)


# --------------------------------------------------------------------------------------
# resuming with another number of ranks


def _kill_when_checkpoint(proc: subprocess.Popen, ckpt: Path, timeout: float = RUN_TIMEOUT_S) -> None:
    deadline = time.monotonic() + timeout
    while not ckpt.exists():
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "no checkpoint written"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the launcher and its ranks, mid-run
    proc.wait(timeout=30)


def test_a_run_stopped_on_two_ranks_resumes_on_one_and_says_so(tmp_path):
    cfg = tmp_path / "long.toml"
    cfg.write_text(TINY.read_text().replace("epochs_dcccae = 3", "epochs_dcccae = 400"))
    out = tmp_path / "run"
    proc = subprocess.Popen([PYTHON, "-m", "ddcccae_core", "train", "--config", str(cfg), "--data", str(DATA),
                             "--out", str(out), "--quiet", "--nproc-per-node", "2"], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    _kill_when_checkpoint(proc, out / train.CHECKPOINT)
    mid = _load(out / train.CHECKPOINT)  # whole: written to a temporary file and moved into place
    assert mid["distributed"]["world_size"] == 2 and mid["progress"]["stage"] == "dcccae"
    done = _train("--config", cfg, "--data", DATA, "--out", out, "--quiet")
    assert done.returncode == 0, done.stderr[-2000:]
    assert "written by 2 ranks, resumed on 1" in done.stdout + done.stderr
    final = _load(out / train.CHECKPOINT)
    assert final["progress"]["stage"] == "done" and final["distributed"]["world_size"] == 1
    assert len(final["history"]["dcccae"]) == 400


def test_the_run_scratch_is_removed_at_the_end_and_a_killed_runs_leftovers_at_its_resume(tmp_path):
    cfg = tmp_path / "long.toml"
    cfg.write_text(TINY.read_text().replace("epochs_dcccae = 3", "epochs_dcccae = 60"))
    out, cache = tmp_path / "run", tmp_path / "cache"
    args = ["--config", str(cfg), "--data", str(DATA), "--out", str(out), "--quiet", "--nproc-per-node", "2",
            "--cache", str(cache)]
    proc = subprocess.Popen([PYTHON, "-m", "ddcccae_core", "train", *args], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    _kill_when_checkpoint(proc, out / train.CHECKPOINT)  # mid stage 1
    left = list(cache.glob("run-*"))
    assert len(left) == 1 and {p.name for p in left[0].iterdir()} >= {"targets-speech.npy", "targets-motion.npy"}
    (left[0] / ".tmp-codes-train.npy").write_bytes(b"half")  # as a rank killed mid-write leaves it
    done = _train(*args)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "resuming" in done.stdout + done.stderr
    assert not list(cache.glob("run-*")), list(cache.rglob("run-*/*"))  # removed at the start and at the end
    final = _load(out / train.CHECKPOINT)
    assert final["progress"]["stage"] == "done" and len(final["history"]["dcccae"]) == 60


# --------------------------------------------------------------------------------------
# bad input: one clear line, nothing lost


def test_nproc_per_node_zero_is_one_line(tmp_path):
    done = _train(*_tiny_args(tmp_path / "o", "--nproc-per-node", 0), timeout=60)
    assert done.returncode == 2
    assert _error_lines(done.stderr) == ["error: --nproc-per-node must be an integer from 1 to 1024, got 0"], done.stderr
    assert not (tmp_path / "o" / train.CHECKPOINT).exists()


def test_more_ranks_than_windows_in_a_batch_is_refused_before_training(tmp_path):
    cfg = tmp_path / "b2.toml"
    cfg.write_text(TINY.read_text().replace("batch_size = 256", "batch_size = 2"))
    done = _train("--config", cfg, "--data", DATA, "--out", tmp_path / "o", "--quiet", "--nproc-per-node", 3)
    assert done.returncode == 2
    lines = _error_lines(done.stderr)
    assert any("3 ranks but stage dcccae's smallest batch holds 2 windows" in ln and "use at most 2 ranks" in ln
               for ln in lines), done.stderr[-2000:]
    assert lines[-1].startswith("error: rank ") and "exited with status 2" in lines[-1]
    assert "Traceback" not in done.stderr
    assert not (tmp_path / "o" / train.CHECKPOINT).exists()


def _two_nodes(tmp_path, out, *, env2=None, timeout="30", cfg=TINY):
    """Two "nodes" on this machine: two launchers (one rank each) joined by the c10d rendezvous."""
    port = _free_port()
    args = ["-m", "ddcccae_core", "train", "--config", str(cfg), "--data", str(DATA), "--out", str(out), "--quiet",
            "--nproc-per-node", "1", "--nnodes", "2", "--rdzv-endpoint", f"127.0.0.1:{port}", "--rdzv-id", "t",
            "--timeout", timeout]
    procs = [subprocess.Popen([PYTHON, *args], cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, start_new_session=True) for e in (_env(), env2 or _env())]
    return procs


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mixed_versions_across_nodes_are_detected_at_start(tmp_path):
    procs = _two_nodes(tmp_path, tmp_path / "o", env2=_env(DDCCCAE_VERSION_LINE="torch 2.12.0 python 3.11.9"))
    outs = [p.communicate(timeout=RUN_TIMEOUT_S) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 2, err[-2000:]
        assert any("mixed versions across the ranks" in ln and "torch 2.12.0" in ln for ln in _error_lines(err)), err
    assert not (tmp_path / "o" / train.CHECKPOINT).exists()


def test_a_rank_that_dies_stops_the_others_with_one_line_and_the_checkpoint_survives(tmp_path):
    cfg = tmp_path / "long.toml"
    cfg.write_text(TINY.read_text().replace("epochs_dcccae = 3", "epochs_dcccae = 400"))
    out = tmp_path / "o"
    first, second = _two_nodes(tmp_path, out, cfg=cfg, timeout="30")
    _kill_when_checkpoint(second, out / train.CHECKPOINT)  # the whole second "node", mid-epoch
    t0 = time.monotonic()
    _, err = first.communicate(timeout=120)
    waited = time.monotonic() - t0
    assert first.returncode == 2
    lines = _error_lines(err)
    assert any("another rank stopped or stopped answering" in ln and "resume" in ln for ln in lines), err[-3000:]
    assert waited < 30 + 15, waited  # within the process group's timeout (plus the agent's shutdown)
    ckpt = _load(out / train.CHECKPOINT)  # the last checkpoint, whole
    assert ckpt["progress"]["stage"] == "dcccae"
    print(f"\nthe surviving node stopped {waited:.1f} s after the other was killed")


def test_a_rendezvous_that_cannot_form_times_out_with_one_line(tmp_path):
    port = _free_port()
    t0 = time.monotonic()
    done = _train(*_tiny_args(tmp_path / "o", "--nproc-per-node", 1, "--nnodes", 2, "--rdzv-endpoint",
                              f"127.0.0.1:{port}", "--timeout", 10), timeout=120)
    waited = time.monotonic() - t0
    assert done.returncode == 2
    lines = _error_lines(done.stderr)
    assert lines and "did not form within 10 s" in lines[-1], done.stderr[-2000:]
    assert waited < 60
    assert not (tmp_path / "o").exists() or not (tmp_path / "o" / train.CHECKPOINT).exists()


def test_the_one_process_world_changes_nothing():
    w = distributed.World()
    rows = torch.arange(10)
    assert w.share(rows) is rows and w.counts(10) == [10]
    h = torch.randn(10, 3)
    assert w.gather_rows(h, 10) is h
    assert distributed.World(size=3, rank=1).counts(10) == [4, 3, 3]
    assert torch.equal(distributed.World(size=3, rank=2).share(rows), torch.tensor([7, 8, 9]))
