"""Stage 4 with no other frame (--radius 0): the frame's own spatial noise estimate drives it.

At radius 0 there are no temporal samples, so stage 3's variance alone would be 0 and stage 4
would do nothing. Stage 2b then runs on the one frame: its noise_var (half the smaller of the box
means of squared horizontal and vertical neighbour differences: tests/test_acceptance.py against
the float64 reference, S = 1 included) becomes the variance stage 4 normalises by.

Bounds, measured on the shots below (160x90 measured 0.178 -> 0.026 relMSE, 6.8x, with guides):
  * with every layer a Cycles render has (albedo and normal guides): relMSE at least 4x lower
    than the noisy frame's (the issue's bar; measured 5.1x-6.8x on this 128x72 shot, 4.7x-6.6x with
    seed 5; at 64x48 the same scene is denser, 2.3x-3.3x);
  * --radius 0 --no-spatial (nothing asked of stage 4) writes the input back bit for bit and
    launches no stage.
"""
import numpy as np
import pytest

from quieten import exr, metrics, synthetic
from quieten.frames import FramePattern
from quieten.shot.run import denoise
from quieten.settings import Settings


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("one")
    s = synthetic.make_shot(128, 72, 3, camera="pan", spp=16, seed=11)
    return s, s.write(d, "s.####.exr", layout="cycles", reference=False, truth=False, guides=True)


CYCLES = dict(passes=["ViewLayer.Combined"], ident="ViewLayer.Pref", motion="ViewLayer.Vector",
              motion_convention="cycles",
              guides=["ViewLayer.Denoising Albedo", "ViewLayer.Denoising Normal"])


def _beauty(pattern, f):
    return exr.read_exr(FramePattern(pattern).path(f)).get_pass("ViewLayer.Combined")[:3]


def test_radius_0_denoises_with_the_frames_own_noise(shot, tmp_path, device):
    s, paths = shot
    out = tmp_path / "o.####.exr"
    res = denoise(Settings(input=str(paths["noisy"]), output=str(out), radius=0, **CYCLES),
                  device=device)
    assert res.complete and res.launches["spatial_filter"] == 3
    for f in res.written:
        got = _beauty(out, f)
        assert np.isfinite(got).all()
        before = metrics.relmse(s.noisy[f - 1], s.clean[f - 1])
        after = metrics.relmse(got, s.clean[f - 1])
        assert after * 4 <= before, (f, before, after)


def test_radius_0_without_stage_4_is_the_input(shot, tmp_path, device):
    s, paths = shot
    out = tmp_path / "n.####.exr"
    res = denoise(Settings(input=str(paths["noisy"]), output=str(out), radius=0, spatial=False,
                           **CYCLES),
                  device=device)
    assert res.launches.get("acceptance", 0) == 0 and res.launches.get("spatial_filter", 0) == 0
    for f in res.written:
        a = _beauty(out, f)
        b = _beauty(paths["noisy"], f)
        assert np.array_equal(a.view(np.uint32), b.view(np.uint32))
