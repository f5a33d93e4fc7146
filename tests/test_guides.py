"""quieten.guides: layer detection, loading, bandwidths from the robust spread, demodulation."""
import math

import numpy as np
import pytest

from quieten import guides
from quieten.errors import BadInputError


class _Image:
    """Stand-in for quieten.exr.ExrImage: get_pass by layer name."""

    def __init__(self, layers):
        self._l = layers

    def layers(self):
        return {k: [] for k in self._l}

    def get_pass(self, name):
        if name not in self._l:
            raise KeyError(f"no layer {name!r}")
        return self._l[name]


def test_kinds_and_detection():
    assert guides.kind_of("ViewLayer.Denoising Albedo") == "albedo"
    assert guides.kind_of("ViewLayer.Denoising Normal") == "normal"
    assert guides.kind_of("N") == "normal"
    assert guides.kind_of("Z") == "depth"
    assert guides.kind_of("ViewLayer.Pref") == "position"
    names = ["ViewLayer.Combined", "ViewLayer.Normal", "ViewLayer.Denoising Normal",
             "ViewLayer.Denoising Albedo", "ViewLayer.Pref"]
    assert guides.find_guides(names) == ["ViewLayer.Denoising Albedo", "ViewLayer.Denoising Normal"]
    assert guides.find_guides(["ViewLayer.Combined", "ViewLayer.Vector"]) == []


def test_load_and_scales():
    rng = np.random.default_rng(0)
    H, W = 6, 7
    im = _Image({"alb": rng.uniform(0, 1, (4, H, W)).astype(np.float32),
                 "N": rng.uniform(-1, 1, (3, H, W)).astype(np.float32),
                 "Z": np.full((1, H, W), 3.0, np.float32)})
    feats = guides.features(im, ["alb", "N", "Z"])
    assert [f.channels for f in feats] == [3, 3, 1]
    g = guides.load_guides(im, feats)
    assert g.shape == (7, H, W) and g.dtype == np.float32
    sc = guides.guide_scales(g, feats, {"albedo": 0.5, "normal": 2.0})
    h_alb = 0.5 * guides.spread(g[:3])
    assert sc[:3] == pytest.approx(1 / (math.sqrt(2) * h_alb), rel=1e-6)
    assert sc[3] == pytest.approx(1 / (math.sqrt(2) * 2.0 * guides.spread(g[3:6])), rel=1e-6)
    assert sc[6] == 0.0                                   # constant depth: off
    with pytest.raises(BadInputError):
        guides.features(im, ["missing"])
    with pytest.raises(BadInputError):
        guides.features(_Image({"alb": np.zeros((2, H, W))}), ["alb"])


def test_spread_is_robust_and_ignores_nonfinite():
    rng = np.random.default_rng(1)
    v = rng.standard_normal((1, 100, 100))
    assert guides.spread(v) == pytest.approx(1.0, rel=0.05)
    v[0, :3] = 1e30                                       # outliers barely move it
    v[0, 3, :5] = np.nan
    assert guides.spread(v) == pytest.approx(1.0, rel=0.1)
    assert guides.spread(np.full((2, 4, 4), np.nan)) == 0.0


def test_demodulation_round_trip_and_dark_albedo():
    rng = np.random.default_rng(2)
    a = rng.uniform(0, 1, (3, 8, 8)).astype(np.float32)
    a[:, 0, 0] = 0.0
    a[1, 1, 1] = np.nan
    c = rng.uniform(0, 2, (3, 8, 8)).astype(np.float32)
    f = guides.demodulation_factor(a)
    assert np.all(f[:, 0, 0] == 1.0) and f[1, 1, 1] == 1.0     # ~0 / unknown albedo: not divided
    assert np.all(f >= 0.02)
    d = guides.demodulate(c, f)
    assert np.allclose(guides.remodulate(d, f), c, rtol=2e-7)
    assert guides.demodulation_factor(a, channels=1).shape == (1, 8, 8)


def test_spread_on_a_grid_above_its_sample_count():
    """Up to SPREAD_SAMPLES pixels every pixel counts (the same value as the formula on all of
    them); a 1080p frame is read on every 3rd row and column, within 1 % of all pixels' value on a
    textured guide, and the grid is the one the stride names."""
    def full(v):
        v = np.asarray(v, np.float64)
        s2 = []
        for ch in v.reshape(v.shape[0], -1):
            ch = ch[np.isfinite(ch)]
            s2.append((guides.MAD_TO_STD * float(np.median(np.abs(ch - np.median(ch))))) ** 2)
        return math.sqrt(sum(s2) / len(s2))
    rng = np.random.default_rng(4)
    small = rng.standard_normal((3, 512, 512)).astype(np.float32)
    assert guides.spread_stride(512, 512) == 1
    assert guides.spread(small) == full(small)
    assert guides.spread_stride(1080, 1920) == 3 and guides.spread_stride(2160, 3840) == 6
    yy, xx = np.mgrid[0:1080, 0:1920].astype(np.float32)
    tex = np.stack([np.sin(xx / 37.0) * np.cos(yy / 23.0), (xx / 1920.0) ** 2, np.floor(yy / 100.0) * 0.1])
    tex = (tex + 0.05 * rng.standard_normal(tex.shape)).astype(np.float32)
    tex[0, 100:140, 200:260] = np.nan
    assert guides.spread(tex) == pytest.approx(full(tex), rel=0.01)
    assert guides.spread(tex) == full(tex[:, ::3, ::3])
