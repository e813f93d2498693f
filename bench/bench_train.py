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

``--distributed`` (docs/model.md, "Training on a cluster"): windows/s per stage of one
process × 1 thread (the baseline), one process × 2 threads and 2 ranks × 1 thread (gloo,
torchrun's agent, each rank its share of every 4096-window batch), interleaved round by
round in one run; the all-reduce of each stage's gradients timed alone on the 2 ranks, as
a share of the stage's step; and the projection to 8 nodes × 16 cores on 60 h of speech,
and to one GPU, with the assumptions printed beside it.
"""

import dataclasses
import math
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


def paper_data(tiles: int = TILES, with_valid: bool = False):
    """(model config, train config, the BEAT training parts and their mirror images ``tiles``
    times[, its 25 s validation part ``tiles`` times])."""
    model_cfg, train_cfg = train.load_config(ROOT / "presets" / "train" / "paper.toml")
    takes = dataset.load_corpus(ROOT / "tests" / "fixtures" / "beat_scott", kind=model_cfg.speech_kind)
    parts, valid = dataset.split_validation(takes, train_cfg.validation_seconds, mirror=True)
    if with_valid:
        return model_cfg, train_cfg, parts * tiles, valid * tiles
    return model_cfg, train_cfg, parts * tiles


def stage_parameters(model) -> dict[str, int]:
    """Parameters each stage trains (and so all-reduces every step)."""
    count = lambda *mods: sum(p.numel() for m in mods for p in m.parameters())  # noqa: E731
    return {"dcccae": count(model.speech_ae, model.motion_ae),
            "regression": count(model.regression, model.motion_ae.decoder),
            "postfilter": count(model.postfilter)}


class PeakPrivate:
    """The highest private memory of this process (train._private_mb: what no other process
    shares) seen by a thread sampling every ``every`` seconds, in MB."""

    def __init__(self, every: float = 0.1):
        import threading

        self.peak, self._stop = 0.0, threading.Event()
        self._thread = threading.Thread(target=self._run, args=(every,), daemon=True)
        self._thread.start()

    def _run(self, every: float) -> None:
        while not self._stop.wait(every):
            self.peak = max(self.peak, train._private_mb())

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return max(self.peak, train._private_mb())


def rank_worker(out: str, tiles: int = TILES, epochs: int = EPOCHS, shared: int = 0, valid: int = 0) -> int:
    """One rank of the 2-rank measurement (started by torchrun; alone without it): train
    ``epochs`` per stage on the data tiled ``tiles`` times, then time the all-reduce of each
    stage's gradient alone; rank 0 writes a JSON of the timing."""
    import json

    from ddcccae_core.research import distributed

    sampler = PeakPrivate()
    model_cfg, train_cfg, tiled, held_out = paper_data(tiles, with_valid=True)
    cfg = dataclasses.replace(train_cfg, threads=1, epochs_dcccae=epochs, epochs_regression=epochs,
                              epochs_postfilter=epochs, checkpoint_every=10_000)
    world = distributed.start()
    try:
        # one output folder for all ranks (as a real run's --out): the cache folder's run scratch is named by it
        streams = Path(tempfile.gettempdir()) / "ddcccae-bench-streams" if shared else None
        trainer = train.Trainer(model_cfg, cfg, tiled, held_out if valid else [], Path(out).parent / "run",
                                progress=False, log=lambda m: None, world=world, streams_dir=streams)
        trainer.run()
        peak_private = world.all_rows([sampler.stop()])[:, 0].tolist()
        reduce_s = {}
        for stage, n in stage_parameters(trainer.model).items():
            flat = torch.zeros(n)  # DDP's buckets: the same bytes, summed by gloo
            times = []
            for _ in range(12 if world.distributed else 0):
                world.barrier()
                t0 = time.perf_counter()
                torch.distributed.all_reduce(flat)
                times.append(time.perf_counter() - t0)
            reduce_s[stage] = float(np.median(times[2:])) if times else 0.0
        if world.main:
            Path(out).write_text(json.dumps({"timing": trainer.timing, "rank_timing": trainer.rank_timing,
                                             "allreduce_s": reduce_s, "peak_private_mb": peak_private,
                                             "parameters": stage_parameters(trainer.model)}))
    finally:
        distributed.stop(world)
    return 0


def two_ranks(tiles: int = TILES, epochs: int = EPOCHS, ranks: int = 2, shared: int = 0, valid: int = 0) -> dict:
    import json
    import os
    import subprocess

    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ranks.json"
        env = dict(os.environ, PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
        worker = [str(Path(__file__).resolve()), "--rank-worker", str(out), str(tiles), str(epochs), str(shared),
                  str(valid)]
        launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(ranks)] \
            if ranks > 1 else [sys.executable]
        subprocess.run([*launch, *worker], check=True, env=env, cwd=ROOT)
        return json.loads(out.read_text())


def memory_main(hours: tuple[float, ...] = (0.5, 1.0)) -> int:
    """Peak RSS and private memory per rank for ``hours`` of speech (the bundled take's training
    parts and their mirror images tiled), 1 epoch per stage: one process, 2 ranks, 2 ranks with
    a cache folder (the standardised streams and, since the derived arrays are sharded, the
    stage-1 CCA targets, stage-2 codes and predictions written there and mapped by all); then
    the slope per hour between the smallest and the largest size, per set-up and rank."""
    import shutil
    import subprocess

    model_cfg, train_cfg, parts, valid = paper_data(1, with_valid=True)
    per = sum(t.n_frames for t in parts)
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"paper preset, 1 epoch per stage, {per} training and {sum(t.n_frames for t in valid)} validation "
          f"frames per tile; load: {load}")
    setups = (("1 process", 1, 0), ("2 ranks", 2, 0), ("2 ranks, cache folder", 2, 1))
    got: dict[tuple[str, float], list[dict]] = {}
    real: dict[float, float] = {}  # hours asked -> hours of training windows tiled
    for h in hours:
        tiles = math.ceil(3600 * 20 * h / per)
        real[h] = tiles * per / 20 / 3600
        print(f"{tiles} tiles = {real[h]:.2f} h of training windows (and {tiles} validation parts):")
        for name, ranks, shared in setups:
            shutil.rmtree(Path(tempfile.gettempdir()) / "ddcccae-bench-streams", ignore_errors=True)
            run = two_ranks(tiles, 1, ranks, shared, valid=1)
            rows = got[name, h] = run["rank_timing"]["postfilter"]  # the last stage: the run's peak so far
            for r, p in zip(rows, run["peak_private_mb"]):
                r["peak_private_mb"] = p
            print(f"  {name}: per rank " + ", ".join(
                f"rank {r['rank']} peak RSS {r['peak_rss_mb']:.0f} MB, peak private {r['peak_private_mb']:.0f} MB "
                f"(private at the end {r['private_mb']:.0f} MB)" for r in rows)
                  + "; windows/s " + ", ".join(f"{s} {run['timing'][s]['windows_per_second']:.0f}"
                                               for s in train.STAGES), flush=True)
    lo, hi = min(hours), max(hours)
    if hi > lo:
        span = real[hi] - real[lo]
        print(f"growth per hour of training speech ({real[lo]:.2f} h -> {real[hi]:.2f} h), per rank:")
        for name, _, _ in setups:
            a, b = got[name, lo], got[name, hi]
            print(f"  {name}: peak RSS " + " / ".join(f"{(y['peak_rss_mb'] - x['peak_rss_mb']) / span:.0f}"
                                                    for x, y in zip(a, b))
                  + " MB/h, peak private " + " / ".join(f"{(y['peak_private_mb'] - x['peak_private_mb']) / span:.0f}"
                                                       for x, y in zip(a, b))
                  + " MB/h, private at the end " + " / ".join(f"{(y['private_mb'] - x['private_mb']) / span:.0f}"
                                                             for x, y in zip(a, b)) + " MB/h")
    shutil.rmtree(Path(tempfile.gettempdir()) / "ddcccae-bench-streams", ignore_errors=True)
    return 0


