"""`quieten denoise` end to end on synthetic shots the test writes itself."""
import os
import subprocess
import sys
import time

import numpy as np
import OpenEXR
import pytest

from quieten import exr, metrics, synthetic
from quieten.errors import BadInputError
from quieten.frames import FramePattern
from quieten.shot.job import STALE_TEMP_S
from quieten.shot.run import denoise
from quieten.settings import Settings


@pytest.fixture(scope="module")
def pan_shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("pan")
    shot = synthetic.make_shot(48, 32, 6, camera="pan", spp=8, seed=3)
    return shot, shot.write(d, "pan.####.exr", layout="simple")


@pytest.fixture(scope="module")
def cycles_shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("cyc")
    shot = synthetic.make_shot(40, 24, 5, camera="pan", spp=8, seed=4)
    return shot, shot.write(d, "c.####.exr", layout="cycles", half=True)


def _read(pattern, frame, layer=""):
    return exr.read_exr(FramePattern(pattern).path(frame)).get_pass(layer)


def test_moving_shot_lowers_relmse_and_has_no_nonfinite(pan_shot, tmp_path, device):
    shot, paths = pan_shot
    out = tmp_path / "o.####.exr"
    res = denoise(Settings(input=str(paths["noisy"]), output=str(out), ident="Pref",
                           motion="motion"), device=device)
    assert res.written == list(range(1, 7)) and res.complete
    assert res.launches["temporal_gather"] == 6 and res.launches["backward_vectors"] >= 5
    before = after = 0.0
    for f in res.written:
        got = _read(out, f)[:3]
        assert np.isfinite(got).all()
        before += metrics.relmse(shot.noisy[f - 1], shot.clean[f - 1])
        after += metrics.relmse(got, shot.clean[f - 1])
    # measured 2.08 -> 1.88 with the default stage 4 (the NLM filter at search 4, patch 2; patch
    # 1 gave 1.46-1.54) and 0.51 with stages 1-3 alone: fireflies on dark pixels dominate
    # relMSE at 8 spp and a spatial average spreads what is left of them (docs/benchmarks.md
    # "Stage 4: NLM", on the 16-spp pan). The temporal stages' cut is the large one, so it is the
    # one asserted strongly; the whole default pipeline must still improve on the input.
    assert after < 0.95 * before, (before, after)
    off = tmp_path / "off.####.exr"
    res_off = denoise(Settings(input=str(paths["noisy"]), output=str(off), ident="Pref",
                               motion="motion", spatial=False), device=device)
    temporal = sum(metrics.relmse(_read(off, f)[:3], shot.clean[f - 1]) for f in res_off.written)
    assert temporal < 0.35 * before, (before, temporal)


def test_static_shot_without_motion_or_id_launches_no_tracing(tmp_path, device):
    shot = synthetic.make_shot(32, 24, 5, camera="static", spp=8, seed=5)
    paths = shot.write(tmp_path, "s.####.exr", layout="simple", reference=False, truth=False)
    res = denoise(Settings(input=str(paths["noisy"]), output=str(tmp_path / "o.####.exr")),
                  device=device)
    assert res.launches["backward_vectors"] == 0 and res.launches["temporal_gather"] == 0
    assert res.launches["temporal_blend"] == 5
    assert not res.plan.trace and not res.plan.reject


def test_without_identifier_no_rejection_is_modelled(pan_shot, tmp_path, device):
    _, paths = pan_shot
    res = denoise(Settings(input=str(paths["noisy"]), output=str(tmp_path / "o.####.exr"),
                           motion="motion", frames="3"), device=device)
    assert res.plan.trace and not res.plan.reject and res.plan.ident is None
    assert res.launches["temporal_gather"] == 1


def test_untouched_channels_and_headers_pass_through_bit_exact(cycles_shot, tmp_path, device):
    _, paths = cycles_shot
    out = tmp_path / "o.####.exr"
    denoise(Settings(input=str(paths["noisy"]), output=str(out), passes=["ViewLayer.Combined"],
                     ident="ViewLayer.Pref", motion="ViewLayer.Vector",
                     motion_convention="cycles", frames="2-4"), device=device)
    a = OpenEXR.File(str(FramePattern(paths["noisy"]).path(3)), separate_channels=True)
    b = OpenEXR.File(str(FramePattern(out).path(3)), separate_channels=True)
    assert [p.name() for p in a.parts] == [p.name() for p in b.parts]
    changed = 0
    for pa, pb in zip(a.parts, b.parts):
        for name, ch in pa.channels.items():
            x, y = ch.pixels, pb.channels[name].pixels
            assert x.dtype == y.dtype, name  # half stays half
            if name in ("ViewLayer.Combined.R", "ViewLayer.Combined.G", "ViewLayer.Combined.B"):
                changed += int(not np.array_equal(x, y))
            else:
                assert x.tobytes() == y.tobytes(), f"{name} changed"
        for key, val in pa.header.items():
            if key not in ("quieten",):
                assert str(pb.header[key]) == str(val), key
        assert "quieten" in pb.header
    assert changed == 3


