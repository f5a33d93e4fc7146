"""--light-match gain: stage 2b's level-matched samples (kernels/acceptance.cl
acceptance_level_rows, acceptance_level, acceptance_level_pick against
host/reference/acceptance.py light_match), a light that changes smoothly (more samples kept, a
lower error, also through the pipeline), a moving shadow edge (still rejected) and the pipeline
(bands, the memory plan, refusals).

Bounds (eps = float32 epsilon): the weights as tests/test_acceptance.py's (2e-4 on O(1) data):
each final weight is the larger of two such weights, which moves it by no more than either.
Which of the two a sample takes may differ only where the reference's two weights are within
twice that bound; elsewhere the matched sample's values carry its gains' error: sums of <= 225
float32 terms (relative <= 225 eps each), their quotient and one product, 1e-4 relative. The
confidence within 1e-5 S, as stage 2b's.
"""
import numpy as np
import pytest

from quieten import synthetic
from quieten.errors import BadInputError
from quieten.method import ACCEPT, MATCH_KAPPA
from quieten.reference import acceptance as ref
from quieten.reference.temporal_gather import ident_footprint
from quieten.settings import Settings
from quieten.shot.run import ShotDenoiser, denoise
from quieten.stages.acceptance import Acceptance

WBOUND = 2e-4


def _both(device, x, valid, score=None, ident=None, seen=None):
    """Kernel and reference: (weights, conf, samples) each, and the reference's weights before
    the match and of the matched window."""
    x, valid = np.asarray(x, np.float32), np.asarray(valid, np.uint8)
    kw, _, _, kf, ks = Acceptance(device).run(x, valid, score, ident, seen=seen, light_match=True)
    x64 = x.astype(np.float64)
    foot = None if ident is None else ident_footprint(ident.astype(np.float64))
    sc = None if score is None else score.astype(np.float64)
    sn = None if seen is None else np.asarray(seen, np.float64)
    w0 = ref.acceptance(x64, valid, sc, foot, seen=sn)[0]
    mv, mvalid = ref.matched_window(x64, valid)
    wm = ref.acceptance(mv, mvalid, sc, foot, kappa=MATCH_KAPPA, seen=sn)[0]
    rs, rw, rf = ref.light_match(x64, valid, w0, sc, foot, seen=sn)
    return (kw, kf, ks), (rw, rf, rs), w0, wm


def _close(device, x, valid, **kw):
    (kw_, kf, ks), (rw, rf, rs), w0, wm = _both(device, x, valid, **kw)
    S = x.shape[0]
    assert np.all(np.abs(kw_ - rw) <= WBOUND), np.abs(kw_ - rw).max()
    assert np.all(np.abs(kf - rf) <= 1e-5 * S)
    sure = np.abs(wm - w0) > 2 * WBOUND   # which sample is taken is decided
    vmax = np.where(np.isfinite(rs), np.abs(rs), 0.0)
    same = np.isclose(ks, rs, rtol=1e-4, atol=float(np.finfo(np.float32).tiny), equal_nan=True)
    assert np.all(same | ~sure[:, None]), np.argwhere(~(same | ~sure[:, None]))[:5]
    assert np.all(np.isfinite(ks) | ~np.isfinite(np.asarray(x, np.float32)) | (vmax > 1e37))
    return kw_, rw, w0


@pytest.mark.parametrize("shape", [(5, 3, 13, 17), (5, 3, 1, 1), (3, 1, 1, 9), (7, 3, 6, 1),
                                   (5, 3, 19, 23), (1, 3, 5, 4)])
def test_random_matches_reference(device, shape):
    rng = np.random.default_rng(sum(shape) + 1)
    S, C, H, W = shape
    clean = rng.random((C, H, W)) * 0.5 + 0.5
    gain = 1.0 + 0.4 * np.sin(np.arange(S))[:, None, None, None]   # each slot's light level
    x = clean[None] * gain + rng.normal(0, 0.05, shape)
    valid = (rng.random((S, H, W)) > 0.2).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    score = (rng.random((S, H, W)) * 0.02).astype(np.float32)
    ident = rng.random((3, H, W)).astype(np.float32)
    seen = (rng.random((H, W)) * 0.5).astype(np.float32)
    _close(device, x, valid, score=score, ident=ident, seen=seen)
    if shape == (5, 3, 13, 17):
        _close(device, x, valid)


def test_one_sample_is_unchanged(device):
    """S = 1: nothing to match; the weights and samples are stage 2b's own."""
    rng = np.random.default_rng(3)
    x = rng.random((1, 3, 6, 5)).astype(np.float32)
    valid = np.ones((1, 6, 5), np.uint8)
    plain = Acceptance(device).run(x, valid)
    got = Acceptance(device).run(x, valid, light_match=True)
    np.testing.assert_array_equal(plain[0], got[0])
    np.testing.assert_array_equal(got[4], x)


