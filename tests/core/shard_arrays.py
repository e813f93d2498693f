"""The per-window arrays of the three stages' set-ups, computed sharded on two ranks through
the cache folder, against the same arrays computed in memory by one process.

Run by tests/core/test_distributed.py under torchrun (``--nproc-per-node 2``): every rank
builds the trainer on the real BEAT pair (tiny preset, one thread) with a cache folder, so
the stage-1 CCA targets, the stage-2 codes and the stage-2 predictions are each computed by
the two ranks, half each, into one memory-mapped file (Trainer._per_window). Rank 0 then
builds the one-process trainer without a folder (the same seed, the same initial weights)
and computes them in memory. OUT (an .npz, no pickles): ``sharded_<name>`` and
``memory_<name>`` per array; ``calls_per_rank`` and ``calls_one_process``, the chunks or takes
each rank (and the one process) computed; ``scratch_left``, what is left of the run's scratch
folder after Trainer._clear_scratch(remove=True).

usage: shard_arrays.py OUT CACHE RUN
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import dataclasses  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ddcccae_core.research import dataset, distributed, train  # noqa: E402

DATA = ROOT / "tests" / "fixtures" / "beat_scott"
TINY = ROOT / "presets" / "train" / "tiny.toml"


def trainer(world, out, cache):
    model_cfg, train_cfg = train.load_config(TINY)
    train_cfg = dataclasses.replace(train_cfg, threads=1)
    takes = dataset.load_corpus(DATA, kind=model_cfg.speech_kind)
    parts, valid = dataset.split_validation(takes, train_cfg.validation_seconds)
    return train.Trainer(model_cfg, train_cfg, parts, valid, out, progress=False, log=lambda m: None, world=world,
                         streams_dir=cache)


def arrays(t) -> dict[str, np.ndarray]:
    targets, valid_targets = t._targets()
    got = {f"targets_{k}": v for k, v in targets.items()} | {f"targets_{k}_valid": v for k, v in valid_targets.items()}
    for split, streams in (("train", t.train), ("valid", t.valid)):
        code, g = t._codes(streams, split)
        got |= {f"codes_{split}": code, f"motion_codes_{split}": g,
                f"predictions_{split}": t._predictions(streams, split)}
    return {k: np.array(v.numpy(), copy=True) for k, v in got.items()}


def count_calls(t) -> list[int]:
    """Counts this rank's calls of every array's compute (one per chunk or take it computes)."""
    calls, per_window = [0], t._per_window

    def counted(name, units, width, compute):
        def once(a, b):
            calls[0] += 1
            return compute(a, b)
        return per_window(name, units, width, once)

    t._per_window = counted
    return calls


def main(out: str, cache: str, run: str) -> int:
    # The BEAT pair has fewer training windows than one chunk: smaller chunks (in both runs), so
    # that every array is split over the ranks
    train.TARGET_CHUNK, train.CODE_CHUNK = 96, 64
    world = distributed.start()
    try:
        t = trainer(world, run, cache)
        calls = count_calls(t)
        sharded = arrays(t)
        calls = world.all_rows([calls[0]])[:, 0]
        shared = t.scratch
        t._clear_scratch(remove=True)
        world.barrier()
        if world.main:
            one = trainer(distributed.World(), run, None)
            total = count_calls(one)
            memory = arrays(one)
            left = sorted(p.name for p in shared.rglob("*")) if shared.exists() else []
            np.savez(out, **{f"sharded_{k}": v for k, v in sharded.items()},
                     **{f"memory_{k}": v for k, v in memory.items()},
                     scratch_left=np.array(left + [str(shared.exists())]), calls_per_rank=calls,
                     calls_one_process=np.array(total[0]))
    finally:
        distributed.stop(world)
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main(*sys.argv[1:4]))
