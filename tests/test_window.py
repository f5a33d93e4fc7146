"""The one window loop (quieten.shot.window.Window) and the stages' declared needs.

- Driving the Window by hand, as scripts do (evict, insert, choose, denoise), gives the bytes
  the pipeline writes: there is no second loop that could drift.
- The memory plan is the sum of what each stage declares (quieten.stages.Needs): the device
  buffers a window really allocates for a whole denoise never exceed it, and it is no more than
  a few percent above them (so --max-memory bands are sized on real figures).
- The band halo is the sum of the stages' reaches, and grows with the motion and the window.
"""
import dataclasses

import numpy as np
import pytest

from quieten import exr, synthetic
from quieten.frames import FramePattern
from quieten.shot.inputs import load_frame
from quieten.shot.plan import make_plan
from quieten.shot.ring import band_halo
from quieten.shot.run import denoise
from quieten.settings import Settings
from quieten.shot.window import Window

from memory_plan import allocated_and_planned


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("win")
    s = synthetic.make_shot(40, 24, 5, camera="pan", spp=8, seed=11)
    return s.write(d, "c.####.exr", layout="cycles", guides=True, reference=False, truth=False)


def _settings(paths, out, **kw):
    return Settings(input=str(paths["noisy"]), output=str(out), passes=["ViewLayer.Combined"],
                    ident="ViewLayer.Pref", motion="ViewLayer.Vector",
                    motion_convention="cycles", **kw).validate()


@pytest.mark.parametrize("kw", [{}, {"confidence_aov": True, "read": "bilinear"},
                                {"spatial": False, "radius": 1}])
def test_window_by_hand_equals_the_pipeline(shot, tmp_path, device, kw):
    s = _settings(shot, tmp_path / "o.####.exr", **kw)
    denoise(s, device=device)
    pattern = FramePattern(s.input)
    first = exr.read_exr(pattern.path(1))
    plan = make_plan(s, first, pattern.path(1))
    win = Window(device, plan)
    frames = {g: load_frame(plan, s, pattern, g) for g in range(1, 6)}
    r = plan.radius
    for f in range(1, 6):
        needed = [g for g in range(f - r, f + r + 1) if g in frames]
        win.evict_before(needed[0])
        for g in needed:
            if g not in win:
                win.insert(frames[g], 1, frames.get(g - 1))
        win.choose([frames[g] for g in needed])
        by_hand, _ = win.denoise(f)
        written = exr.read_exr(FramePattern(s.output).path(f)).get_pass("ViewLayer.Combined")[:3]
        assert np.array_equal(by_hand["ViewLayer.Combined"].view(np.uint32),
                              written.view(np.uint32)), f


@pytest.mark.parametrize("kw", [{}, {"spatial": False}, {"accept": "off"}, {"radius": 0}])
def test_memory_plan_bounds_what_a_window_allocates(shot, device, kw):
    s = _settings(shot, "unused.####.exr", **kw)
    pattern = FramePattern(s.input)
    plan = make_plan(s, exr.read_exr(pattern.path(1)), pattern.path(1))
    allocated, planned = allocated_and_planned(device, plan, s, pattern,
                                               range(max(1, 2 - plan.radius), 3 + plan.radius))
    assert allocated <= planned, (allocated, planned)
    assert planned <= 1.05 * allocated + 64 * plan.height * plan.width, (allocated, planned)


def test_band_halo_is_the_stages_reach(shot):
    s = _settings(shot, "unused.####.exr")
    pattern = FramePattern(s.input)
    plan = make_plan(s, exr.read_exr(pattern.path(1)), pattern.path(1))
    still, moving = band_halo(plan, 0.0), band_halo(plan, 6.0)
    # every traced step (r of them) and stage 1's scatter cross the motion once more
    assert moving - still == 6 * (plan.radius + int(plan.derive_backward))
    def with_settings(**kw):
        return dataclasses.replace(plan, passes=[dataclasses.replace(
            plan.passes[0], settings=dataclasses.replace(plan.passes[0].settings, **kw))])
    # stage 4's reach: the NLM's search radius by default, the paper's window K // 2
    assert band_halo(with_settings(search=5), 0.0) - still == 5 - plan.passes[0].settings.search
    paper = band_halo(with_settings(spatial_filter="goddard"), 0.0)
    assert band_halo(with_settings(spatial_filter="goddard", window=11), 0.0) - paper == 11 // 2 - 7 // 2


def test_stage4_modes_give_the_same_bits_and_run_their_kernels(shot, device):
    # Window(stage4_mode=...): what scripts/speed.py times (tiles, or the passes over strips)
    s = _settings(shot, "unused.####.exr", spatial_filter="nlm")
    pattern = FramePattern(s.input)
    plan = make_plan(s, exr.read_exr(pattern.path(1)), pattern.path(1))
    frames = [load_frame(plan, s, pattern, g) for g in range(1, 6)]
    outs, kernels = {}, {}
    for mode in ("tiles", "passes", 7, 1):
        win = Window(device, plan, stage4_mode=mode)
        nlm = win.stages.work["ViewLayer.Combined"].spatial
        kernels[mode] = (nlm.tiles, nlm.strip_rows)
        for fi in frames:
            win.insert(fi, 1)
        win.choose(frames)
        outs[mode] = win.denoise(3)[0]["ViewLayer.Combined"]
    assert kernels == {"tiles": (True, None), "passes": (False, 1 << 30), 7: (False, 7),
                       1: (False, 1)}
    for mode in ("passes", 7, 1):
        assert np.array_equal(outs["tiles"].view(np.uint32), outs[mode].view(np.uint32)), mode
    with pytest.raises(ValueError, match="stage 4 mode"):
        Window(device, plan, stage4_mode="strips")