@pytest.mark.parametrize("scale", [1e-30, 1e6])
def test_hdr_scales_match_the_reference(any_device, scale):
    """A level change at 1e-30 and at 1e6: the same weights as at 1 (every test is a ratio of
    the data's own scale), within the bound, on a device that flushes denormals too."""
    rng = np.random.default_rng(5)
    S, C, H, W = 5, 3, 12, 15
    clean = rng.random((C, H, W)) * 0.5 + 0.5
    x = clean[None] * np.array([1.5, 0.7, 1.0, 1.2, 0.9])[:, None, None, None] \
        + rng.normal(0, 0.03, (S, C, H, W))
    valid = np.ones((S, H, W), np.uint8)
    kw1 = Acceptance(any_device).run(x.astype(np.float32), valid, light_match=True)[0]
    kws, rws, _ = _close(any_device, x * scale, valid)
    assert np.all(np.abs(kws - kw1) <= 2 * WBOUND)


def test_zeros_nan_inf_and_extremes(any_device):
    """Zeros (no level: nothing matched), NaN and Inf samples (never taken), magnitudes
    1e-30..1e6: outputs finite where the input is, weights in [0, 1]."""
    rng = np.random.default_rng(11)
    S, C, H, W = 5, 3, 12, 15
    x = (10.0 ** rng.uniform(-30, 6, (S, C, H, W)) * rng.random((S, C, H, W))).astype(np.float32)
    x[:, :, :3] = 0.0
    x[1, 0, 6, 6] = -np.inf
    x[3, 2, 7, 8] = np.nan
    x[2, 1, 9, 9] = np.nan
    valid = np.ones((S, H, W), np.uint8)
    kw, _, _, kf, ks = Acceptance(any_device).run(x, valid, light_match=True)
    assert np.all((kw >= 0) & (kw <= 1)) and np.all(np.isfinite(kf))
    assert kw[1, 6, 6] == 0 and kw[3, 7, 8] == 0
    finite = np.isfinite(x)
    assert np.all(np.isfinite(ks) == finite)
    zero = np.zeros((S, C, 4, 5), np.float32)     # an all-black window: no level anywhere
    w0 = Acceptance(any_device).run(zero, np.ones((S, 4, 5), np.uint8))
    wz = Acceptance(any_device).run(zero, np.ones((S, 4, 5), np.uint8), light_match=True)
    np.testing.assert_array_equal(w0[0], wz[0])
    np.testing.assert_array_equal(wz[4], zero)


def _smooth_light(rng, S=5, C=3, H=32, W=40, sigma=0.04):
    """A textured surface whose light level changes smoothly across the frame and from frame
    to frame (a sweeping falloff): slot s is clean x (1 + a_s ramp), a_s = 0.15 (s - r)."""
    ys, xs = np.mgrid[0:H, 0:W] / max(W, H)
    tex = 0.5 + 0.4 * np.sign(np.sin(xs * 2 * np.pi * 5)) * np.sign(np.sin(ys * 2 * np.pi * 4))
    clean = np.stack([tex * (0.6 + 0.2 * c) for c in range(C)])
    r = (S - 1) // 2
    levels = np.stack([1.0 + 0.15 * (s - r) * (1 + xs + ys) for s in range(S)])
    truth = clean[None] * levels[:, None]
    return truth + rng.normal(0, sigma, truth.shape), truth


def _blend_error(x, w, truth):
    """Mean squared error at the centre of the weighted mean of the samples (stage 3's weights
    without its Gaussian): what more samples that belong buy."""
    r = (x.shape[0] - 1) // 2
    wsum = np.maximum(w.sum(0), 1e-12)
    est = (w[:, None] * x).sum(0) / wsum[None]
    return float(((est - truth[r]) ** 2).mean())


def test_smooth_light_change_keeps_more_samples_and_lowers_the_error(device):
    rng = np.random.default_rng(21)
    x, truth = _smooth_light(rng)
    x = x.astype(np.float32)
    valid = np.ones(x.shape[:1] + x.shape[2:], np.uint8)
    plain = Acceptance(device).run(x, valid)
    match = Acceptance(device).run(x, valid, light_match=True)
    r = (x.shape[0] - 1) // 2
    others = np.arange(x.shape[0]) != r
    assert match[0][others].mean() > plain[0][others].mean()
    assert match[3].mean() > plain[3].mean()                          # confidence
    assert _blend_error(match[4], match[0], truth) < _blend_error(x, plain[0], truth)


def test_a_moving_shadow_edge_stays_rejected(device):
    """A hard shadow edge moving 3 px a slot over a flat lit surface: where a sample's pixel is
    in shadow and the centre's lit (or the reverse), no level explains the box, so the sample
    stays rejected with the match on."""
    rng = np.random.default_rng(8)
    S, C, H, W = 5, 3, 24, 48
    r = (S - 1) // 2
    xs = np.arange(W)[None, None, :].repeat(H, 1)
    lit = np.stack([(xs[0] < 20 + 3 * (s - r)) for s in range(S)])    # (S, H, W)
    truth = np.where(lit[:, None], 0.8, 0.2) * np.ones((S, C, H, W))
    x = (truth + rng.normal(0, 0.03, truth.shape)).astype(np.float32)
    valid = np.ones((S, H, W), np.uint8)
    w = Acceptance(device).run(x, valid, light_match=True)[0]
    swept = lit != lit[r][None]
    swept[r] = False
    assert swept.any() and np.all(w[swept] < ACCEPT), w[swept].max()


