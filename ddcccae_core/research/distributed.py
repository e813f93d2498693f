"""Training on several processes and machines: torch.distributed (gloo on CPU, NCCL on GPU).

``torchrun --nproc-per-node N [--nnodes M --rdzv-backend c10d --rdzv-endpoint HOST:PORT]
-m ddcccae_core train …`` starts N·M copies of the trainer; torchrun's rendezvous gives
each its ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and the store (``MASTER_ADDR``/``PORT``),
and :func:`start` joins them into one process group. Without those variables (a plain
``python -m ddcccae_core train``) the world is one process and nothing here talks to
anyone: the one-process trainer is exactly what it was.

How a step is shared (docs/model.md, "Training on a cluster"):

- Every rank draws the same global batch (``train.batches(n, batch_size, seed, stage,
  epoch)``) and takes its contiguous share (:meth:`World.share`, ``np.array_split`` order).
- Each rank's loss has two terms: its share's MSE weighted by its size, ``(b_r/B)·MSE_r``,
  and the batch statistic ``−λ·C``, C the CCA of the *global* batch. The codes of every
  share are all-gathered (:meth:`World.gather_rows`), this rank's own rows kept live in the
  autograd graph and the others' as data; every rank computes the same C, and its gradient
  reaches each rank's codes only through its own rows. Rank r runs the backward of
  ``N·((b_r/B)·MSE_r − λ·C)``, which is ``N·(b_r/B)·∇MSE_r − N·λ·∂C/∂h_r``; DDP's all-reduce
  *averages* over the N ranks, giving ``Σ_r (b_r/B)·∇MSE_r − λ·Σ_r ∂C/∂h_r``, the gradient
  of the one-process loss ``MSE − λ·C`` of the whole batch. One collective in the forward
  and none added to the backward (the autograd all_gather of torch.distributed.nn would
  all-to-all N copies of the same gradient). The logged loss sums each rank's
  ``(b_r/B)·MSE_r − λ·C/N``: the one-process loss.
- The standardisation (features.Standardiser) and the CCA targets' whitening are fitted
  once on the whole training set, identically on every rank (the same data, the same seed),
  so there is nothing per-batch to share.

Failure handling: the process group has a timeout (``timeout_s``), so a rank that died
leaves the others with an error within that time instead of a hang; :func:`failed` turns
torch's error into one :class:`DistributedError` line. Only rank 0 writes the run's outputs
(checkpoints, logs, plots); with a cache folder every rank also writes its rows of the
per-window arrays into the run's scratch files there (train.Trainer._per_window).
"""

from __future__ import annotations

import datetime as dt
import os
import platform
from dataclasses import dataclass

import numpy as np
import torch

from ..common.errors import GestureError

#: Seconds a collective waits for the other ranks before the process group gives up: a rank
#: that died (or a node that vanished) stops the others within this time, never a hang. It
#: must exceed the longest stretch one rank works alone: rank 0 writing a checkpoint and the
#: loss curves (seconds), a stage's set-up (its share of the windows with a cache folder,
#: every window without: minutes on 60 h); 600 s, torch's own default for gloo's collectives
#: is 30 minutes.
DEFAULT_TIMEOUT_S = 600.0
#: Set by :func:`launch` for its ranks (so that the launcher, not rank 0, reports the result).
_LAUNCHER_ENV = "DDCCCAE_TRAIN_LAUNCHER"
#: Bytes of the version line all ranks compare at start (torch, Python, numpy).
_VERSION_BYTES = 96


class DistributedError(GestureError):
    """A distributed run that cannot go on: mixed versions across nodes, a rank that
    stopped, a rendezvous that did not form, more ranks than a batch has windows."""


