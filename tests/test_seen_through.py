"""--seen-through: stage 2b scales each temporal sample's weight by 1 - the centre pixel's share
seen through glass (kernels/acceptance.cl HAS_SEEN against host/reference/acceptance.py), the
share from a transmission-colour layer (quieten.shot.inputs.seen_through_share), and a shot
whose vectors are wrong on purpose where the layer marks glass (the refraction case).

Bounds: the weights as tests/test_acceptance.py's (2e-4 on O(1) data: one more float32
product, relative eps); a share of 0 gives the build without it bit for bit (1 * w = w); a
share of 1 leaves only the centre.
"""
import numpy as np
import pytest

from quieten import exr, metrics, synthetic
from quieten.errors import BadInputError
from quieten.frames import FramePattern
from quieten.reference import acceptance as ref
from quieten.settings import Settings
from quieten.shot.inputs import seen_through_share
from quieten.shot.run import denoise
from quieten.stages.acceptance import Acceptance

TRANS = "ViewLayer.Transmission Color"


def _both(device, x, valid, seen):
    """Kernel (both widths) and reference weights, confidence, with ``seen``."""
    x, valid = np.asarray(x, np.float32), np.asarray(valid, np.uint8)
    k = Acceptance(device).run(x, valid, seen=seen)
    k1 = Acceptance(device, vector_width=1).run(x, valid, seen=seen)
    np.testing.assert_allclose(k[0], k1[0], rtol=0, atol=4 * np.finfo(np.float32).eps)
    r = ref.acceptance(x.astype(np.float64), valid, seen=np.asarray(seen, np.float64))
    return k, r


@pytest.mark.parametrize("shape", [(5, 3, 13, 17), (5, 3, 1, 1), (1, 1, 1, 1), (9, 3, 7, 20)])
def test_matches_reference(device, shape):
    rng = np.random.default_rng(sum(shape) + 3)
    S, C, H, W = shape
    x = rng.normal(1.0, 0.2, shape)
    valid = (rng.random((S, H, W)) > 0.2).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    seen = rng.random((H, W)).astype(np.float32)
    seen[::3] = 0.0
    (kw, kc, kn, kf), (rw, rc, rn, rf) = _both(device, x, valid, seen)
    assert np.all(np.abs(kw - rw) <= 2e-4), np.abs(kw - rw).max()
    assert np.all(np.abs(kf - rf) <= 1e-5 * S)
    np.testing.assert_array_equal(kn, Acceptance(device).run(x, valid)[2])  # noise: unchanged


