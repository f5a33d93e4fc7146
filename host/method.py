"""The method's constants, one definition each: the stages' host side, their kernels' defines
and the float64 references all read them from here (docs/acceptance.md, ../shared/docs/algorithm.md).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

# Stage 2b (acceptance): the 3-sigma rule of every test, and the box the statistics are taken on.
KAPPA = 3.0
BOX = 3  # box radius: 7 x 7 = 49 pixels, so a t statistic's own noise is small (dof 48)
# --light-match gain (docs/hard_shots.md, scripts/light_match_oracle.py window_all:7:1): each
# temporal sample's per-channel level matched to the centre's over a 15 x 15 box, then every
# test again at tolerance 1 sigma (the oracle: 1.5 sigma let wrong samples in on fast_object)
LEVEL_BOX = 7
MATCH_KAPPA = 1.0

# Stage 2 (gather): a landing reached by a carried step (--hidden-frames) passes the distance
# test at this share of the absolute identifier threshold, without the footprint part (which
# mixed pixels at object edges inflate: a carried chain from one accepted any point nearby).
HIDDEN_ID_SHARE = 0.5

# Stage 3 (blend): the planes of the statistics buffer and the Gaussian's width around the median.
STAT_FIELDS = ("count", "mean", "var", "min", "max")
WIDTH_RULES = ("mad", "std", "mad_std")
DEFAULT_WIDTH = "std"
DEFAULT_SCALE = 2.0
MAD_TO_SIGMA = 1.482602218505602  # 1 / Phi^-1(3/4): MAD of a normal distribution -> its sigma
ACCEPT = 0.5       # a sample with weight >= 1/2 counts as accepted (stats, stage 4's mask)
MIN_COUNT = 3      # fewer accepted samples than this: the var plane holds the spatial noise variance


class Stats(NamedTuple):
    """Per-pixel, per-channel statistics of the temporal samples, each (C, H, W)."""
    count: np.ndarray
    mean: np.ndarray
    var: np.ndarray
    min: np.ndarray
    max: np.ndarray


# Stage 4 (the paper's filter): the C++'s spatial Gaussian.
G_SIGMA = 0.7


def distance_weights(K: int) -> np.ndarray:
    """(K, K) G(i, j) of the C++: 0.7 sqrt(2 pi) exp(-d^2 / (2 0.7^2)), d = |offset| / (sqrt(2) R)."""
    R = (K - 1) // 2
    ky, kx = np.mgrid[-R:R + 1, -R:R + 1].astype(np.float64)
    corner = math.sqrt(R * R + R * R) if R > 0 else 1.0
    d = np.sqrt(kx * kx + ky * ky) / corner
    return G_SIGMA * math.sqrt(2 * math.pi) * np.exp(-(d * d) / (2 * G_SIGMA * G_SIGMA))



def in_search_window(dy: int, dx: int, search: int) -> bool:
    """Stage 4's search window: the taps (dy, dx) within the disc of radius search + 1/2,
    dx^2 + dy^2 <= search^2 + search (69 of the square's 81 at 4; kernels/nlm_filter.cl's
    nlm_in_window is this test)."""
    return dx * dx + dy * dy <= search * search + search