def test_several_passes_with_spaces_each_denoised(tmp_path, device):
    shot = synthetic.make_shot(32, 24, 5, camera="static", spp=4, seed=6)
    H, W = shot.shape
    for i in range(shot.frames):  # two light passes, names with spaces, plus one left alone
        ch = {}
        for layer, scale in (("ViewLayer.Diffuse Direct", 1.0), ("ViewLayer.Glossy Indirect", 0.5),
                             ("ViewLayer.Emit", 2.0)):
            for k, c in enumerate("RGB"):
                ch[f"{layer}.{c}"] = (shot.noisy[i, k] * scale).astype(np.float32)
        OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                     ch).write(str(tmp_path / f"m.{i + 1:04d}.exr"))
    out = tmp_path / "out" / "m.####.exr"
    code = subprocess.run([sys.executable, "-m", "quieten", "denoise", str(tmp_path / "m.####.exr"),
                           "-o", str(out), "--pass", "ViewLayer.Diffuse Direct",
                           "--pass", "ViewLayer.Glossy Indirect"], capture_output=True, text=True)
    assert code.returncode == 0, code.stderr
    for f in range(1, 6):
        src = exr.read_exr(tmp_path / f"m.{f:04d}.exr")
        dst = exr.read_exr(FramePattern(out).path(f))
        for layer in ("ViewLayer.Diffuse Direct", "ViewLayer.Glossy Indirect"):
            assert not np.array_equal(src.get_pass(layer), dst.get_pass(layer)), layer
        assert np.array_equal(src.get_pass("ViewLayer.Emit"), dst.get_pass("ViewLayer.Emit"))
    assert "frame 5 written" in code.stderr


def test_chunked_runs_equal_the_whole_shot_bit_for_bit(pan_shot, tmp_path, device):
    _, paths = pan_shot
    common = dict(input=str(paths["noisy"]), ident="Pref", motion="motion", radius=2)
    denoise(Settings(output=str(tmp_path / "whole" / "o.####.exr"), **common), device=device)
    for chunk in ("1-2", "3-4", "5-6"):
        denoise(Settings(output=str(tmp_path / "chunk" / "o.####.exr"), frames=chunk, **common),
                device=device)
    for f in range(1, 7):
        a = _read(tmp_path / "whole" / "o.####.exr", f)
        b = _read(tmp_path / "chunk" / "o.####.exr", f)
        assert a.tobytes() == b.tobytes(), f"frame {f} differs between chunked and whole runs"


def test_skip_existing_and_refusing_to_overwrite_input(pan_shot, tmp_path, device):
    _, paths = pan_shot
    out = tmp_path / "o.####.exr"
    s = Settings(input=str(paths["noisy"]), output=str(out), frames="1-3", skip_existing=True)
    assert denoise(s, device=device).written == [1, 2, 3]
    again = denoise(s, device=device)
    assert again.written == [] and again.skipped == [1, 2, 3] and again.complete
    with pytest.raises(BadInputError, match="overwrite"):
        denoise(Settings(input=str(paths["noisy"]), output=str(paths["noisy"])), device=device)


def test_missing_frame_in_the_middle_is_named(tmp_path, device):
    shot = synthetic.make_shot(16, 12, 5, spp=4)
    paths = shot.write(tmp_path, "g.####.exr", reference=False, truth=False)
    FramePattern(paths["noisy"]).path(3).unlink()
    with pytest.raises(BadInputError, match=r"g\.0003\.exr"):
        denoise(Settings(input=str(paths["noisy"]), output=str(tmp_path / "o.####.exr")),
                device=device)


def test_temp_files_of_a_killed_run_are_cleaned(pan_shot, tmp_path, device):
    _, paths = pan_shot
    out = tmp_path / "o.####.exr"
    stale = tmp_path / ".quieten-tmp-o.0002.exr.abc123"
    other = tmp_path / ".quieten-tmp-unrelated.exr.x"
    stale.write_bytes(b"half a file")
    other.write_bytes(b"not ours")
    # a temp that names no writer (an older quieten's) is stale once old (tests/test_farm_contract
    # covers temps that name their writer)
    old = time.time() - 2 * STALE_TEMP_S
    os.utime(stale, (old, old))
    os.utime(other, (old, old))
    denoise(Settings(input=str(paths["noisy"]), output=str(out), frames="2"), device=device)
    assert not stale.exists() and other.exists()


def test_values_up_to_flt_max_stay_finite_and_pass_through(tmp_path, device):
    """Issue 28: 2^127, 3e38 and FLT_MAX pixels (float32 EXR holds them; half does not) came out
    +Inf, even with --radius 0 --no-spatial (stage 3's scale 2^(ilogb + 1) was 2^128). Every
    output is finite with the defaults, and radius 0 without stage 4 returns every pixel bit
    for bit."""
    shot = synthetic.make_shot(32, 24, 3, camera="pan", spp=8, seed=7)
    huge = np.array([2.0 ** 127, 3e38, np.finfo(np.float32).max], np.float32)
    for t in range(3):
        shot.noisy[t][:, 5, 3:9] = huge[(np.arange(6) + t) % 3]          # isolated, each kind
        shot.noisy[t][:, 12:16, 20:24] = huge[t]                         # a block of one kind
        shot.noisy[t][1, 18, 2:30:3] = huge[2]                           # one channel only
    paths = shot.write(tmp_path / "in", "h.####.exr", layout="simple")
    out = tmp_path / "o.####.exr"
    res = denoise(Settings(input=str(paths["noisy"]), output=str(out), ident="Pref",
                           motion="motion"), device=device)
    assert res.complete
    for f in res.written:
        assert np.isfinite(_read(out, f)).all(), f
    same = tmp_path / "r0.####.exr"
    res = denoise(Settings(input=str(paths["noisy"]), output=str(same), radius=0, spatial=False),
                  device=device)
    for f in res.written:
        got = _read(same, f)[:3]
        np.testing.assert_array_equal(got.view(np.uint32), shot.noisy[f - 1].view(np.uint32))
