"""Stage 2 reference: temporal gather with identifier rejection (numpy float64, clarity first).

Also home of the identifier helpers stage 1's reference shares (footprint, distance, threshold).

Conventions (docs/architecture.md): window slot s = k + r for time offset k in -r..r; forward
F_{t+k}(p) leads from frame t+k to t+k+1, backward B_{t+k}(p) from t+k to t+k-1. A position is
inside the image when -0.5 <= x < W - 0.5 (pixel coverage); leaving it ends the chain.

Choices, mirrored exactly by kernels/temporal_gather.cl:
- nearest reads take pixel floor(x + 0.5); bilinear reads take the 4 taps around (x, y)
  (indices clamped to the image, i.e. edge replicate) and ignore taps whose weight is 0, so a
  position on a pixel centre reads exactly that pixel.
- bilinear vector read: every weighted tap's vector must be valid (no renormalising over the
  valid ones: a half-occluded footprint is not trusted).
- identifier threshold thr(p) = ident_threshold + ident_relative * footprint(p) in the units of
  the identifier (scene units for Pref), footprint = local identifier spread at the source pixel.
- bilinear identifier test: exact ids: every weighted tap must carry the source id (an
  interpolated id is meaningless, and 4 taps straddling two ids means the value mixes two
  surfaces); distance: the interpolated identifier must be within thr of the source AND every
  weighted tap within thr + 2 * footprint (a tap may sit ~1.4 px from the sample point, so on its
  own surface it differs by about a footprint or so; more means it is on another surface).
- rejected or unreachable samples are written as 0 with valid 0; the centre is always valid.
- hidden frames (``hidden`` = h > 0, with an identifier only): where the identifier test rejects
  a landing (the point is hidden behind something in that frame) or the vector read at an
  accepted landing is invalid, the chain goes on from that landing with the carried vector, the
  one read at the last accepted landing (the centre's own at k = 1: constant velocity), and the
  next landing is tested as usual. At most h such carried steps in a row; a vector read at an
  accepted landing resets the count. Only the identifier test accepts a sample, so this adds
  only samples whose identifier matches; h = 0 is the plain chain (stops at the first miss).
  Distance mode: a landing reached by a carried step must be within ``hidden_threshold``
  (default quieten.method.HIDDEN_ID_SHARE x ident_threshold: no footprint part) instead of thr,
  and a chain carries nothing from a centre pixel whose footprint part of thr exceeds the
  absolute part (ident_relative x footprint > ident_threshold, float32 as the device forms it):
  such a pixel straddles two surfaces (an anti-aliased edge), its identifier and vector a mix of
  theirs, and a chain carried from it accepts points of neither (thin_fence: 0.4 % of the new
  samples, most of their error).

The float32 steps, taken as the device takes them so that both sides trace the same positions
and take the same taps: a chain carries its offset (ox, oy) from the start pixel (x, y) in
float32, ox += v, where v is the bilinear (or nearest) vector read, float32 weights times float32
vectors summed in tap order; taps are x + floor(ox) with weight ox - floor(ox) (bilinear) or
x + floor(ox + 0.5) (nearest), and the inside test compares ox with the exact bounds
-0.5 - x and W - x - 0.5. No absolute float position is formed, so a band or crop of a frame gives
the whole frame's bits (the kernel's translation invariance). Tap weights are the float32 ones
(so both skip the same w = 0 taps); value and identifier reads are float64 from there.
"""
from __future__ import annotations

import numpy as np

from quieten.method import HIDDEN_ID_SHARE

MODES = ("none", "distance", "exact")


