"""Rejection sampling of dense balls on a cell grid: K distinct uniform points of a ball
without enumerating it (the sampler uses it where a ball surely holds many more than K)."""

from __future__ import annotations

import numpy as np

# Cells per patch radius of the rejection-sampling grids (cell edge h = r / 3).
_CELLS_PER_RADIUS = 3
# A ball goes to the rejection sampler when it provably holds >= this many times K points.
_REJECTION_MIN_RATIO = 2.0
# A row goes to the grid when its candidate budget is at most this many times K.
_REJECTION_MAX_BUDGET = 16


class CellGrid:
    """The cloud's points bucketed in cubic cells of edge ``h = r / 3`` (one patch scale).

    Draws uniform random ball points by rejection: uniform over the points of the cells
    that meet the ball, kept when within r. Used for balls that provably hold many more
    points than K, where enumerating the whole ball (``query_ball_point``) dominates.
    """

    def __init__(self, points: np.ndarray, radius: float):
        self.radius = float(radius)
        self.h = self.radius / _CELLS_PER_RADIUS
        pad = _CELLS_PER_RADIUS + 1  # neighbour cells of any point stay inside the grid
        self.origin = points.min(axis=0) - pad * self.h
        cells = np.floor((points - self.origin) / self.h).astype(np.int64)
        self.dims = cells.max(axis=0) + pad + 1
        keys = self._keys(cells)
        self.order = np.argsort(keys, kind="stable")
        self.keys, self.starts, self.counts = np.unique(keys[self.order], return_index=True,
                                                        return_counts=True)
        span = np.arange(-_CELLS_PER_RADIUS, _CELLS_PER_RADIUS + 1)
        self.offsets = np.stack(np.meshgrid(span, span, span, indexing="ij"), -1).reshape(-1, 3)

    def _keys(self, cells: np.ndarray) -> np.ndarray:
        return (cells[..., 0] * self.dims[1] + cells[..., 1]) * self.dims[2] + cells[..., 2]

    def draw_distinct(self, points: np.ndarray, centres: np.ndarray, k: int,
                      rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """K distinct uniform ball points, for the balls that surely hold >= 2K points.

        The accepted candidates of a row are i.i.d. uniform over its ball; the first K
        distinct of them (in draw order) are a uniform random K-subset in random order.
        A row whose budget of candidates yields fewer than K distinct points is left to
        the caller (its exact sampler), which keeps every row's law exact.

        Args:
          points: (N, 3) float64 cloud (the one the grid was built from).
          centres: (R, 3) float64 ball centres.
          k: K.
          rng: the generator.
        Returns:
          rows (R',) int64 indices of the rows served and (R', K) int64 point indices.
        """
        r2 = self.radius * self.radius
        cells = np.floor((centres - self.origin) / self.h).astype(np.int64)
        cells = cells[:, None, :] + self.offsets  # (R, C, 3)
        lo = self.origin + cells * self.h
        rel_lo, rel_hi = lo - centres[:, None, :], lo + self.h - centres[:, None, :]
        near2 = np.square(np.maximum(np.maximum(rel_lo, -rel_hi), 0.0)).sum(-1)
        far2 = np.square(np.maximum(-rel_lo, rel_hi)).sum(-1)
        keys = self._keys(cells)
        pos = np.minimum(np.searchsorted(self.keys, keys), self.keys.size - 1)
        meets = (self.keys[pos] == keys) & (near2 <= r2 * (1 + 1e-9) + 1e-9 * self.h ** 2)
        cnt = np.where(meets, self.counts[pos], 0)
        upper = cnt.sum(axis=1)  # points in the cells that meet the ball >= n
        lower = np.where(far2 <= r2 * (1 - 1e-9), cnt, 0).sum(axis=1)  # cells inside <= n
        # Accepted draws for K distinct of n are n ln(n / (n - K)) on average, with an
        # acceptance rate of n / upper. Round 0 budgets for n = (lower + upper) / 2, round
        # 1 (the rows round 0 left) for the sure n = lower; each adds a ~4-sigma margin.
        # A round is a fresh stream and its rows' outcome is kept only when it has K
        # distinct points, so each row's law stays exact; rows with too few sure points,
        # too costly a budget, or no luck in either round go the exact way.
        lower = lower.astype(np.float64)
        sure = lower >= _REJECTION_MIN_RATIO * k
        served_rows, served_picks = [], []
        left = np.flatnonzero(sure)
        for n_est in ((lower + upper) / 2, lower):
            n_est = np.maximum(n_est[left], 2.0 * k)
            need = n_est * np.log(n_est / (n_est - k))
            cost = (need + 4 * np.sqrt(need) + 16) * upper[left] / n_est
            rows = left[cost <= _REJECTION_MAX_BUDGET * k]
            if rows.size == 0:
                break
            budget = int(np.ceil(cost[cost <= _REJECTION_MAX_BUDGET * k].max()))
            ok, picks = self._draw(points, centres[rows], cnt[rows], pos[rows], budget, k,
                                   rng)
            served_rows.append(rows[ok])
            served_picks.append(picks)
            left = rows[~ok]
        if not served_rows:
            return np.zeros(0, dtype=np.int64), np.zeros((0, k), dtype=np.int64)
        return np.concatenate(served_rows), np.concatenate(served_picks)

    def _draw(self, points: np.ndarray, centres: np.ndarray, cnt: np.ndarray,
              pos: np.ndarray, budget: int, k: int,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """One round: ``budget`` candidates per row; the first K distinct ball points.

        Returns (R,) bool rows that got K distinct points and their (R_ok, K) indices.
        """
        r2 = self.radius * self.radius
        upper = cnt.sum(axis=1)
        base = np.cumsum(upper) - upper  # row offsets in the concatenated candidate lists
        gcum = (np.cumsum(cnt, axis=1) + base[:, None]).ravel()
        u = np.floor(rng.random((upper.size, budget)) * upper[:, None]).astype(np.int64)
        np.minimum(u, upper[:, None] - 1, out=u)
        u += base[:, None]
        j = np.searchsorted(gcum, u, side="right")  # the (row, cell) slot of each draw
        cell_first = self.starts[pos.ravel()]
        cand = self.order[cell_first[j] + u - (gcum[j] - cnt.ravel()[j])]
        d2 = np.square(points[cand] - centres[:, None, :]).sum(-1)
        cand[d2 > r2] = -1
        # Keep the first occurrence of each accepted point: a stable sort per row puts
        # equal values in draw order.
        srt = np.argsort(cand, axis=1, kind="stable")
        vals = np.take_along_axis(cand, srt, axis=1)
        first = np.ones_like(vals, dtype=bool)
        first[:, 1:] = vals[:, 1:] != vals[:, :-1]
        first &= vals >= 0
        keep = np.zeros_like(first)
        np.put_along_axis(keep, srt, first, axis=1)
        rank = np.cumsum(keep, axis=1)
        ok = rank[:, -1] >= k
        keep &= rank <= k
        return ok, cand[ok][keep[ok]].reshape(-1, k)