#: Projection assumptions (printed with the numbers).
HOURS_60 = 60
NODES, CORES = 8, 16
NET_GBPS = 10.0  # Ethernet between the nodes, Gbit/s (25-100 on newer clusters)
NET_LATENCY_S = 50e-6  # per message of the ring
GPU_FLOPS = 10e12  # one GPU's achieved float32 rate on these MLP GEMMs (an A100's peak is 19.5e12)


def distributed_main(rounds: int = 2) -> int:
    import subprocess

    model_cfg, train_cfg, tiled = paper_data()
    n = sum(t.n_frames for t in tiled)
    load = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"paper preset, batch {train_cfg.batch_size}; {n} training windows per epoch ({len(tiled)} BEAT parts), "
          f"{EPOCHS} epochs per stage, {rounds} interleaved rounds; load: {load}")
    runs: dict[str, list[dict]] = {"1 process x 1 thread": [], "1 process x 2 threads": [], "2 ranks x 1 thread": []}
    extra = {}
    for _ in range(rounds):
        runs["1 process x 1 thread"].append(measure(1, tiled, model_cfg, train_cfg))
        runs["1 process x 2 threads"].append(measure(2, tiled, model_cfg, train_cfg))
        two = two_ranks()
        runs["2 ranks x 1 thread"].append(two["timing"])
        extra = two
    best = {k: {s: max(r[s]["windows_per_second"] for r in v) for s in train.STAGES} for k, v in runs.items()}
    base = best["1 process x 1 thread"]
    print(f"windows/s per stage (best of {rounds}; ratio to 1 process x 1 thread):")
    for k, wps in best.items():
        print(f"  {k:22s} " + "  ".join(f"{s} {wps[s]:7.0f} ({wps[s] / base[s]:.2f}x)" for s in train.STAGES))
    windows = {"dcccae": n, "regression": n, "postfilter": n / train_cfg.postfilter_stride}
    steps = {s: math.ceil(windows[s] / train_cfg.batch_size) for s in train.STAGES}
    two_wps = best["2 ranks x 1 thread"]
    print("all-reduce of the stage's gradients on 2 ranks (gloo, same machine), alone, as a share of the stage's step:")
    for s in train.STAGES:
        step_s = windows[s] / two_wps[s] / steps[s]
        print(f"  {s}: {extra['parameters'][s]} parameters ({4 * extra['parameters'][s] / 1e6:.2f} MB), "
              f"all-reduce {1e3 * extra['allreduce_s'][s]:.2f} ms of a {1e3 * step_s:.0f} ms step "
              f"({100 * extra['allreduce_s'][s] / step_s:.1f}%)")
    ranks = extra["rank_timing"]
    print("per-rank windows/s in the last 2-rank run: " + "; ".join(
        f"{s} " + " / ".join(f"{r['windows_per_second']:.0f}" for r in ranks[s]) for s in train.STAGES))

    # Projection: 8 nodes x 16 cores, one rank per core, 1 thread each; the same global batch (4096).
    frames = HOURS_60 * 3600 * 20
    R = NODES * CORES
    one = best["1 process x 1 thread"]
    total_h = 0.0
    print(f"projection, {HOURS_60} h = {frames} windows per epoch, {PAPER_EPOCHS} epochs per stage, batch "
          f"{train_cfg.batch_size}, {NODES} nodes x {CORES} cores = {R} ranks x 1 thread:")
    for s in train.STAGES:
        w = frames / (train_cfg.postfilter_stride if s == "postfilter" else 1)
        st = math.ceil(w / train_cfg.batch_size)
        compute = w / (R * one[s])  # per epoch, perfect division of each batch over the ranks
        nbytes = 4 * extra["parameters"][s]
        ring = st * (2 * (R - 1) / R * nbytes / (NET_GBPS / 8 * 1e9) + 2 * (R - 1) * NET_LATENCY_S)
        h = PAPER_EPOCHS * (compute + ring) / 3600
        total_h += h
        print(f"  {s}: compute {compute:.1f} s + ring all-reduce {ring:.1f} s per epoch ({st} steps) -> {h:.2f} h")
    alone = {s: max(best[k][s] for k in best) for s in train.STAGES}  # the fastest way on this machine
    one_machine_h = sum(frames / (train_cfg.postfilter_stride if s == "postfilter" else 1) * PAPER_EPOCHS
                        / alone[s] / 3600 for s in train.STAGES)
    print(f"  total {total_h:.1f} h (this 2-core machine, its fastest of the three: {one_machine_h:.0f} h). Assumptions: "
          f"a core of a node as fast as one here; each rank's 32-window share runs at the 4096-window rate "
          f"(optimistic: small GEMMs are less efficient); ring all-reduce at {NET_GBPS:g} Gbit/s and "
          f"{1e6 * NET_LATENCY_S:g} us per message; the corpus's features cached on a shared disk "
          f"(not counted); every stage split, stage-2/3 set-up (once per run) not counted")
    flops = {s: 6 * extra["parameters"][s] for s in train.STAGES}  # forward + backward, per window
    gpu_h = sum(frames / (train_cfg.postfilter_stride if s == "postfilter" else 1) * PAPER_EPOCHS * flops[s]
                / GPU_FLOPS / 3600 for s in train.STAGES)
    cpu_rate = {s: flops[s] * one[s] / 1e9 for s in train.STAGES}
    print(f"projection, one GPU: {gpu_h:.1f} h at {GPU_FLOPS / 1e12:g} TFLOP/s achieved on 6 x parameters FLOPs "
          f"per window (forward + backward of the dense layers; this CPU core achieves "
          + ", ".join(f"{s} {cpu_rate[s]:.1f}" for s in train.STAGES)
          + " GFLOP/s); the CCA's float64 Cholesky and SVD (64 x 32) and the batch gather on the host not counted")
    return 0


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
    if "--rank-worker" in sys.argv:
        i = sys.argv.index("--rank-worker")
        sys.exit(rank_worker(sys.argv[i + 1], *map(int, sys.argv[i + 2:i + 6])))
    if "--memory" in sys.argv:
        at = sys.argv.index("--memory")
        given = sys.argv[at + 1] if len(sys.argv) > at + 1 and not sys.argv[at + 1].startswith("-") else ""
        sys.exit(memory_main(tuple(float(h) for h in given.split(",")) if given else (0.5, 1.0)))
    sys.exit(distributed_main() if "--distributed" in sys.argv else main())