def ident_distance(a: np.ndarray, b: np.ndarray, mode: str) -> np.ndarray:
    """Distance between identifier stacks a, b of shape (CI, ...); NaN where not comparable.

    distance: Euclidean over the first min(CI, 3) channels; exact: 0 where channel 0 is equal
    (and finite), NaN otherwise, so that every `d <= thr` test rejects.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        if mode == "exact":
            ok = np.isfinite(a[0]) & (a[0] == b[0])
            return np.where(ok, 0.0, np.nan)
        n = min(a.shape[0], 3)
        d = np.sqrt(np.sum((a[:n] - b[:n]) ** 2, axis=0))
    return np.where(np.isfinite(d), d, np.nan)


def ident_footprint(ident: np.ndarray) -> np.ndarray:
    """Per-pixel spread of a Pref-like identifier (CI, H, W) -> (H, W).

    Per axis the smaller one-sided neighbour distance (an object edge on one side must not
    inflate it), then the larger of the two axes; missing or NaN neighbours are skipped, none
    left gives 0.
    """
    _, H, W = ident.shape
    fx = np.full((H, W), np.inf)
    fy = np.full((H, W), np.inf)
    if W > 1:
        dx = ident_distance(ident[:, :, 1:], ident[:, :, :-1], "distance")
        fx[:, :-1] = np.fmin(fx[:, :-1], dx)
        fx[:, 1:] = np.fmin(fx[:, 1:], dx)
    if H > 1:
        dy = ident_distance(ident[:, 1:, :], ident[:, :-1, :], "distance")
        fy[:-1, :] = np.fmin(fy[:-1, :], dy)
        fy[1:, :] = np.fmin(fy[1:, :], dy)
    fx[np.isinf(fx)] = 0.0
    fy[np.isinf(fy)] = 0.0
    return np.maximum(fx, fy)


def ident_threshold_map(ident: np.ndarray, mode: str, threshold: float, relative: float):
    """(thr, footprint), both (H, W): the acceptance threshold at every source pixel."""
    _, H, W = ident.shape
    if mode != "distance":
        return np.zeros((H, W)), np.zeros((H, W))
    foot = ident_footprint(ident)
    return threshold + relative * foot, foot


def _inside(x, y, ox, oy, H, W):
    """-0.5 <= x + ox < W - 0.5 (and for y), tested on the float32 offset against exact bounds."""
    f = np.float32
    return ((ox >= f(-0.5) - x.astype(f)) & (ox < (W - x).astype(f) - f(0.5))
            & (oy >= f(-0.5) - y.astype(f)) & (oy < (H - y).astype(f) - f(0.5)))


def _taps(x, y, ox, oy, H, W, bilinear):
    """List of (ix, iy, w) arrays for the reads at pixel (x, y) (ints) + float32 offset (ox, oy).

    w is the kernel's float32 weight (so that both sides skip the same w = 0 taps); w = 0 marks an
    unused tap."""
    f = np.float32
    if not bilinear:
        ix = np.clip(x + np.floor(ox + f(0.5)).astype(np.int64), 0, W - 1)
        iy = np.clip(y + np.floor(oy + f(0.5)).astype(np.int64), 0, H - 1)
        return [(ix, iy, np.ones(ox.shape, f))]
    fx = np.floor(ox)
    fy = np.floor(oy)
    ax = ox - fx  # exact in float32
    ay = oy - fy
    x0 = x + fx.astype(np.int64)
    y0 = y + fy.astype(np.int64)
    out = []
    for dx, wx in ((0, f(1) - ax), (1, ax)):
        for dy, wy in ((0, f(1) - ay), (1, ay)):
            ix = np.clip(x0 + dx, 0, W - 1)
            iy = np.clip(y0 + dy, 0, H - 1)
            out.append((ix, iy, (wx * wy).astype(f)))
    return out


def temporal_gather(values, present, forward, forward_valid, backward, backward_valid, ident,
                    *, bilinear: bool = False, ident_mode: str = "distance",
                    ident_threshold: float = 0.01, ident_relative: float = 0.0,
                    hidden: int = 0, hidden_threshold: float | None = None,
                    return_score: bool = False):
    """Gather each pixel's samples along the motion through the window.

    values (S,C,H,W); present (S,) bool; forward/backward (S,2,H,W) or None (that direction is
    unavailable: its samples are invalid); forward_valid/backward_valid (S,H,W) (None = all
    valid); ident (S,CI,H,W) or None (no rejection). Returns samples (S,C,H,W) float64 and
    valid (S,H,W) uint8, plus score (S,H,W) (identifier distance of each accepted sample,
    0 for exact ids or no identifier) when return_score. hidden: the carried steps a chain may
    take in a row across frames where its point is hidden (module doc; 0 without identifier).
    """
    values = np.asarray(values, np.float64)
    S, C, H, W = values.shape
    r = (S - 1) // 2
    present = np.asarray(present, bool)
    mode = "none" if ident is None else ident_mode
    if mode not in MODES:
        raise ValueError(f"ident_mode must be one of {MODES}, not {ident_mode!r}")
    if int(hidden) < 0:
        raise ValueError(f"hidden must be >= 0, not {hidden!r}")
    hidden = 0 if mode == "none" else int(hidden)  # without an identifier nothing is rejected
    if hidden_threshold is None:
        hidden_threshold = HIDDEN_ID_SHARE * ident_threshold
    samples = np.zeros((S, C, H, W))
    valid = np.zeros((S, H, W), np.uint8)
    score = np.zeros((S, H, W))
    samples[r] = values[r]
    valid[r] = 1

    if mode != "none":
        ident = np.asarray(ident, np.float64)
        src = ident[r]
        thr, foot = ident_threshold_map(src, mode, ident_threshold, ident_relative)
        slack = thr + 2.0 * foot
        if mode == "distance":  # no carrying from a pixel straddling two surfaces (module doc)
            hidden = np.where(np.float32(ident_relative) * foot.astype(np.float32)
                              <= np.float32(ident_threshold), hidden, 0)

    ys, xs = np.mgrid[0:H, 0:W]
    f32 = np.float32
    for step, vec, vmask in ((+1, forward, forward_valid), (-1, backward, backward_valid)):
        if vec is None:
            continue
        vec = np.asarray(vec, f32)
        vmask = np.ones((S, H, W), bool) if vmask is None else np.asarray(vmask).astype(bool)
        # the chain's offset from the start pixel, float32 as the device carries it (module doc)
        ox = np.zeros((H, W), f32)
        oy = np.zeros((H, W), f32)
        chain = np.ones((H, W), bool)   # the chain goes on (its position is traced)
        ok = np.ones((H, W), bool)      # its last landing was accepted (the centre at k = 1)
        cvx = np.zeros((H, W), f32)     # the carried vector: read at the last accepted landing
        cvy = np.zeros((H, W), f32)
        carried = np.full((H, W), hidden)  # carried steps in a row; none before a first read
        for k in range(1, r + 1):
            jf = r + step * (k - 1)  # frame we move from
            jt = r + step * k        # frame we land in
            if not (present[jf] and present[jt]):
                break  # end of the shot: this and every further sample are missing
            # the vector at an accepted landing, in the frame we move from (offset 0 elsewhere,
            # as the device reads): float32 products summed in tap order, as the device does
            rx = np.where(ok, ox, f32(0))
            ry = np.where(ok, oy, f32(0))
            vx = np.zeros((H, W), f32)
            vy = np.zeros((H, W), f32)
            read = ok.copy()
            with np.errstate(invalid="ignore", over="ignore"):  # 0 * Inf in unused taps is masked
                for ix, iy, w in _taps(xs, ys, rx, ry, H, W, bilinear):
                    used = w > 0
                    read &= ~used | vmask[jf, iy, ix]
                    vx = vx + np.where(used, w * vec[jf, 0, iy, ix], f32(0))
                    vy = vy + np.where(used, w * vec[jf, 1, iy, ix], f32(0))
            with np.errstate(invalid="ignore", over="ignore"):
                read &= np.isfinite(vx) & np.isfinite(vy)
                cvx = np.where(read, vx, cvx)
                cvy = np.where(read, vy, cvy)
                chain &= read | (carried < hidden)  # a miss: carry the vector, if allowed
                carried = np.where(read, 0, carried + 1)
                ox = np.where(chain, ox + cvx, f32(0))
                oy = np.where(chain, oy + cvy, f32(0))
                chain &= _inside(xs, ys, ox, oy, H, W)
            ox = np.where(chain, ox, f32(0))
            oy = np.where(chain, oy, f32(0))
            alive = chain.copy()
            taps = [(ix, iy, w.astype(np.float64)) for ix, iy, w in _taps(xs, ys, ox, oy, H, W, bilinear)]
            d = np.zeros((H, W))
            if mode == "exact":
                for ix, iy, w in taps:
                    dt = ident_distance(ident[jt][:, iy, ix], src, "exact")
                    with np.errstate(invalid="ignore"):
                        alive &= (w == 0) | (dt <= 0.0)
            elif mode == "distance":
                interp = np.zeros_like(src)
                for ix, iy, w in taps:
                    used = w > 0
                    tap = ident[jt][:, iy, ix]
                    interp += np.where(used, w * tap, 0.0)
                    if bilinear:
                        dt = ident_distance(tap, src, "distance")
                        with np.errstate(invalid="ignore"):
                            alive &= ~used | (dt <= slack)
                d = ident_distance(interp, src, "distance")
                with np.errstate(invalid="ignore"):
                    alive &= d <= np.where(carried > 0, hidden_threshold, thr)
            v = np.zeros((C, H, W))
            with np.errstate(invalid="ignore", over="ignore"):
                for ix, iy, w in taps:
                    used = w > 0
                    v += np.where(used, w * values[jt][:, iy, ix], 0.0)
            samples[jt] = np.where(alive, v, 0.0)
            valid[jt] = alive
            score[jt] = np.where(alive, d, 0.0)
            ok = alive
            chain &= ok | (carried < hidden)  # rejected and not to be carried past: ends now
    if return_score:
        return samples, valid, score
    return samples, valid
