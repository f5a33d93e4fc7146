"""Guide features for stage 4 (albedo, normal, Pref/position, depth): which layers, how they
are loaded, their bandwidths, and albedo demodulation.

Stage 4 multiplies each tap's weight by exp(-sum_f |g_f(j) - g_f(i)|^2 / (2 h_f^2)) over the
centre frame's guide features f (kernels/spatial_filter.cl, NG > 0). Here:

* ``find_guides(names)``: the guide layers a frame offers (on by default when they exist);
* ``load_guides(image, layers)``: the planar (G, H, W) float32 stack the device ring holds, with
  each feature's channel count (albedo/normal/position 3, depth 1);
* ``guide_scales(stack, features)``: per channel 1 / (sqrt(2) h_f) with h_f = k_f * spread_f,
  spread_f the feature's robust global spread (1.4826 x median absolute deviation per channel,
  RMS over its channels; non-finite values ignored; on a grid of at most SPREAD_SAMPLES
  pixels). The pipeline computes each frame's spreads once (``feature_spreads``) and gives
  every written frame the scales of the mean spread over its own window of 2r+1 frames
  (``window_scales``): the bandwidths change only slowly from frame to frame (a per-frame
  choice would itself flicker), and a frame's output depends on its window alone, never on
  where a run or a chunk started (docs/farm.md).
  A feature with zero spread (constant) gets scale 0: it cannot discriminate, so it is off.
* ``demodulation_factor`` / ``demodulate`` / ``remodulate``: colour / albedo before the stages
  and x albedo after, with albedo below ``eps`` left undivided (factor 1): dividing by ~0 would
  turn a black surface's small noise into huge values that spread to its neighbours.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from quieten.errors import BadInputError

KINDS = ("albedo", "normal", "position", "depth")

# Bandwidth multipliers k_f (h_f = k_f * spread_f), from scripts/guide_study.py on the Cycles shots.
DEFAULT_K = {"albedo": 0.5, "normal": 0.5, "position": 0.5, "depth": 0.5}

# Layer names renderers use for noise-free-ish guides, most specific first.
_CANDIDATES = {
    "albedo": ("denoising albedo", "albedo", "diffuse_albedo", "diffusecolor"),
    "normal": ("denoising normal", "normal", "n"),
}

MAD_TO_STD = 1.4826  # the median absolute deviation of a normal distribution times this is its std
# Pixels a channel's spread is estimated on at most (a grid of every s-th row and column): two
# float64 medians of every pixel of six 1080p guide channels took 0.33 s of the reader thread a
# frame, beside the kernels on the same cores; 2^18 samples put a median within ~0.2 % (its
# standard error) and leave frames up to 512 x 512 (the shared shots) on every pixel
SPREAD_SAMPLES = 1 << 18


@dataclass(frozen=True)
class Feature:
    layer: str
    kind: str
    channels: int


def kind_of(layer: str) -> str:
    """The feature kind a layer name suggests: albedo, normal, depth, else position."""
    base = layer.rsplit(".", 1)[-1].strip().lower() if "." in layer else layer.strip().lower()
    low = layer.lower()
    if "albedo" in low or base in ("diffcol", "diffusecolor", "diffuse_albedo"):
        return "albedo"
    if "normal" in low or base in ("n", "nn"):
        return "normal"
    if base in ("z", "depth") or "depth" in low:
        return "depth"
    return "position"


def find_guides(layers) -> list[str]:
    """The albedo and normal layers among ``layers`` (names as quieten.exr lists them), at most
    one of each, Blender's 'Denoising Albedo/Normal' preferred; [] when there are none."""
    names = list(layers)
    found = []
    for kind, cands in _CANDIDATES.items():
        for cand in cands:
            hit = [n for n in names if n.rsplit(".", 1)[-1].strip().lower() == cand
                   or n.strip().lower() == cand]
            if hit:
                found.append(hit[0])
                break
    return found


def features(image, layers) -> list[Feature]:
    """Feature descriptions of ``layers`` in ``image`` (checking that each exists)."""
    out = []
    for name in layers:
        try:
            a = image.get_pass(name)
        except Exception as exc:  # the exr module's own error names what is missing
            raise BadInputError(f"guide layer {name!r}: {exc}") from exc
        kind = kind_of(name)
        want = 1 if kind == "depth" else 3
        if a.shape[0] < want:
            raise BadInputError(f"guide layer {name!r} has {a.shape[0]} channel(s), a {kind} "
                                f"guide needs {want}")
        out.append(Feature(name, kind, want))
    return out


def load_guides(image, feats: list[Feature]) -> np.ndarray:
    """(G, H, W) float32: the features' channels stacked in order (what the ring slot holds)."""
    planes = [np.asarray(image.get_pass(f.layer)[:f.channels], np.float32) for f in feats]
    if not planes:
        raise BadInputError("no guide layers to load")
    return np.ascontiguousarray(np.concatenate(planes, axis=0))


