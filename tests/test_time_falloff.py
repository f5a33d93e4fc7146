"""--time-sigma, stage 3's falloff in time (kernels/temporal_blend.cl tb_blend, the float64
reference quieten.reference.temporal_blend._gaussian_blend): the kernel against the reference is
tests/test_acceptance.py's weighted-blend matrix (time_sigma None, 1.5, 1e-3) and
tests/test_temporal_blend.py's width rules; chunks against a whole run is
tests/test_farm_contract.py's defaults (the falloff is on by default). Here: the property it is for (a light change that
is not linear in time biases the blend less), its limits, and that the run takes it (normal
rules only)."""
import dataclasses

import numpy as np
import OpenEXR
import pytest

from quieten import synthetic
from quieten.reference.temporal_blend import temporal_blend_weighted
from quieten.settings import Settings
from quieten.shot.run import denoise
from quieten.stages.temporal_blend import TemporalBlend

L = "ViewLayer."
BASE = dict(passes=[L + "Combined"], motion=L + "Vector", motion_convention="cycles",
            ident=L + "Pref")


def _curved_light(S, H=5, W=7, a=0.01, seed=2):
    """S slots of a flat pixel field whose light rises with the square of the distance in time
    from the centre (a moving light's shading is not linear in time), a little noise."""
    rng = np.random.default_rng(seed)
    r = (S - 1) // 2
    dt = np.arange(S) - r
    x = (1.0 + a * dt[:, None, None, None] ** 2) + rng.normal(0, 1e-3, (S, 1, H, W))
    return x.astype(np.float32), np.ones((S, H, W), np.float32)


@pytest.mark.parametrize("S", [5, 9])
def test_falloff_lowers_the_bias_of_a_curved_light_change(device, S):
    x, w = _curved_light(S)
    centre, nv = x[(S - 1) // 2], np.full((1,) + x.shape[2:], 1e-6, np.float32)
    bias = {}
    for ts in (None, 4.0, 2.0, 1.0):
        kb = TemporalBlend(device, time_sigma=ts).run_weighted(x, w, centre, nv)[0]
        rb = temporal_blend_weighted(x, w, centre, nv, time_sigma=ts)[0]
        np.testing.assert_allclose(kb, rb, rtol=1e-5, atol=1e-6)
        bias[ts] = float(np.mean(kb) - 1.0)
    assert bias[None] > bias[4.0] > bias[2.0] > bias[1.0] > 0


def test_falloff_limits(device):
    x, w = _curved_light(5)
    centre, nv = x[2], np.full((1,) + x.shape[2:], 1e-6, np.float32)
    off = TemporalBlend(device).run_weighted(x, w, centre, nv)[0]
    # a sigma far above the window: every factor rounds to 1, the same bits as off
    wide = TemporalBlend(device, time_sigma=1e6).run_weighted(x, w, centre, nv)[0]
    np.testing.assert_array_equal(off.view(np.uint32), wide.view(np.uint32))
    # a tiny sigma: the other slots' weights underflow and the centre alone is left
    narrow = TemporalBlend(device, time_sigma=1e-3).run_weighted(x, w, centre, nv)[0]
    np.testing.assert_array_equal(narrow, centre)
    # the falloff weighs; it does not count: the statistics stage 4 reads are unchanged
    s_off = TemporalBlend(device).run_weighted(x, w, centre, nv)[1]
    s_ts = TemporalBlend(device, time_sigma=1.0).run_weighted(x, w, centre, nv)[1]
    for a, b in zip(s_off, s_ts):
        np.testing.assert_array_equal(a, b)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    """Every Cycles layer (quieten.synthetic, layout 'cycles', guides), a light ramp and a pan."""
    d = tmp_path_factory.mktemp("falloff")
    s = synthetic.make_shot(24, 40, 5, camera="pan", light="ramp", spp=8, seed=3)
    return s.write(d, "f.####.exr", layout="cycles", half=True, guides=True,
                   reference=False, truth=False)["noisy"]


def _run(shot, out, device, **kw):
    """Frame 3's Combined channels (float32) of a run with these settings."""
    s = Settings(input=str(shot), output=str(out), frames="3", **{**BASE, **kw})
    denoise(s, device=device)
    f = OpenEXR.File(str(out).replace("####", "0003"), separate_channels=True)
    return np.stack([np.asarray(c.pixels, np.float32) for p in f.parts
                     for n, c in sorted(p.channels.items()) if n.startswith(L + "Combined.")])


def test_the_run_takes_it_under_the_normal_rules_only(shot, tmp_path, device):
    off = _run(shot, tmp_path / "a.####.exr", device, time_sigma=0.0)
    falloff = _run(shot, tmp_path / "b.####.exr", device)   # the default: on
    assert Settings().time_sigma > 0
    assert not np.array_equal(off, falloff)
    assert np.all(np.isfinite(falloff))
    g0 = _run(shot, tmp_path / "c.####.exr", device, rules="goddard")
    g1 = _run(shot, tmp_path / "d.####.exr", device, rules="goddard", time_sigma=1.0)
    np.testing.assert_array_equal(g0, g1)


def test_a_negative_sigma_is_refused():
    from quieten.errors import BadInputError
    with pytest.raises(BadInputError, match="time-sigma"):
        dataclasses.replace(Settings(input="x.####.exr", output="y.####.exr"),
                            time_sigma=-1.0).validate()
