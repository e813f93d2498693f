"""Training throughput per stage (windows/s) with the paper's preset, and the projected wall
time of the paper's full setup (~290,000 training frames, 500 epochs per stage) on this machine.

Data: the real BEAT pair (tests/fixtures/beat_scott), its training parts and their mirror
images repeated until an epoch holds several 4096-window batches. Baselines in the same run:

- one optimiser step of both stage-1 autoencoders on the same 4096-window batch, with the
  reconstruction loss as written (``F.mse_loss(decoder(h), x)``, which forms the 3500-d
  reconstruction) or ``MLP.mse`` (model.linear_mse, which does not), and with glibc's
  default allocator settings or train.keep_freed_memory; the four variants interleaved
  round by round so that load on the shared machine hits them alike;
- the CCA term against the *raw* other-modality window (a 945- or 3500-dimensional
  covariance per batch, what eq. 1 says literally) versus the whitened principal
  components train.py uses.
"""

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from ddcccae_core.research import dataset, train  # noqa: E402
from ddcccae_core.research.model import cca_correlation  # noqa: E402

PAPER_FRAMES = 290_000
PAPER_EPOCHS = 500
EPOCHS = 6  # per stage, measured (the first includes warm-up)
TILES = 16  # copies of the BEAT training parts: 24,800 windows, 7 batches of ~3,500 per epoch


def measure(threads: int, tiled, model_cfg, train_cfg) -> dict:
    cfg = dataclasses.replace(train_cfg, threads=threads, epochs_dcccae=EPOCHS, epochs_regression=EPOCHS,
                              epochs_postfilter=EPOCHS, checkpoint_every=10_000)
    with tempfile.TemporaryDirectory() as out:
        trainer = train.Trainer(model_cfg, cfg, tiled, [], out, progress=False, log=lambda m: None)
        trainer.run()
    return trainer.timing


def reconstruction_steps(tiled, model_cfg, batch_size: int, rounds: int = 5) -> dict[tuple[str, str], float]:
    """Median seconds of one Adam step on both autoencoders (window gather included) for
    each (loss, allocator) variant: loss "direct" (F.mse_loss of the formed reconstruction)
    or "MLP.mse"; allocator "glibc default" (allocations over 32 MB mmap()ed afresh) or
    "kept" (train.keep_freed_memory). Variants are interleaved round by round."""
    from ddcccae_core.research.model import GestureModel

    torch.manual_seed(0)
    model = GestureModel(model_cfg)
    aes = [model.speech_ae, model.motion_ae]
    opt = torch.optim.Adam([p for ae in aes for p in ae.parameters()], lr=2e-4)
    streams = train.make_streams(tiled, *_norms(tiled), model_cfg.context)
    rows = torch.randperm(len(streams.windows), generator=torch.Generator().manual_seed(0))[:batch_size]
    losses = {"direct": lambda ae, x: F.mse_loss(ae.decoder(ae.encoder(x)), x),
              "MLP.mse": lambda ae, x: ae.decoder.mse(ae.encoder(x), x)}

    def step(loss: str, allocator: str) -> float:
        if allocator == "kept":
            train.keep_freed_memory()
        else:
            train.set_malloc_thresholds(mmap=32 << 20, trim=128 << 10)  # glibc's defaults
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        views = [streams.speech_windows(rows), streams.motion_windows(rows)]
        total = sum(losses[loss](ae, x) for ae, x in zip(aes, views))
        total.backward()
        opt.step()
        return time.perf_counter() - t0

    variants = [(loss, alloc) for loss in losses for alloc in ("glibc default", "kept")]
    times: dict[tuple[str, str], list[float]] = {v: [] for v in variants}
    for v in variants:
        step(*v)  # warm-up
    for _ in range(rounds):
        for v in variants:
            times[v].append(step(*v))
    train.keep_freed_memory()
    return {v: float(np.median(t)) for v, t in times.items()}