def spread_stride(h: int, w: int) -> int:
    """The grid step of :func:`spread`: the smallest s with ceil(h / s) ceil(w / s) <=
    SPREAD_SAMPLES (1 up to 512 x 512)."""
    s = 1
    while -(-h // s) * -(-w // s) > SPREAD_SAMPLES:
        s += 1
    return s


def spread(values: np.ndarray) -> float:
    """Robust spread of one feature (c, H, W): per channel 1.4826 x MAD over the finite values
    of every s-th row and column (s = spread_stride: all pixels up to SPREAD_SAMPLES), RMS over
    the channels; 0 when nothing is finite."""
    v = np.asarray(values)
    if v.ndim == 3:
        s = spread_stride(v.shape[1], v.shape[2])
        v = v[:, ::s, ::s]
    v = np.asarray(v, np.float64)
    s2 = []
    for ch in v.reshape(v.shape[0], -1):
        ch = ch[np.isfinite(ch)]
        if ch.size == 0:
            s2.append(0.0)
            continue
        s2.append((MAD_TO_STD * float(np.median(np.abs(ch - np.median(ch))))) ** 2)
    return math.sqrt(sum(s2) / len(s2)) if s2 else 0.0


def feature_spreads(stack: np.ndarray, feats: list[Feature]) -> list[float]:
    """Each feature's robust spread (:func:`spread`) in one frame's (G, H, W) guide stack."""
    out, c0 = [], 0
    for f in feats:
        out.append(spread(stack[c0:c0 + f.channels]))
        c0 += f.channels
    if c0 != stack.shape[0]:
        raise BadInputError(f"guide stack has {stack.shape[0]} channels, features describe {c0}")
    return out


def window_scales(spreads: list[list[float]], feats: list[Feature],
                  k: dict | None = None) -> np.ndarray:
    """(G,) float32 per-channel scale 1 / (sqrt(2) h_f) with h_f = k_f x the mean (float64, in
    the order given) of the feature's spreads over the frames of a window. ``k``: multipliers
    by kind (or by layer name), default DEFAULT_K; k = 0 or inf turns a feature off."""
    k = dict(DEFAULT_K, **(k or {}))
    if not spreads:
        raise BadInputError("guide scales of an empty window")
    out = []
    for i, f in enumerate(feats):
        kf = float(k.get(f.layer, k[f.kind]))
        h = kf * (math.fsum(s[i] for s in spreads) / len(spreads))
        s = 1.0 / (math.sqrt(2.0) * h) if h > 0 and math.isfinite(h) else 0.0
        out += [s] * f.channels
    return np.asarray(out, np.float32)


def guide_scales(stack: np.ndarray, feats: list[Feature], k: dict | None = None) -> np.ndarray:
    """(G,) float32 per-channel scale 1 / (sqrt(2) h_f), h_f = k_f * spread_f of one stack (a
    window of one frame, see :func:`window_scales`)."""
    return window_scales([feature_spreads(stack, feats)], feats, k)


def check_stack(guides, guide_scale, H: int, W: int, dtype=np.float64):
    """A stage-4 guide stack as the filters and their references take it: (NG, H, W) planes
    and one scale per plane (ValueError otherwise) -> (planes, scales) as ``dtype``."""
    g = np.ascontiguousarray(guides, dtype)
    gs = np.asarray(guide_scale, dtype).reshape(-1)
    if g.ndim != 3 or g.shape[1:] != (H, W) or gs.shape != (g.shape[0],):
        raise ValueError(f"guides must be (NG, {H}, {W}) with NG scales, not {g.shape} with "
                         f"{gs.size} scales")
    return g, gs


def feature_sizes(guide_features, NG: int) -> list[int]:
    """Each guide feature's channel count, in stack order (None: one feature of all NG
    channels); ValueError unless they are positive and add up to NG."""
    sizes = [NG] if guide_features is None else [int(n) for n in guide_features]
    if sum(sizes) != NG or min(sizes, default=1) < 1:
        raise ValueError(f"guide_features {guide_features} must be channel counts adding up to {NG}")
    return sizes


# ------------------------------------------------------------------------- demodulation
def demodulation_factor(albedo: np.ndarray, channels: int = 3, eps: float = 0.02) -> np.ndarray:
    """(channels, H, W) float32 divisor: the albedo where it is finite and >= eps, else 1.
    A 1-channel pass is divided by the mean albedo of the pixel."""
    a = np.asarray(albedo, np.float32)[:3]
    if channels == 1:
        a = a.mean(axis=0, keepdims=True)
    elif channels != a.shape[0]:
        raise BadInputError(f"demodulation: a {channels}-channel pass and a "
                            f"{a.shape[0]}-channel albedo")
    return np.where(np.isfinite(a) & (a >= eps), a, np.float32(1.0)).astype(np.float32)


def demodulate(color: np.ndarray, factor: np.ndarray) -> np.ndarray:
    return (np.asarray(color, np.float32) / factor).astype(np.float32)


def remodulate(x: np.ndarray, factor: np.ndarray) -> np.ndarray:
    return (np.asarray(x, np.float32) * factor).astype(np.float32)
