"""The search: a beam over pruned library candidates, one decision every ``hop`` frames, that
minimises match, transition, cut, reuse and activity costs (``docs/matching.md``).

Frames are 20 fps library and query frames; the result is a list of (start, length) runs.
"""

from __future__ import annotations

import numpy as np

from .activity import _Activity
from .blend import _valid_starts
from .options import _BLOCK, CUT_TARGETS, FPS, MatchOptions
from .query import _Library


class _Search:
    """Beam search over pruned candidates, one block of decisions at a time (see module doc)."""

    def __init__(self, lib: _Library, query_win: np.ndarray, lib_win: np.ndarray, lib_frames: np.ndarray,
                 n_frames: int, opts: MatchOptions, activity: _Activity | None = None):
        self.lib, self.opts = lib, opts
        self.activity = activity
        self.q, self.L = query_win, lib_win
        self.F = np.ascontiguousarray(lib_frames / np.sqrt(lib_frames.shape[1]), dtype=np.float32)
        self.F_sq = np.einsum("nd,nd->n", self.F, self.F)
        self._shifted = (np.arange(lib.n) + (opts.hop - 1)).astype(np.int32)      # for the reuse test
        self._arange = np.arange(opts.candidates + opts.beam)
        self._mark = np.zeros(lib.n, bool)
        self.T = n_frames
        self.hop = opts.hop
        self.S = -(-n_frames // opts.hop)                       # decisions
        self.play = min(opts.hop, n_frames)
        self.valid = _valid_starts(lib, self.play)
        n = lib.n
        nxt = np.arange(n) + self.hop
        inside = nxt < n
        self.cont_ok = np.zeros(n, bool)
        self.cont_ok[inside] = self.valid[nxt[inside]] & (lib.clip[nxt[inside]] == lib.clip[np.arange(n)[inside]])
        # the frame a cut leaves from: the one that would have been played next (held at the clip's end)
        self.leave = np.minimum(np.arange(n) + self.hop, lib.end - 1)
        self.F_leave, self.F_sq_leave = self.F[self.leave], self.F_sq[self.leave]   # per state, gathered once
        self.L_sq = np.einsum("nd,nd->n", self.L, self.L)
        # cut targets: every valid start, or every few for a large library (frames 0.05 s apart
        # are near duplicates); continuations are always exact
        cols = np.nonzero(self.valid)[0]
        self.cols = cols[::max(1, -(-len(cols) // CUT_TARGETS))]
        self.L_cols = np.ascontiguousarray(self.L[self.cols])
        self.L_cols_sq = self.L_sq[self.cols]
        self.k = int(min(opts.candidates, len(self.cols)))
        self.k2 = int(min(2 * self.k, len(self.cols)))
        self.memory = max(1, int(round(opts.reuse_seconds * FPS / self.hop)))
        self.cut = opts.cut_cost
        self.next_step = 0
        self.frames = np.empty((self.S, 0), np.int64)
        self._frames: list[np.ndarray] = []
        self._back: list[np.ndarray] = []
        self.cost = np.zeros(0)
        self.hist = np.zeros((0, self.memory), np.int32)
        self.state = np.zeros(0, np.int64)

    @property
    def done(self) -> bool:
        return self.next_step >= self.S

    def _candidates(self, s0: int, s1: int):
        """Top-K library windows by (jittered) match cost for decisions [s0, s1): indices, costs."""
        q = self.q[s0:s1]
        d = q @ self.L_cols.T                                    # (block, cut targets), in place from here
        d *= -2.0
        d += self.L_cols_sq[None, :]                             # |q|^2 is added to the chosen few only
        if self.activity is not None:
            d += self.activity.cost(s0, s1, np.broadcast_to(self.cols, (s1 - s0, len(self.cols))))
        if self.k2 < d.shape[1]:
            idx = np.argpartition(d, self.k2 - 1, axis=1)[:, :self.k2]
        else:
            idx = np.broadcast_to(np.arange(d.shape[1]), d.shape).copy()
        idx.sort(axis=1)
        cost = np.take_along_axis(d, idx, axis=1) + np.einsum("sd,sd->s", q, q)[:, None]
        idx = self.cols[idx]
        block = s0 // _BLOCK
        rng = np.random.default_rng([int(self.opts.seed), block])
        cost = cost + self.opts.jitter * rng.standard_normal(cost.shape)
        keep = np.argsort(cost, axis=1, kind="stable")[:, :self.k]
        return np.take_along_axis(idx, keep, axis=1), np.maximum(np.take_along_axis(cost, keep, axis=1), 0.0)

    def run_block(self) -> None:
        """Decisions [next_step, next_step + _BLOCK)."""
        s0 = self.next_step
        s1 = min(self.S, s0 + _BLOCK)
        cand_idx, cand_cost = self._candidates(s0, s1)
        o = self.opts
        for s in range(s0, s1):
            idx, mc = cand_idx[s - s0], cand_cost[s - s0]
            if s == 0:
                order = np.argsort(mc, kind="stable")[:o.beam]
                self.state = idx[order]
                self.cost = mc[order].astype(np.float64)
                self.hist = np.full((len(self.state), self.memory), -10**9, np.int32)
                self.hist[:, 0] = self.state
                self._frames.append(self.state.copy())
                self._back.append(np.zeros(len(self.state), np.int64))
                continue
            # continuations of the kept states join the candidates with their exact match cost
            # (a top-K entry equal to a continuation is dropped: the states stay distinct)
            st = self.state
            ok = self.cont_ok[st]
            cont = st[ok] + self.hop
            mark = self._mark
            mark[cont] = True
            keep = ~mark[idx]
            mark[cont] = False
            qs = self.q[s]
            cd = np.maximum(self.L_sq[cont] - 2.0 * (self.L[cont] @ qs) + qs @ qs, 0.0)
            if self.activity is not None:
                cd = cd + self.activity.cost(s, s + 1, cont, continuing=True)
            idx = np.concatenate([idx[keep], cont])
            mc = np.concatenate([mc[keep], cd])
            first_cont = len(idx) - len(cont)
            # transition cost: the frame a cut leaves vs the frame it enters (pose + velocity)
            tr = self.F_sq_leave[st][:, None] + self.F_sq[idx][None, :] - 2.0 * (self.F_leave[st] @ self.F[idx].T)
            np.maximum(tr, 0.0, out=tr)
            tr *= o.transition_weight
            tr += self.cut
            rows = np.nonzero(ok)[0]
            cols = first_cont + np.arange(len(cont))
            tr[rows, cols] = 0.0                                  # continuing a clip costs nothing
            tr += self.cost[:, None]                              # (B, C) path cost so far + this step
            best = np.argmin(tr, axis=0)                          # best predecessor per candidate
            new_cost = tr[best, self._arange[:len(idx)]] + mc
            if o.reuse_cost > 0:
                # reuse along the chosen predecessor's path: |c - h| < hop for a recent start h,
                # as one unsigned comparison, (c + hop - 1 - h) as uint32 < 2·hop - 1
                d = (self._shifted[idx][:, None] - self.hist[best]).view(np.uint32)
                near = np.logical_or.reduce(d < 2 * self.hop - 1, axis=1)
                near[cols[best[cols] == rows]] = False            # a continuation replays nothing
                new_cost += o.reuse_cost * near
            order = np.argsort(new_cost, kind="stable")[:o.beam]
            self.state = idx[order]
            self.cost = new_cost[order]
            self.hist = self.hist[best[order]]                    # a ring buffer of recent starts
            self.hist[:, s % self.memory] = self.state
            self._frames.append(self.state)
            self._back.append(best[order])
        self.next_step = s1

    def path(self) -> np.ndarray:
        """The best path's library start frame per decision ``(S,)``."""
        b = int(np.argmin(self.cost))
        out = np.empty(self.S, np.int64)
        for s in range(self.S - 1, -1, -1):
            out[s] = self._frames[s][b]
            b = int(self._back[s][b])
        return out
