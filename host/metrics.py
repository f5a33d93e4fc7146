"""Image and sequence quality metrics against a reference.

All images are planar float arrays ``(C, H, W)`` (see docs/architecture.md); sequences are
``(T, C, H, W)`` or lists of such images. Every figure is computed in float64.

Definitions (matched to ``shared/data/cycles/README.md`` so that figures are comparable with
each shot's ``baselines.json``):

- ``relmse(x, r)``: mean over pixels of ``(x - r)^2 / (r^2 + 0.01)``, per channel, then the mean
  of the channels.
- ``relmse_unbiased(x, a, b)``: the two-group estimate ``mean((x - a)(x - b) / (r^2 + 0.01))``
  with ``r = (a + b) / 2``, where ``a`` and ``b`` are references from disjoint sets of
  independent renders. Its expectation is the relMSE against the noise-free image (up to the
  normaliser using the noisy ``r``), because the reference noise of ``a`` and of ``b`` is
  independent of ``x`` and of each other. It differs from ``relmse(x, r)`` by exactly
  ``mean(((a - b) / 2)^2 / (r^2 + 0.01))``, the reference's own error.
- ``psnr`` / ``ssim``: on the tonemapped image ``tonemap(x) = clip(exposure * x, 0, 1) ** (1/2.2)``
  (linear HDR -> a gamma-2.2, sRGB-like display value in [0, 1], float, not quantised to 8 bits).
  PSNR uses peak 1; SSIM is Wang et al. 2004 (Gaussian window sigma 1.5 truncated at radius 5,
  K1 = 0.01, K2 = 0.03, L = 1, population covariances), per channel, mean of the SSIM map.
- ``flip``: HDR-FLIP of NVIDIA's ``flip-evaluator`` package on linear RGB (negatives clamped to
  0, as HDR-FLIP requires non-negative input), default 67 pixels per degree.
- ``flicker``: the relMSE of the result's frame-to-frame change against the reference's change.
  Frame t-1 is warped to t along the true backward motion ``B_t`` (``out(p) = img_{t-1}(p +
  B_t(p))``), the changes ``d = img_t - warp(img_{t-1})`` are compared over pixels valid in both
  frames, and the normaliser uses both frames' reference brightness:
  ``(d_x - d_r)^2 / ((r_t^2 + warp(r_{t-1})^2) / 2 + 0.01)``. With two reference groups the
  numerator becomes ``(d_x - d_a)(d_x - d_b)``. Warping is bilinear; each pair's figure is the
  per-channel mean over its valid pixels, then the channel mean; the sequence's figure is the
  mean over pairs. With these choices, the Cycles shots' 16 spp input over frames 3..12 (pairs
  3->4 .. 11->12) reproduces ``baselines.json`` ``flicker_unbiased`` to float64 rounding (1e-14 relative), and
  ``relmse``/``relmse_unbiased`` (mean over frames 3..12) exactly.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from quieten.errors import BadInputError

EPS = 0.01  # the relMSE normaliser's offset, as in the Cycles baselines
GAMMA = 2.2
SSIM_SIGMA = 1.5
SSIM_RADIUS = 5  # 11-tap window, Wang et al.'s choice
SSIM_K1 = 0.01
SSIM_K2 = 0.03


# ----------------------------------------------------------------------------- helpers
def _as_image(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 2:  # a single-channel image given without its channel axis
        a = a[None]
    if a.ndim != 3:
        raise BadInputError(f"{name} must be a planar (C, H, W) image, got shape {a.shape}")
    return a


def _same_shape(name_a: str, a: np.ndarray, name_b: str, b: np.ndarray) -> None:
    if a.shape != b.shape:
        raise BadInputError(f"{name_a} {a.shape} and {name_b} {b.shape} differ in shape")


def _as_mask(mask, shape_hw, name: str = "mask") -> np.ndarray | None:
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != tuple(shape_hw):
        raise BadInputError(f"{name} must be (H, W) = {tuple(shape_hw)}, got {m.shape}")
    return m > 0


def _masked_channel_mean(err: np.ndarray, mask: np.ndarray | None) -> float:
    """Mean per channel over the (valid) pixels, then the mean of the channels."""
    if mask is None:
        return float(err.reshape(err.shape[0], -1).mean(axis=1).mean())
    n = int(mask.sum())
    if n == 0:
        return float("nan")
    return float(err[:, mask].mean(axis=1).mean())


# ----------------------------------------------------------------------------- relMSE
def relmse(x, ref, mask=None, eps: float = EPS) -> float:
    """relMSE of ``x`` against ``ref``: mean of ``(x - r)^2 / (r^2 + eps)`` per channel, averaged.

    ``mask`` (H, W), optional: only pixels where it is non-zero count. NaN when none do.
    """
    x, r = _as_image(x, "x"), _as_image(ref, "ref")
    _same_shape("x", x, "ref", r)
    m = _as_mask(mask, x.shape[1:])
    return _masked_channel_mean((x - r) ** 2 / (r * r + eps), m)


def relmse_unbiased(x, ref_a, ref_b, mask=None, eps: float = EPS) -> float:
    """Two-group relMSE ``mean((x - a)(x - b) / (r^2 + eps))``, ``r = (a + b) / 2``.

    ``ref_a`` and ``ref_b`` are means of disjoint groups of independent reference renders (the
    same number of samples in each, so that ``r`` is the mean of all of them). Unlike
    ``relmse(x, r)`` it is not inflated by the reference's own noise; a single frame's value can
    be slightly negative when ``x`` is very close to the truth.
    """
    x, a, b = _as_image(x, "x"), _as_image(ref_a, "ref_a"), _as_image(ref_b, "ref_b")
    _same_shape("x", x, "ref_a", a)
    _same_shape("x", x, "ref_b", b)
    r = 0.5 * (a + b)
    m = _as_mask(mask, x.shape[1:])
    return _masked_channel_mean((x - a) * (x - b) / (r * r + eps), m)


# ----------------------------------------------------------------------------- PSNR, SSIM
def tonemap(x, exposure: float = 1.0) -> np.ndarray:
    """Linear HDR -> display value in [0, 1]: ``clip(exposure * x, 0, 1) ** (1 / 2.2)``."""
    return np.clip(np.asarray(x, dtype=np.float64) * exposure, 0.0, 1.0) ** (1.0 / GAMMA)


def psnr(x, ref, exposure: float = 1.0) -> float:
    """PSNR in dB of the tonemapped images (peak 1, MSE over all channels); inf when equal."""
    x, r = _as_image(x, "x"), _as_image(ref, "ref")
    _same_shape("x", x, "ref", r)
    mse = float(np.mean((tonemap(x, exposure) - tonemap(r, exposure)) ** 2))
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)


def _gaussian_taps(sigma: float, radius: int) -> np.ndarray:
    t = np.arange(-radius, radius + 1, dtype=np.float64)
    w = np.exp(-0.5 * (t / sigma) ** 2)
    return w / w.sum()


def _blur(img: np.ndarray, taps: np.ndarray) -> np.ndarray:
    """Separable filter of the last two axes, mirrored edges (edge pixel repeated)."""
    rad = len(taps) // 2
    pad = [(0, 0)] * (img.ndim - 2) + [(rad, rad), (rad, rad)]
    p = np.pad(img, pad, mode="symmetric")
    h, w = img.shape[-2:]
    rows = sum(taps[k] * p[..., k:k + h, :] for k in range(len(taps)))
    return sum(taps[k] * rows[..., :, k:k + w] for k in range(len(taps)))


def ssim(x, ref, exposure: float = 1.0) -> float:
    """Mean SSIM (Wang et al. 2004) of the tonemapped images, per channel then averaged.

    Gaussian window sigma 1.5 (11 taps), K1 = 0.01, K2 = 0.03, dynamic range 1, population
    (not sample) covariances, mirrored borders, every pixel of the map averaged.
    """
    x, r = _as_image(x, "x"), _as_image(ref, "ref")
    _same_shape("x", x, "ref", r)
    if min(x.shape[1:]) <= SSIM_RADIUS:
        raise BadInputError(f"SSIM needs images larger than {SSIM_RADIUS} pixels a side, got "
                            f"{x.shape[1:]}")
    a, b = tonemap(x, exposure), tonemap(r, exposure)
    taps = _gaussian_taps(SSIM_SIGMA, SSIM_RADIUS)
    mu_a, mu_b = _blur(a, taps), _blur(b, taps)
    var_a = _blur(a * a, taps) - mu_a * mu_a
    var_b = _blur(b * b, taps) - mu_b * mu_b
    cov = _blur(a * b, taps) - mu_a * mu_b
    c1, c2 = SSIM_K1 ** 2, SSIM_K2 ** 2
    smap = ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / \
        ((mu_a ** 2 + mu_b ** 2 + c1) * (var_a + var_b + c2))
    return float(smap.reshape(smap.shape[0], -1).mean(axis=1).mean())


# ----------------------------------------------------------------------------- FLIP
def _flip_module():
    try:
        import flip_evaluator
    except ImportError as exc:
        raise BadInputError("the FLIP metric needs NVIDIA's flip-evaluator package: "
                            "pip install quieten[bench] (or pip install flip-evaluator)") from exc
    return flip_evaluator


def flip(x, ref, ppd: float = 67.0) -> float:
    """Mean HDR-FLIP error of ``x`` against ``ref`` (linear RGB, 3 channels), 0 when equal.

    Uses NVIDIA's ``flip-evaluator``; negatives are clamped to 0 first because HDR-FLIP takes
    non-negative linear values. ``ppd``: pixels per degree of visual angle (FLIP's default 67).
    """
    x, r = _as_image(x, "x"), _as_image(ref, "ref")
    _same_shape("x", x, "ref", r)
    if x.shape[0] != 3:
        raise BadInputError(f"FLIP needs 3-channel RGB images, got {x.shape[0]} channels")
    fe = _flip_module()
    # flip-evaluator takes HWC float32
    to_hwc = lambda a: np.ascontiguousarray(np.maximum(a, 0.0).transpose(1, 2, 0), np.float32)
    _, mean, _ = fe.evaluate(to_hwc(r), to_hwc(x), "HDR", inputsRGB=False, applyMagma=False,
                             computeMeanError=True, parameters={"ppd": float(ppd)})
    return float(mean)


# ----------------------------------------------------------------------------- warp, flicker
def warp_backward(prev, backward, mode: str = "bilinear"):
    """Frame t-1 resampled onto frame t: ``out(p) = prev(p + B_t(p))``.

    ``prev`` (C, H, W); ``backward`` (2, H, W) holds ``B_t`` (x, y) in pixels, x right, y down,
    pixel centres at integer coordinates. ``mode``: ``nearest`` (round to the closest centre) or
    ``bilinear`` (taps clamped at the border). Returns ``(out (C,H,W) float64, inside (H,W)
    bool)``; ``inside`` is False where ``p + B_t(p)`` falls outside the image, and ``out`` there
    holds the clamped border value.

    Not ``quieten.motion.warp``: that one drops positions within half a pixel of the border
    (where a bilinear tap falls outside); the Cycles baselines kept them with clamped taps, and
    using motion.warp moves fast_object's 16 spp flicker off its baseline by 0.3 %.
    """
    img = _as_image(prev, "prev")
    b = np.asarray(backward, dtype=np.float64)
    c, h, w = img.shape
    if b.shape != (2, h, w):
        raise BadInputError(f"backward must be (2, H, W) = (2, {h}, {w}), got {b.shape}")
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    sx, sy = xx + b[0], yy + b[1]
    # pixel (x, y) covers [x - 0.5, x + 0.5), so the image spans [-0.5, W - 0.5)
    inside = (sx >= -0.5) & (sx < w - 0.5) & (sy >= -0.5) & (sy < h - 0.5) & \
        np.isfinite(sx) & np.isfinite(sy)
    sx = np.where(inside, sx, 0.0)
    sy = np.where(inside, sy, 0.0)
    if mode == "nearest":
        ix = np.clip(np.floor(sx + 0.5).astype(np.int64), 0, w - 1)
        iy = np.clip(np.floor(sy + 0.5).astype(np.int64), 0, h - 1)
        return img[:, iy, ix], inside
    if mode != "bilinear":
        raise BadInputError(f"warp mode must be 'nearest' or 'bilinear', got {mode!r}")
    x0, y0 = np.floor(sx), np.floor(sy)
    fx, fy = sx - x0, sy - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)
    xa, xb = np.clip(x0, 0, w - 1), np.clip(x0 + 1, 0, w - 1)
    ya, yb = np.clip(y0, 0, h - 1), np.clip(y0 + 1, 0, h - 1)
    out = (img[:, ya, xa] * (1 - fx) * (1 - fy) + img[:, ya, xb] * fx * (1 - fy)
           + img[:, yb, xa] * (1 - fx) * fy + img[:, yb, xb] * fx * fy)
    return out, inside


def flicker_pair(res_prev, res_cur, ref_prev, ref_cur, backward=None, valid=None,
                 refb_prev=None, refb_cur=None, mode: str = "bilinear", eps: float = EPS) -> float:
    """Flicker of one frame pair (t-1, t); see ``flicker``. NaN when no pixel is valid."""
    xp, xc = _as_image(res_prev, "result[t-1]"), _as_image(res_cur, "result[t]")
    ap, ac = _as_image(ref_prev, "reference[t-1]"), _as_image(ref_cur, "reference[t]")
    for name, arr in (("result[t]", xc), ("reference[t-1]", ap), ("reference[t]", ac)):
        _same_shape("result[t-1]", xp, name, arr)
    two = refb_prev is not None or refb_cur is not None
    if two:
        if refb_prev is None or refb_cur is None:
            raise BadInputError("the second reference group needs both frames t-1 and t")
        bp, bc = _as_image(refb_prev, "reference_b[t-1]"), _as_image(refb_cur, "reference_b[t]")
        _same_shape("result[t-1]", xp, "reference_b[t-1]", bp)
        _same_shape("result[t-1]", xp, "reference_b[t]", bc)
    h, w = xp.shape[1:]
    ok = np.ones((h, w), bool)
    if backward is not None:
        warp = lambda im: warp_backward(im, backward, mode)
        (xw, inside), (aw, _) = warp(xp), warp(ap)
        bw = warp(bp)[0] if two else None
        ok &= inside
    else:  # a static shot: frame t-1 already lies on frame t
        xw, aw, bw = xp, ap, (bp if two else None)
    m = _as_mask(valid, (h, w), "valid")
    if m is not None:
        ok &= m
    dx = xc - xw
    if two:
        da, db = ac - aw, bc - bw
        num = (dx - da) * (dx - db)
        rc, rp = 0.5 * (ac + bc), 0.5 * (aw + bw)
    else:
        num = (dx - (ac - aw)) ** 2
        rc, rp = ac, aw
    err = num / (0.5 * (rc * rc + rp * rp) + eps)
    return _masked_channel_mean(err, ok)


def flicker(result: Sequence, reference: Sequence, backward: Sequence | None = None,
            valid: Sequence | None = None, reference_b: Sequence | None = None,
            mode: str = "bilinear", eps: float = EPS) -> float:
    """Temporal flicker of a result sequence against its reference sequence.

    ``result``, ``reference`` (and ``reference_b``, the second reference group, for the
    two-group estimate): T frames of (C, H, W). ``backward[t]`` (2, H, W) is the true ``B_t``
    (frame t's pixel came from ``p + B_t(p)`` in t-1; entry 0 is unused), or None for a static
    shot. ``valid[t]`` (H, W): 1 where frame t's pixel is visible in t-1 (entry 0 unused; the
    Cycles truth's -1 "unknown" counts as invalid), or None. For each pair (t-1, t), t = 1..T-1,
    with ``d = img_t - warp(img_{t-1})``: the mean over pixels valid in both frames (and whose
    backward position lies inside the image) of
    ``(d_x - d_r)^2 / ((r_t^2 + warp(r_{t-1})^2) / 2 + eps)`` (two groups:
    ``(d_x - d_a)(d_x - d_b)``, ``r`` their mean), per channel, then the channel mean; returned
    is the mean over the pairs that have a valid pixel (NaN when none has).
    """
    t_len = len(result)
    if len(reference) != t_len or (reference_b is not None and len(reference_b) != t_len):
        raise BadInputError("result and reference sequences differ in length")
    if t_len < 2:
        raise BadInputError("flicker needs at least two frames")
    values = []
    for t in range(1, t_len):
        v = flicker_pair(
            result[t - 1], result[t], reference[t - 1], reference[t],
            None if backward is None else backward[t], None if valid is None else valid[t],
            None if reference_b is None else reference_b[t - 1],
            None if reference_b is None else reference_b[t], mode, eps)
        if not math.isnan(v):
            values.append(v)
    return float(np.mean(values)) if values else float("nan")


def temporal_change_pair(prev, cur, backward=None, valid=None, norm_prev=None, norm_cur=None,
                         mode: str = "bilinear", eps: float = EPS) -> float:
    """How much an image sequence changes from frame t-1 to t along the motion, with no
    reference: ``d = cur - warp(prev)`` (warped as in ``flicker_pair``), the mean over valid
    pixels of ``d^2 / ((n_t^2 + warp(n_{t-1})^2) / 2 + eps)``, per channel, then the channel mean.
    ``norm_prev``/``norm_cur`` give the brightness ``n`` of the normaliser (default: the images
    themselves); pass the same ones to compare two sequences (noisy and denoised) on one scale.
    It is ``flicker_pair`` with the reference's change taken as 0. NaN when no pixel is valid."""
    xp, xc = _as_image(prev, "image[t-1]"), _as_image(cur, "image[t]")
    _same_shape("image[t-1]", xp, "image[t]", xc)
    np_ = xp if norm_prev is None else _as_image(norm_prev, "norm[t-1]")
    nc = xc if norm_cur is None else _as_image(norm_cur, "norm[t]")
    _same_shape("image[t-1]", xp, "norm[t-1]", np_)
    _same_shape("image[t-1]", xp, "norm[t]", nc)
    h, w = xp.shape[1:]
    ok = np.ones((h, w), bool)
    if backward is not None:
        (xw, inside), (nw, _) = warp_backward(xp, backward, mode), warp_backward(np_, backward, mode)
        ok &= inside
    else:
        xw, nw = xp, np_
    m = _as_mask(valid, (h, w), "valid")
    if m is not None:
        ok &= m
    err = (xc - xw) ** 2 / (0.5 * (nc * nc + nw * nw) + eps)
    return _masked_channel_mean(err, ok)
