"""One stage-1 step of the tiny preset on two ranks, against the same step in one process.

Run by tests/core/test_distributed.py under torchrun (``--nproc-per-node 2``): every rank
builds the trainer on the real BEAT pair, takes its share of the first global batch of
epoch 0, and runs the trainer's own stage-1 step (DDP over gloo, the CCA on the gathered
codes). Rank 0 then builds the one-process trainer (the same seed, the same initial
weights) and computes, on the whole batch:

- the loss terms and the gradient of every parameter;
- ``shadow``: for each gradient component the sum of the absolute values of its per-window
  terms (window b's share of the MSE, and the CCA's gradient through window b's code,
  ∂C/∂h_b held fixed), what the rounding bound of a re-ordered sum is proportional to.

and writes everything to OUT (an .npz, no pickles): ``two_<name>``, ``one_<name>``,
``shadow_<name>`` per parameter, and the loss terms ``two_terms`` / ``one_terms``, the
−λ·CCA term of every rank ``two_cca_per_rank``, the batch size ``batch``.
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from ddcccae_core.research import dataset, distributed, train  # noqa: E402
from ddcccae_core.research.model import cca_correlation  # noqa: E402

DATA = ROOT / "tests" / "fixtures" / "beat_scott"
TINY = ROOT / "presets" / "train" / "tiny.toml"


def trainer(world, out):
    model_cfg, train_cfg = train.load_config(TINY)
    takes = dataset.load_corpus(DATA, kind=model_cfg.speech_kind)
    parts, valid = dataset.split_validation(takes, train_cfg.validation_seconds)
    return train.Trainer(model_cfg, train_cfg, parts, valid, out, progress=False, log=lambda m: None, world=world)


def step(t, world):
    """The trainer's stage-1 step on epoch 0's first batch: (terms, {param: grad}, CCA, rows)."""
    from torch.nn.parallel import DistributedDataParallel

    modules, n, loss_fn, _ = t._setup_dcccae()
    module = train._StageLoss(modules, loss_fn)
    run = DistributedDataParallel(module) if world.distributed else module
    rows = train.batches(n, t.cfg.batch_size, t.cfg.seed, 0, 0)[0]
    terms = run(rows)
    (terms.sum() * world.size).backward()
    grads = {k: p.grad.detach().clone() for k, p in module.named_parameters()}
    return terms.detach(), grads, rows, module


def shadow(t, module, rows):
    """Σ_b |per-window term| of each gradient component (one backward per window)."""
    m, c = t.model, t.model_cfg
    tr = t.train
    # the CCA targets exactly as the trainer's set-up made them (same seeds)
    n = len(tr.windows)
    sy = train.whitening_projection(tr.motion_windows, n, c.speech_ae.cca_target_dim, t.cfg.seed, t.cfg.max_pca_rows)
    sx = train.whitening_projection(tr.speech_windows, n, c.motion_ae.cca_target_dim, t.cfg.seed + 1, t.cfg.max_pca_rows)
    ty = (tr.motion_windows(rows) - sy[0]) @ sy[1]
    tx = (tr.speech_windows(rows) - sx[0]) @ sx[1]
    x, y = tr.speech_windows(rows), tr.motion_windows(rows)
    h = m.speech_ae.encoder(x).detach().requires_grad_(True)
    g = m.motion_ae.encoder(y).detach().requires_grad_(True)
    cca = c.speech_ae.cca_weight * cca_correlation(h, ty, c.speech_ae.cca_ridge) \
        + c.motion_ae.cca_weight * cca_correlation(g, tx, c.motion_ae.cca_ridge)
    dh, dg = torch.autograd.grad(cca, [h, g])
    total = {k: torch.zeros_like(p) for k, p in module.named_parameters()}
    B = len(rows)
    for b in range(B):
        module.zero_grad(set_to_none=True)
        xb, yb = x[b:b + 1], y[b:b + 1]
        hb, gb = m.speech_ae.encoder(xb), m.motion_ae.encoder(yb)
        term = (m.speech_ae.decoder.mse(hb, xb) + m.motion_ae.decoder.mse(gb, yb)) / B \
            - (hb * dh[b:b + 1]).sum() - (gb * dg[b:b + 1]).sum()
        term.backward()
        for k, p in module.named_parameters():
            total[k] += p.grad.abs()
    return total


def main(out: str) -> int:
    torch.set_num_threads(1)
    world = distributed.start()
    try:
        t2 = trainer(world, Path(out).parent)
        terms2, grads2, rows, _ = step(t2, world)
        # the global batch's loss terms: the shares' weighted MSEs summed, the CCA (the same on every rank)
        mse2 = world.all_sum([float(terms2[0])])[0]
        cca_same = world.all_rows([float(terms2[1])])[:, 0]
        if world.main:
            t1 = trainer(distributed.World(), Path(out).parent)
            terms1, grads1, rows1, module1 = step(t1, distributed.World())
            assert torch.equal(rows, rows1)
            arrays = {"two_terms": np.array([mse2, float(terms2[1])]), "one_terms": terms1.numpy().astype(np.float64),
                      "two_cca_per_rank": cca_same, "batch": np.int64(len(rows))}
            for k in grads1:
                arrays[f"two_{k}"], arrays[f"one_{k}"] = grads2[k].numpy(), grads1[k].numpy()
            for k, v in shadow(t1, module1, rows).items():
                arrays[f"shadow_{k}"] = v.numpy()
            np.savez(out, **arrays)
        world.barrier()
    finally:
        distributed.stop(world)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