@dataclass(frozen=True)
class World:
    """This process's place in the run: ``size`` ranks, this one ``rank`` (0 writes files),
    ``local_rank`` on its node, the ``backend`` (None for one process) and ``device``."""

    size: int = 1
    rank: int = 0
    local_rank: int = 0
    backend: str | None = None
    device: str = "cpu"

    @property
    def main(self) -> bool:
        """The rank that writes checkpoints, logs and plots."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.size > 1

    def counts(self, n: int) -> list[int]:
        """Windows of each rank's share of an ``n``-window batch (``np.array_split`` sizes)."""
        q, r = divmod(int(n), self.size)
        return [q + (1 if i < r else 0) for i in range(self.size)]

    def share(self, rows: torch.Tensor) -> torch.Tensor:
        """This rank's contiguous share of a global batch's rows ``(B,)``; rank 0 first, so the
        shares end to end are the global batch in its own order."""
        if self.size == 1:
            return rows
        counts = self.counts(len(rows))
        start = sum(counts[: self.rank])
        return rows[start: start + counts[self.rank]]

    def gather_rows(self, h: torch.Tensor, n: int) -> torch.Tensor:
        """All ranks' rows of a global ``n``-row batch, ``(b_r, d)`` here -> ``(n, d)`` in the
        global order. This rank's rows stay in the autograd graph (gradients reach them);
        the other ranks' arrive as data. Shares may differ by one row: each is padded to the
        largest for the all_gather and the padding dropped."""
        if self.size == 1:
            return h
        counts = self.counts(n)
        width = max(counts)
        pad = torch.zeros((width - h.shape[0], *h.shape[1:]), dtype=h.dtype, device=h.device)
        sent = torch.cat([h.detach(), pad]) if width > h.shape[0] else h.detach().contiguous()
        parts = [torch.empty_like(sent) for _ in range(self.size)]
        torch.distributed.all_gather(parts, sent)
        parts = [p[:c] for p, c in zip(parts, counts)]
        parts[self.rank] = h
        return torch.cat(parts)

    def all_sum(self, values) -> np.ndarray:
        """Element-wise sum over the ranks of a float64 vector (one all_reduce); as it is for
        one process."""
        v = torch.as_tensor(np.asarray(values, dtype=np.float64))
        if self.size > 1:
            v = v.to(self.device)
            torch.distributed.all_reduce(v)
        return v.cpu().numpy()

    def all_rows(self, values) -> np.ndarray:
        """``(size, k)`` float64: every rank's vector (one all_gather), e.g. per-rank timing."""
        v = torch.as_tensor(np.asarray(values, dtype=np.float64)).reshape(-1)
        if self.size == 1:
            return v.numpy()[None, :]
        v = v.to(self.device)
        parts = [torch.empty_like(v) for _ in range(self.size)]
        torch.distributed.all_gather(parts, v)
        return torch.stack(parts).cpu().numpy()

    def barrier(self) -> None:
        if self.size > 1:
            torch.distributed.barrier()


def launched() -> bool:
    """True when torchrun (or SLURM's srun with the same variables) started this process."""
    return int(os.environ.get("WORLD_SIZE", "1") or 1) > 1


def is_main_rank() -> bool:
    """This process is rank 0 of its run, or alone."""
    return int(os.environ.get("RANK", "0") or 0) == 0


def under_launcher() -> bool:
    """This rank was started by :func:`launch` (``train --nproc-per-node``), not by torchrun."""
    return os.environ.get(_LAUNCHER_ENV) == "1"


def version_line() -> str:
    """What must be the same on every node: torch, Python and numpy versions."""
    return f"torch {torch.__version__} python {platform.python_version()} numpy {np.__version__}"


def start(*, device: str = "cpu", timeout_s: float = DEFAULT_TIMEOUT_S) -> World:
    """Join the process group torchrun prepared (the ``env://`` variables), or the world of one.

    device: "cpu" (gloo, tested) or "cuda" (NCCL, one GPU per local rank; written for but
    not tested on these machines). Checks at once that every rank runs the same versions
    (:func:`version_line`). DistributedError with one line when the group cannot form.
    """
    if device not in ("cpu", "cuda"):
        raise DistributedError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if not launched():
        if device == "cuda" and not torch.cuda.is_available():
            raise DistributedError("device 'cuda': torch sees no GPU (the pinned torch is the CPU build)")
        return World(device=device)
    rank, size = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    _stop_with_parent()
    local = int(os.environ.get("LOCAL_RANK", "0"))
    backend = "gloo"
    if device == "cuda":
        if not torch.cuda.is_available():
            raise DistributedError(f"rank {rank}: device 'cuda' but torch sees no GPU here")
        torch.cuda.set_device(local)
        backend = "nccl"
    try:
        torch.distributed.init_process_group(backend, timeout=dt.timedelta(seconds=float(timeout_s)))
    except Exception as err:  # the store or the peers did not answer within the timeout
        raise DistributedError(f"rank {rank} of {size}: the process group did not form within "
                               f"{timeout_s:.0f} s ({_first_line(err)})") from None
    world = World(size=size, rank=rank, local_rank=local, backend=backend,
                  device="cuda" if device == "cuda" else "cpu")
    check_versions(world)
    return world


def _stop_with_parent() -> None:
    """Linux: this rank gets SIGTERM when its launcher (torchrun's agent) dies, even by SIGKILL;
    otherwise the ranks of a killed launcher would train on, orphaned, and keep writing."""
    import ctypes
    import signal

    parent = os.getppid()
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the launcher died before the call
        os.kill(os.getpid(), signal.SIGTERM)


