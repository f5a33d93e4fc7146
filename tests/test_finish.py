"""quieten.finish: the --finish oidn step (skipped where pyoidn is not installed)."""
import numpy as np
import pytest

from quieten import finish as fin
from quieten.errors import BadInputError
from quieten.metrics import relmse


def test_none_and_bad_names():
    x = np.ones((3, 4, 4), np.float32)
    assert fin.finish("none", x) is x
    with pytest.raises(BadInputError):
        fin.check_finish("nlm")
    with pytest.raises(BadInputError):
        fin.finish("nlm", x)


def test_missing_pyoidn_is_a_clear_error(monkeypatch):
    import builtins
    real = builtins.__import__

    def no_pyoidn(name, *a, **kw):
        if name == "pyoidn":
            raise ImportError("no module named pyoidn")
        return real(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_pyoidn)
    with pytest.raises(BadInputError, match=r"quieten\[oidn\]"):
        fin.check_finish("oidn")
    with pytest.raises(BadInputError, match=r"quieten\[oidn\]"):
        fin.finish("oidn", np.ones((3, 8, 8), np.float32))


def test_oidn_finish_denoises_with_guides():
    pytest.importorskip("pyoidn")
    fin.check_finish("oidn")
    h, w = 64, 80
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    albedo = np.stack([0.3 + 0.4 * xx, 0.5 + 0.2 * yy, np.full((h, w), 0.4)])
    albedo[:, 10:30, 10:40] = np.array([0.8, 0.2, 0.2])[:, None, None]
    normal = np.zeros((3, h, w))
    normal[2] = 1.0
    clean = albedo * (0.5 + 1.5 * yy)
    rng = np.random.default_rng(0)
    noisy = np.maximum(clean * (1 + 0.3 * rng.standard_normal(clean.shape)), 0).astype(np.float32)
    alb = albedo.astype(np.float32)
    alb[0, 0, 0] = np.nan                                 # a bad guide pixel does not stop it
    out = fin.finish("oidn", noisy, alb, normal.astype(np.float32))
    assert out.shape == noisy.shape and out.dtype == np.float32 and np.isfinite(out).all()
    assert relmse(out, clean) < 0.3 * relmse(noisy, clean)
    grey = fin.finish("oidn", noisy[:1])
    assert grey.shape == (1, h, w)
    with pytest.raises(BadInputError):
        fin.finish("oidn", noisy[:2])


def test_split_guides():
    from quieten.guides import Feature
    st = np.arange(7 * 4, dtype=np.float32).reshape(7, 2, 2)
    feats = [Feature("N", "normal", 3), Feature("Z", "depth", 1), Feature("alb", "albedo", 3)]
    a, n = fin.split_guides(st, feats)
    assert np.array_equal(n, st[:3]) and np.array_equal(a, st[4:7])
    assert fin.split_guides(None, feats) == (None, None)


# --------------------------------------------------------------- --finish-fallback oidn's mix
def _mix_inputs(shape, seed):
    """Finished / own-finished values with HDR, tiny, zero, NaN and Inf entries, and confidences
    over the rule's range (0, 1 sample, the MIN_COUNT edge, far above it, not finite)."""
    rng = np.random.default_rng(seed)
    f = (rng.random(shape) * 2).astype(np.float32)
    o = (rng.random(shape) * 2).astype(np.float32)
    f.flat[::5], o.flat[::7] = 1e6, 1e-30
    f.flat[1::11], o.flat[2::13] = 0.0, 0.0
    f.flat[3::17], o.flat[4::19] = np.inf, np.nan
    c = rng.uniform(-1.0, 5.0, shape[1:]).astype(np.float32)
    picks = [0.0, 1.0, 3.0, 1e6, np.nan, np.inf, -np.inf, 2.9999998]
    c.flat[:min(len(picks), c.size)] = picks[:c.size]
    return f, o, c


@pytest.mark.parametrize("shape", [(3, 1, 1), (3, 7, 5), (1, 4, 9)])
def test_mix_own_matches_the_float64_reference(shape):
    from quieten.reference import finish as ref
    f, o, c = _mix_inputs(shape, seed=shape[1] * 10 + shape[2])
    out = fin.mix_own(f, o, c)
    want = ref.mix_own(f, o, c)
    assert out.dtype == np.float32 and out.shape == shape
    assert np.array_equal(np.isnan(out), np.isnan(want))
    assert np.array_equal(np.isinf(out), np.isinf(want))
    ok = np.isfinite(want)
    # both weights are in 0..1: float32's error is relative to the two values mixed
    size = lambda v: np.abs(np.nan_to_num(v.astype(np.float64), nan=0.0, posinf=0.0))
    bound = 1e-6 * (size(f) + size(o))
    assert np.all(np.abs(out[ok] - want[ok]) <= bound[ok])
    np.testing.assert_allclose(fin.own_share(c), ref.own_share(c), rtol=1e-6, atol=1e-7)