def test_zero_share_is_the_build_without_it_and_one_keeps_the_centre(device):
    rng = np.random.default_rng(5)
    S, C, H, W = 5, 3, 11, 19
    x = rng.normal(1.0, 0.1, (S, C, H, W)).astype(np.float32)
    valid = np.ones((S, H, W), np.uint8)
    plain = Acceptance(device).run(x, valid)
    zero = Acceptance(device).run(x, valid, seen=np.zeros((H, W), np.float32))
    for a, b in zip(plain, zero):
        np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
    w = Acceptance(device).run(x, valid, seen=np.ones((H, W), np.float32))[0]
    assert np.all(w[(S - 1) // 2] == 1) and np.all(np.delete(w, (S - 1) // 2, 0) == 0)


def test_nan_samples_and_extreme_values_with_a_share(any_device):
    rng = np.random.default_rng(9)
    S, C, H, W = 5, 3, 9, 12
    x = (10.0 ** rng.uniform(-30, 6, (S, C, H, W)) * rng.random((S, C, H, W))).astype(np.float32)
    x[:, :, :2] = 0.0
    x[0, 1, 4, 4], x[3, 0, 5, 6], x[2, 2, 6, 6] = np.nan, np.inf, np.nan
    seen = np.full((H, W), 0.5, np.float32)
    (kw, kc, kn, kf), (rw, _, _, _) = _both(any_device, x, np.ones((S, H, W), np.uint8), seen)
    for a in (kw, kc, kn, kf):
        assert np.all(np.isfinite(a))
    assert np.all((kw >= 0) & (kw <= 1)) and kw[0, 4, 4] == 0 and kw[3, 5, 6] == 0
    assert np.all(np.delete(kw, 2, 0) <= 0.5) and np.all(np.delete(rw, 2, 0) <= 0.5)


def test_share_from_the_layer():
    a = np.zeros((4, 2, 3), np.float32)
    a[0, 0, 0], a[1, 0, 1], a[2, 0, 2] = 0.3, 2.0, -1.0   # largest channel, clamped to [0, 1]
    a[0, 1, 0], a[1, 1, 0] = np.nan, 0.4                  # non-finite channel: 0
    a[:3, 1, 1] = np.inf
    a[3] = 7.0                                            # alpha is not colour
    got = seen_through_share(a)
    want = np.array([[0.3, 1.0, 0.0], [0.4, 0.0, 0.0]], np.float32)
    np.testing.assert_array_equal(got, want)
    assert seen_through_share(np.full((1, 1, 1), 0.25, np.float16)).tolist() == [[0.25]]


# ------------------------------------------------------------------ a shot with glass on purpose
CYCLES = dict(passes=["ViewLayer.Combined"], ident="ViewLayer.Pref", motion="ViewLayer.Vector",
              motion_convention="cycles",
              guides=["ViewLayer.Denoising Albedo", "ViewLayer.Denoising Normal"])


@pytest.fixture(scope="module")
def glass(tmp_path_factory):
    """A panning shot with a disc of "glass": inside it the image is a stripe texture moving
    3 px/frame against what the vectors say (they describe the glass's surface), and the
    Transmission Color layer is 0.9 there, 0 elsewhere."""
    d = tmp_path_factory.mktemp("glass")
    N, H, W = 11, 48, 72
    s = synthetic.make_shot(W, H, N, camera="pan", spp=16, seed=4)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    disc = (xs - 36) ** 2 + (ys - 24) ** 2 < 14 ** 2
    rng = np.random.default_rng(2)
    for t in range(N):
        seen = 0.5 + 0.4 * np.sign(np.sin((xs + 3.0 * t) * 2 * np.pi / 7.0))
        s.clean[t][:, disc] = seen[disc]
        s.noisy[t][:, disc] = synthetic.render_noise(s.clean[t], 16, rng)[:, disc]
    trans = np.where(disc, 0.9, 0.0).astype(np.float32)
    pattern = d / "g.####.exr"
    for t in range(N):
        parts = s._cycles_parts(t, np.float32, True, False)
        parts.append((TRANS, {f"{TRANS}.{c}": trans for c in "RGB"}))
        synthetic._write_exr(FramePattern(pattern).path(t + 1), parts, s._attrs(t + 1, True))
    return s, pattern, disc


def _disc_error(s, out, disc, frames):
    errs = []
    for f in frames:
        got = exr.read_exr(FramePattern(out).path(f)).get_pass("ViewLayer.Combined")[:3]
        errs.append(metrics.relmse(got[:, disc], s.clean[f - 1][:, disc]))
    return float(np.mean(errs))


def test_more_frames_do_not_hurt_behind_glass(glass, tmp_path, device):
    """With --seen-through, radius 4 is no worse than radius 2 on the glass (2 %) and better
    than without it; frames 5-7 have a full window at radius 4."""
    s, pattern, disc = glass
    err = {}
    for r in (2, 4):
        for on in (False, True):
            out = tmp_path / f"o{r}{int(on)}.####.exr"
            res = denoise(Settings(input=str(pattern), output=str(out), radius=r,
                                   frames="5-7", seen_through=TRANS if on else "none", **CYCLES),
                          device=device)
            assert res.complete
            err[r, on] = _disc_error(s, out, disc, (5, 6, 7))
    assert err[4, True] <= 1.02 * err[2, True], err
    assert err[4, True] < err[4, False] and err[2, True] < err[2, False], err


def _combined(out, f):
    return exr.read_exr(FramePattern(out).path(f)).get_pass("ViewLayer.Combined")


def test_auto_finds_the_layer_and_is_off_without_it(glass, tmp_path, device):
    """The default (auto) is the layer where the frame has it, and none where it has not."""
    s, pattern, disc = glass
    for name, value in (("a", "auto"), ("n", TRANS)):
        denoise(Settings(input=str(pattern), output=str(tmp_path / f"{name}.####.exr"),
                         frames="5", seen_through=value, **CYCLES), device=device)
    np.testing.assert_array_equal(_combined(tmp_path / "a.####.exr", 5),
                                  _combined(tmp_path / "n.####.exr", 5))
    plain = s.write(tmp_path / "plain", "p.####.exr", layout="cycles", reference=False,
                    truth=False, guides=True)["noisy"]
    for name, value in (("pa", "auto"), ("pn", "none")):
        denoise(Settings(input=str(plain), output=str(tmp_path / f"{name}.####.exr"),
                         frames="5", seen_through=value, **CYCLES), device=device)
    np.testing.assert_array_equal(_combined(tmp_path / "pa.####.exr", 5),
                                  _combined(tmp_path / "pn.####.exr", 5))


def test_absent_layer_refused_and_radius_0_unchanged(glass, tmp_path, device):
    s, pattern, disc = glass
    with pytest.raises(BadInputError):
        denoise(Settings(input=str(pattern), output=str(tmp_path / "x.####.exr"),
                         frames="5", seen_through="ViewLayer.Nothing", **CYCLES), device=device)
    outs = []
    for on in (False, True):   # no temporal sample: the layer is not even read
        out = tmp_path / f"r0{int(on)}.####.exr"
        denoise(Settings(input=str(pattern), output=str(out), radius=0, frames="5",
                         seen_through=TRANS if on else "none", **CYCLES), device=device)
        outs.append(_combined(out, 5))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_bands_equal_the_whole_frame(glass, tmp_path, device):
    """The share is per pixel of the centre: a run in bands gives the whole frame's bits."""
    from quieten.shot.run import ShotDenoiser
    s, pattern, disc = glass
    outs = []
    for name, rows in (("w", None), ("b", 45)):   # 45: the halo (22 rows a side) and 1
        out = tmp_path / f"{name}.####.exr"
        res = ShotDenoiser(Settings(input=str(pattern), output=str(out), frames="5",
                                    seen_through=TRANS, **CYCLES), device,
                           band_rows=rows).run(lambda *a: None)
        assert res.complete
        outs.append(_combined(out, 5))
    assert outs[0].tobytes() == outs[1].tobytes()