def test_confidence_is_read_back_only_where_a_step_reads_it(shot, tmp_path):
    """The run reads stage 2b's counts back only when an enabled host step uses them
    (quieten.shot.outputs.needs_confidence): --confidence-aov, and --finish oidn with its own-frame
    fallback; the defaults skip the read (issue 31: a frame's fixed costs)."""
    from quieten.shot.outputs import needs_confidence
    base = dict(input=str(shot["noisy"]), output=str(tmp_path / "o.####.exr"))
    cases = [({}, False), ({"confidence_aov": True}, True),
             ({"finish": "oidn"}, True), ({"finish": "oidn", "finish_fallback": "none"}, False),
             ({"finish": "oidn", "finish_fallback": "none", "confidence_aov": True}, True)]
    for kw, expected in cases:
        assert needs_confidence(None, Settings(**base, **kw)) is expected, kw


def _loaded_window(s, device, f):
    """A Window holding frame ``f``'s window of the shot ``s`` reads (chosen, not denoised)."""
    pattern = FramePattern(s.input)
    first = exr.read_exr(pattern.path(1))
    plan = make_plan(s, first, pattern.path(1))
    win = Window(device, plan)
    frames = {g: load_frame(plan, s, pattern, g) for g in pattern.existing_frames()}
    needed = [g for g in range(f - plan.radius, f + plan.radius + 1) if g in frames]
    for g in needed:
        win.insert(frames[g], 1, frames.get(g - 1))
    win.choose([frames[g] for g in needed])
    return win, plan


def test_denoise_without_reading_the_counts_gives_the_same_bits(shot, device):
    """Window.denoise(confidence=False) (the run when no host step reads stage 2b's counts) gives
    the same denoised bytes as with the read, and no counts, on the shot with every layer."""
    s = _settings(shot, "o.####.exr", confidence_aov=True)
    for f in (1, 3):   # a window's edge (absent frames) and its middle
        win, plan = _loaded_window(s, device, f)
        with_counts, counts = win.denoise(f)
        without, none = win.denoise(f, confidence=False)
        assert counts["ViewLayer.Combined"] is not None and none == {}
        for name, d in with_counts.items():
            assert np.array_equal(d.view(np.uint32), without[name].view(np.uint32)), (f, name)


def test_static_window_copies_each_present_frame_and_masks_the_absent(tmp_path, device):
    """A static shot without identifier (no gather kernel): each present frame's values are
    copied into its sample and its mask set on the device, an absent frame's sample is zeros
    and masked out (at the shot's first frame, radius 2: two absent)."""
    shot = synthetic.make_shot(19, 7, 4, camera="static", spp=4, seed=8)
    paths = shot.write(tmp_path, "s.####.exr", layout="simple", reference=False, truth=False)
    s = Settings(input=str(paths["noisy"]), output=str(tmp_path / "o.####.exr")).validate()
    for f in (1, 2, 3):
        win, plan = _loaded_window(s, device, f)
        assert not plan.gather
        p = plan.passes[0]
        wk = win.stages.work[p.name]
        slots = win.ring.slots(f, plan.radius, 1)
        win.device.fill(wk.valid, np.uint8(7))   # whatever the last frame left
        win.stages._samples_without_gather(win.ring, p.name, wk, slots)
        samples, valid = win.samples(p.name)
        for k, slot in enumerate(slots):
            assert np.all(valid[k] == (slot >= 0)), (f, k)
            want = win.device.read(win.ring.values[p.name], samples.shape[1:],
                                   offset=int(slot) * samples[k].nbytes) if slot >= 0 else 0.0
            assert np.array_equal(samples[k], np.broadcast_to(want, samples[k].shape)), (f, k)


def test_banded_confidence_aov_without_acceptance_equals_whole_frames(tmp_path, caplog):
    """--confidence-aov on a pass without acceptance (--accept off): every pixel used only its
    own sample, 1, in bands as in whole frames (bands wrote 0 until issue 31's session)."""
    shot = synthetic.make_shot(48, 200, 5, camera="pan", spp=8, seed=11)
    paths = shot.write(tmp_path, "c.####.exr", layout="cycles", guides=True, reference=False,
                       truth=False)
    planes = {}
    for name, kw in (("whole", {}), ("banded", {"max_device_memory": "3M"})):
        s = _settings(paths, tmp_path / name / "o.####.exr", confidence_aov=True,
                      accept="off", frames="3", **kw)
        caplog.clear()
        with caplog.at_level("INFO", logger="quieten.shot.run"):
            denoise(s)
        assert ("frames processed in bands" in caplog.text) == (name == "banded")
        im = exr.read_exr(FramePattern(s.output).path(3))
        planes[name] = im.get_channels(["ViewLayer.Combined.quieten_confidence"])
    assert np.all(planes["whole"] == 1.0)
    assert np.array_equal(planes["banded"], planes["whole"])
