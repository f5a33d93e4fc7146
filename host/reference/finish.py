"""Float64 reference of --finish-fallback oidn's mix (quieten.finish.mix_own), from the
formula: out = (1 - a) finished + a own, a = 1 - clamp(c / MIN_COUNT, 0, 1) for stage 2b's
effective sample count c, a = 1 where c is not finite; a = 0 or 1 take that value as it is."""
from __future__ import annotations

import numpy as np

from quieten.method import MIN_COUNT


def own_share(confidence) -> np.ndarray:
    c = np.asarray(confidence, np.float64)
    a = np.ones_like(c)
    ok = np.isfinite(c)
    a[ok] = 1.0 - np.clip(c[ok] / MIN_COUNT, 0.0, 1.0)
    return a


def mix_own(finished, own_finished, confidence) -> np.ndarray:
    f, o = np.asarray(finished, np.float64), np.asarray(own_finished, np.float64)
    a = np.broadcast_to(own_share(confidence)[None], f.shape)
    out = np.where(a == 0, f, o)
    mid = (a > 0) & (a < 1)
    out[mid] = (1.0 - a[mid]) * f[mid] + a[mid] * o[mid]
    return out