def cca_step(h: torch.Tensor, target: torch.Tensor, repeats: int = 3) -> float:
    best = float("inf")
    for _ in range(repeats):
        x = h.detach().clone().requires_grad_(True)
        t0 = time.perf_counter()
        cca_correlation(x, target, 1e-3).backward()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> int:
    model_cfg, train_cfg = train.load_config(ROOT / "presets" / "train" / "paper.toml")
    takes = dataset.load_corpus(ROOT / "tests" / "fixtures" / "beat_scott", kind=model_cfg.speech_kind)
    parts, _ = dataset.split_validation(takes, train_cfg.validation_seconds, mirror=True)
    tiled = parts * TILES
    n = sum(t.n_frames for t in tiled)
    print(f"paper preset, batch {train_cfg.batch_size}; {n} real training windows per epoch "
          f"({len(tiled)} BEAT parts), {EPOCHS} epochs per stage")

    results = {}
    for threads in (1, 2):
        timing = measure(threads, tiled, model_cfg, train_cfg)
        results[threads] = timing
        line = ", ".join(f"{s} {timing[s]['windows_per_second']:.0f}" for s in train.STAGES)
        print(f"torch threads {threads}: windows/s  {line}")
    best = max(results, key=lambda k: sum(1 / results[k][s]["windows_per_second"] for s in train.STAGES) ** -1)
    timing = results[best]
    windows = {"dcccae": PAPER_FRAMES, "regression": PAPER_FRAMES,
               "postfilter": PAPER_FRAMES / train_cfg.postfilter_stride}
    hours = {s: windows[s] * PAPER_EPOCHS / timing[s]["windows_per_second"] / 3600 for s in train.STAGES}
    print(f"projected paper setup ({PAPER_FRAMES} frames, {PAPER_EPOCHS} epochs/stage, {best} thread(s)): "
          + ", ".join(f"{s} {h:.2f} h" for s, h in hours.items()) + f"; total {sum(hours.values()):.2f} h "
          f"(target <= 3 h: {'met' if sum(hours.values()) <= 3 else 'NOT met'})")

    # Baseline: the reconstruction loss formed in full vs MLP.mse, same batches, interleaved.
    torch.set_num_threads(best)
    steps = reconstruction_steps(tiled, model_cfg, train_cfg.batch_size)
    base = steps[("direct", "glibc default")]
    print(f"stage-1 autoencoder step (both AEs with their window gathers, reconstruction loss only, "
          f"{train_cfg.batch_size} windows, {best} thread(s)):")
    for (loss, alloc), t in steps.items():
        print(f"  loss {loss:8s} allocator {alloc:14s} {1e3 * t:6.0f} ms  ({base / t:.2f}x)")

    # Baseline: the CCA term per 4096-window batch, raw window vs whitened components.
    g = torch.Generator().manual_seed(0)
    b = train_cfg.batch_size
    h = torch.randn(b, model_cfg.motion_ae.embed, generator=g)
    streams = train.make_streams(tiled, *_norms(tiled), model_cfg.context)
    rows = torch.arange(b) % len(streams.windows)
    raw_x = streams.speech_windows(rows)  # (4096, 3500): the motion AE's partner view
    raw_y = streams.motion_windows(rows)  # (4096, 945): the speech AE's partner view
    pcs = torch.randn(b, model_cfg.motion_ae.cca_target_dim, generator=g)
    t_pc = cca_step(h, pcs)
    t_raw_y, t_raw_x = cca_step(h, raw_y), cca_step(h, raw_x)
    print(f"CCA term per batch (forward + backward): whitened {pcs.shape[1]} PCs {1e3 * t_pc:.1f} ms; "
          f"raw motion window {raw_y.shape[1]}-d {1e3 * t_raw_y:.1f} ms ({t_raw_y / t_pc:.0f}x); "
          f"raw speech window {raw_x.shape[1]}-d {1e3 * t_raw_x:.1f} ms ({t_raw_x / t_pc:.0f}x)")
    return 0


def _norms(takes):
    from ddcccae_core.speech import features

    s = features.Standardiser.fit(np.concatenate([t.speech for t in takes]))
    m = features.Standardiser.fit(np.concatenate([t.motion.reshape(t.n_frames, -1) for t in takes]))
    return s, m


if __name__ == "__main__":
    sys.exit(main())