def test_mix_own_ends_are_each_finish_bit_for_bit():
    """c = 0 (no sample) gives OIDN on the own pass, c >= MIN_COUNT today's finish of the blend,
    a confidence that is not finite the own pass's; one sample gives 2/3 of the own pass."""
    from quieten.method import MIN_COUNT
    f, o, _ = _mix_inputs((3, 3, 4), seed=1)
    c = np.array([[0.0, MIN_COUNT, 1e6, 7.0], [np.nan, np.inf, -np.inf, -2.0],
                  [1.0, 1.0, 1.0, 1.0]], np.float32)
    out = fin.mix_own(f, o, c)
    for y, x in [(0, 0), (1, 0), (1, 1), (1, 2), (1, 3)]:
        assert np.array_equal(out[:, y, x], o[:, y, x], equal_nan=True), (y, x)
    for y, x in [(0, 1), (0, 2), (0, 3)]:
        assert np.array_equal(out[:, y, x], f[:, y, x], equal_nan=True), (y, x)
    one = np.isfinite(f[:, 2]) & np.isfinite(o[:, 2])
    want = f[:, 2].astype(np.float64) / 3 + 2 * o[:, 2].astype(np.float64) / 3
    np.testing.assert_allclose(out[:, 2][one], want[one], rtol=1e-6)


def _finished(tiny, tmp_path, device, name, **kw):
    from quieten import exr
    from quieten.frames import FramePattern
    from quieten.settings import Settings
    from quieten.shot.run import denoise
    out = tmp_path / name / "o.####.exr"
    denoise(Settings(input=str(tiny), output=str(out), ident="Pref", motion="motion",
                     frames="3", finish="oidn", confidence_aov=True, **kw), device=device)
    img = exr.read_exr(FramePattern(str(out)).path(3))
    part, _ = img.locate("")
    conf = img.get_channels(["quieten.confidence"], part.index)[0]
    return img.get_pass("")[:3], conf


def test_finish_fallback_mixes_oidn_on_the_own_frame(tmp_path, device):
    """--finish oidn (--finish-fallback oidn, the default) is mix_own of the blend's finish
    (--finish-fallback none) and the own frame's (--radius 0: the blend is then the frame),
    by the confidence; where >= MIN_COUNT samples were accepted it is the blend's, bit for bit."""
    pytest.importorskip("pyoidn")
    from quieten import synthetic
    from quieten.method import MIN_COUNT
    from quieten.reference import finish as ref
    shot = synthetic.make_shot(24, 16, 5, camera="pan", spp=8, light="switch", light_frame=3,
                               seed=2)
    tiny = shot.write(tmp_path / "in", "t.####.exr", layout="simple", reference=False,
                      truth=False)["noisy"]
    mixed, c = _finished(tiny, tmp_path, device, "mixed")
    blend, c_none = _finished(tiny, tmp_path, device, "none", finish_fallback="none")
    own, _ = _finished(tiny, tmp_path, device, "own", radius=0)
    assert np.array_equal(c, c_none)
    hi = c >= MIN_COUNT
    assert hi.any() and (~hi).any()      # both kinds of pixel are in the shot
    assert np.array_equal(mixed[:, hi], blend[:, hi])
    assert not np.array_equal(mixed, blend)
    want = ref.mix_own(blend, own, c)
    # the confidence AOV is stored as half: its rounding (2^-11 of c) moves the share c / 3
    half = np.abs(blend - own) * (c * 2.0 ** -11 / MIN_COUNT)
    assert np.all(np.abs(mixed - want) <= half + 1e-6 * (np.abs(blend) + np.abs(own)))


def test_own_pass_is_the_pass_as_stage_1_read_it(tmp_path):
    """own_pass, read back after the planes are released: the pass's own channels with the NaN
    policy's fill, equal to the planes stage 1 held (NaN and Inf inputs; an odd 9x7 frame)."""
    from quieten import exr, synthetic
    from quieten.frames import FramePattern
    from quieten.settings import Settings
    from quieten.shot.inputs import load_frame, own_pass
    from quieten.shot.plan import make_plan
    shot = synthetic.make_shot(9, 7, 3, camera="pan", spp=4, seed=4)
    shot.write(tmp_path, "t.####.exr", layout="simple", reference=False, truth=False)
    pat = FramePattern(str(tmp_path / "t.####.exr"))
    img = exr.read_exr(pat.path(2))
    rgb = img.get_pass("")
    rgb[0, 3, 4], rgb[2, 6, 8] = np.nan, np.inf
    img.set_pass("", rgb)
    exr.write_exr_atomic(img, pat.path(2))
    s = Settings(input=str(pat.pattern), output=str(tmp_path / "o.####.exr"), ident="Pref",
                 motion="motion").validate()
    plan = make_plan(s, exr.read_exr(pat.path(1)), pat.path(1))
    fi = load_frame(plan, s, pat, 2)
    p = plan.passes[0]
    held = fi.passes[p.name][:p.weighting].copy()
    assert np.isfinite(held).all() and fi.fills   # the fill replaced both values
    fi.release_planes(keep_guides=True)
    got = own_pass(plan, fi, p)
    assert got.dtype == np.float32 and np.array_equal(got, held)
