"""Piecewise-linear joint-target plans: knots every `spacing` seconds from the plan's start, held flat past
the last knot. Vectorized over a leading batch axis (robots x candidates)."""

from __future__ import annotations

import numpy as np


def interpolate(knots: np.ndarray, spacing: float, t: np.ndarray) -> np.ndarray:
    """Plan value at times `t` seconds after the plan start: (B, M, J) knots, t (T,) or (B, T) -> (B, T, J)."""
    b, m, _ = knots.shape
    x = np.clip(np.broadcast_to(np.asarray(t, dtype=np.float64), (b, np.shape(t)[-1])) / spacing, 0.0, m - 1)
    lo = np.clip(np.floor(x).astype(np.int64), 0, max(m - 2, 0))
    hi = np.minimum(lo + 1, m - 1)
    frac = (x - lo)[..., None]
    rows = np.arange(b)[:, None]
    return knots[rows, lo] * (1.0 - frac) + knots[rows, hi] * frac


def shift(knots: np.ndarray, spacing: float, dt: np.ndarray | float) -> np.ndarray:
    """The same plans re-knotted to start `dt` seconds later (scalar or per row): MJPC's time shift."""
    times = np.arange(knots.shape[1]) * spacing
    return interpolate(knots, spacing, times[None, :] + np.reshape(dt, (-1, 1)))