def check_versions(world: World, line: str | None = None) -> None:
    """Every rank's :func:`version_line` (or ``line``) must be the same: DistributedError listing
    the ranks that differ from rank 0. The text travels as bytes in a tensor (no pickles).
    ``DDCCCAE_VERSION_LINE`` in a rank's environment stands for its versions (how the tests
    play a node with another torch on one machine)."""
    text = (line if line is not None else os.environ.get("DDCCCAE_VERSION_LINE") or version_line()).encode()
    raw = np.zeros(_VERSION_BYTES, np.uint8)
    raw[: min(len(text), _VERSION_BYTES)] = np.frombuffer(text[:_VERSION_BYTES], np.uint8)
    rows = world.all_rows(raw.astype(np.float64)).astype(np.uint8)
    lines = [bytes(r).rstrip(b"\0").decode(errors="replace") for r in rows]
    odd = [i for i, v in enumerate(lines) if v != lines[0]]
    if odd:
        raise DistributedError(f"mixed versions across the ranks: rank 0 runs {lines[0]!r} but "
                               + "; ".join(f"rank {i} {lines[i]!r}" for i in odd[:4])
                               + " (install the same pinned requirements on every node)")


def stop(world: World) -> None:
    """Leave the process group (after the last collective)."""
    if world.distributed and torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def failed(world: World, err: BaseException, timeout_s: float) -> DistributedError:
    """One line for a collective that failed: another rank stopped or the group timed out."""
    return DistributedError(
        f"rank {world.rank} of {world.size}: another rank stopped or stopped answering "
        f"(timeout {timeout_s:.0f} s; {_first_line(err)}); the last checkpoint is intact: "
        f"run the same command again to resume")


def _first_line(err: BaseException) -> str:
    text = " ".join(str(err).split())
    return (text[:200] + "…") if len(text) > 200 else (text or type(err).__name__)


def launch(train_args: list[str], *, nproc_per_node: int, nnodes: int = 1, endpoint: str | None = None,
           run_id: str | None = None, timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
    """Start ``nproc_per_node`` ranks of ``python -m ddcccae_core train TRAIN_ARGS`` on this
    node under torchrun's own elastic agent (what the ``torchrun`` command runs), joined over
    ``nnodes`` nodes by the c10d rendezvous at ``endpoint`` (HOST:PORT of the first node;
    a free local port when there is one node). Returns when every rank finished; one
    DistributedError line when the rendezvous did not form within ``timeout_s`` or a rank
    failed (each rank prints its own error line first; the others are stopped at once on
    this node, and within ``timeout_s`` on the others)."""
    import socket
    import sys
    import uuid

    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.elastic.rendezvous.api import RendezvousError
    from torch.distributed.launcher.api import LaunchConfig, elastic_launch

    if nnodes > 1 and not endpoint:
        raise DistributedError(f"--nnodes {nnodes} needs --rdzv-endpoint HOST:PORT (the first node's address "
                               f"and a free port, the same on every node)")
    if not endpoint:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            endpoint = f"127.0.0.1:{s.getsockname()[1]}"
    config = LaunchConfig(
        min_nodes=nnodes, max_nodes=nnodes, nproc_per_node=nproc_per_node, run_id=run_id or str(uuid.uuid4()),
        rdzv_endpoint=endpoint, rdzv_backend="c10d", max_restarts=0, monitor_interval=0.1,
        rdzv_configs={"join_timeout": int(timeout_s), "read_timeout": int(timeout_s),
                      **({"is_host": True} if nnodes == 1 else {})})
    import logging

    # the agent's own log lines (a failed worker, each rendezvous step) would repeat what the
    # ranks and the one line below say; its errors still reach this function as exceptions
    logging.getLogger("torch.distributed.elastic").setLevel(logging.CRITICAL)
    os.environ[_LAUNCHER_ENV] = "1"  # the ranks inherit this process's environment
    try:
        elastic_launch(config, sys.executable)("-m", "ddcccae_core", "train", *train_args)
    except ChildFailedError as err:
        rank, failure = err.get_first_failure()
        code = failure.exitcode
        how = f"was killed by signal {-code}" if code < 0 else f"exited with status {code}"
        raise DistributedError(f"rank {rank} {how} (its own error, if any, is printed above); the other ranks "
                               f"were stopped; the last checkpoint, if any, is whole (the same command resumes "
                               f"from it)") from None
    except RendezvousError as err:
        raise DistributedError(f"the rendezvous at {endpoint} did not form within {timeout_s:.0f} s "
                               f"({_first_line(err)}; is the first node's run started, with the same "
                               f"--rdzv-endpoint, --rdzv-id and --nnodes on every node?)") from None