# ------------------------------------------------------------------ through the pipeline
CYCLES = dict(passes=["ViewLayer.Combined"], ident="ViewLayer.Pref", motion="ViewLayer.Vector",
              motion_convention="cycles")


@pytest.fixture(scope="module")
def ramp(tmp_path_factory):
    """A panning synthetic shot whose key light ramps down over the shot."""
    d = tmp_path_factory.mktemp("ramp")
    s = synthetic.make_shot(48, 72, 9, camera="pan", spp=16, light="ramp", light_after=0.3,
                            seed=6)
    return s, s.write(d, "r.####.exr", layout="cycles", reference=False, truth=False)["noisy"]


def _read(out, f):
    from quieten import exr
    from quieten.frames import FramePattern
    return exr.read_exr(FramePattern(out).path(f)).get_pass("ViewLayer.Combined")


def test_bands_equal_the_whole_frame(ramp, tmp_path, device):
    """The gains reach LEVEL_BOX rows: the band halo counts them (quieten.stages.acceptance
    needs), so a run in bands gives the whole frame's bits."""
    s, pattern = ramp
    outs = []
    for name, rows in (("w", None), ("b", 59)):   # 59: the halo (29 rows a side) and 1
        out = tmp_path / f"{name}.####.exr"
        res = ShotDenoiser(Settings(input=str(pattern), output=str(out), frames="5",
                                    light_match="gain", **CYCLES), device,
                           band_rows=rows).run(lambda *a: None)
        assert res.complete
        outs.append(_read(out, 5))
    assert outs[0].tobytes() == outs[1].tobytes()


def test_a_ramping_light_is_denoised_better(ramp, tmp_path, device):
    """The synthetic shot's key light ramps over the shot: with the match, frames 3-7 (a full
    window each) come out closer to the clean frames."""
    from quieten import metrics
    s, pattern = ramp
    err = {}
    for lm in ("off", "gain"):
        out = tmp_path / f"{lm}.####.exr"
        denoise(Settings(input=str(pattern), output=str(out), frames="3-7", light_match=lm,
                         **CYCLES), device=device)
        err[lm] = np.mean([metrics.relmse(_read(out, f)[:3], s.clean[f - 1])
                           for f in range(3, 8)])
    assert err["gain"] < err["off"], err


def test_needs_count_the_level_box():
    """Stage 2b's halo grows by LEVEL_BOX rows with the match (what the band test relies on),
    and its bytes by the match's buffers."""
    from types import SimpleNamespace
    from quieten.method import LEVEL_BOX
    need = {}
    for lm in ("off", "gain"):
        p = SimpleNamespace(settings=Settings(light_match=lm), channels=["R", "G", "B"],
                            weighting=3, aov_map=())
        need[lm] = Acceptance.needs(None, p)
    assert need["gain"].halo_rows == need["off"].halo_rows + LEVEL_BOX
    assert need["gain"].bytes_per_pixel > need["off"].bytes_per_pixel


def test_memory_plan_bounds_what_the_match_allocates(ramp, device):
    from memory_plan import allocated_and_planned
    from quieten import exr
    from quieten.frames import FramePattern
    from quieten.shot.plan import make_plan
    s, pattern = ramp
    st = Settings(input=str(pattern), output="unused.####.exr", light_match="gain", **CYCLES)
    pat = FramePattern(st.input)
    plan = make_plan(st, exr.read_exr(pat.path(1)), pat.path(1))
    allocated, planned = allocated_and_planned(device, plan, st, pat, range(1, 5))
    assert allocated <= planned <= 1.05 * allocated + 64 * plan.height * plan.width


def test_off_by_default_and_refused_with_light_aovs(ramp, tmp_path, device):
    s, pattern = ramp
    assert Settings().light_match == "off"
    with pytest.raises(BadInputError, match="--light-match"):
        Settings(input=str(pattern), output=str(tmp_path / "x.####.exr"), light_match="gain",
                 light_aovs=["ViewLayer.Diffuse Direct"], **CYCLES).validate()
    for other in ({"accept": "off"}, {"rules": "goddard"}):   # no stage 2b: nothing to match
        with pytest.raises(BadInputError, match="--light-match"):
            Settings(light_match="gain", **other).validate()
    outs = []
    for lm in ("off", "gain"):   # radius 0: no temporal sample, nothing to match
        out = tmp_path / f"r0{lm}.####.exr"
        denoise(Settings(input=str(pattern), output=str(out), radius=0, frames="5",
                         light_match=lm, **CYCLES), device=device)
        outs.append(_read(out, 5))
    np.testing.assert_array_equal(outs[0], outs[1])
