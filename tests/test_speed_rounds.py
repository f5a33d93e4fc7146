"""scripts/speed.py's round robin (the stage 4 section's timing) on a tiny bench frame: every
configuration gets one frame per round, its stage 4 mode (tiles, or passes over strips of a
height) applies to its own frames only, and the same settings in every mode give the same
pixels (a smoke test: speed itself is never asserted in a test)."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import speed  # noqa: E402

import pytest  # noqa: E402

import quieten.stages as stages  # noqa: E402
from quieten.stages import nlm_filter  # noqa: E402


@pytest.fixture(scope="module")
def device():
    from quieten.device import Device
    return Device(profiling=True)   # the bench reads kernel times from the events


def test_round_robin_times_every_configuration_each_round(device):
    seen, default = [], stages.CPU_STRIP_ROWS
    orig = speed.Bench.frame

    def frame(self, t):
        seen.append((self.s.search, nlm_filter.CPU_TILES and "tiles" or stages.CPU_STRIP_ROWS, t))
        return orig(self, t)
    speed.Bench.frame = frame
    try:
        configs = (("a", dict(spatial_filter="nlm", search=2)),
                   ("b", dict(spatial_filter="nlm", search=2, strip_rows=3)),
                   ("c", dict(spatial_filter="nlm", search=1, strip_rows=None)))
        runs = speed.run_round_robin(device, 24, 40, 2, 7, 2, configs)
    finally:
        speed.Bench.frame = orig
    assert stages.CPU_STRIP_ROWS == default and nlm_filter.CPU_TILES
    timed = [s for s in seen if s[2] > 2]
    # round 1 for a, b, c, then round 2: each in its own mode
    assert timed == [(2, "tiles", 3), (2, 3, 3), (1, 1 << 30, 3),
                     (2, "tiles", 4), (2, 3, 4), (1, 1 << 30, 4)]
    assert [r["strip_rows"] for r in runs] == ["tiles", 3, None]
    for r in runs:
        assert len(r["wall_runs"]) == 2 and len(r["kernel_runs"]) == 2
    assert runs[0]["kernels"]["nlm_tile"] > 0 and "nlm_accumulate" not in runs[0]["kernels"]
    assert runs[1]["kernels"]["nlm_accumulate"] > 0 and "nlm_tile" not in runs[1]["kernels"]


def test_stage4_mode_leaves_the_pixels_alone(device):
    outs = []
    for rows in ("tiles", stages.CPU_STRIP_ROWS, 2, None):
        b = speed.Bench(device, 24, 40, 2, 7, "nearest", spatial_filter="nlm")
        got = []
        denoise = b.win.denoise
        b.win.denoise = lambda t, *a: got.append(denoise(t, *a)[0][""]) or ({}, {})
        with speed._stage4_mode(rows):
            b.frame(2)
            b.frame(3)
        outs.append(np.stack(got))
    for o in outs[1:]:
        assert np.array_equal(outs[0].view(np.uint32), o.view(np.uint32))


def test_points_option_parses_radius_search_pairs_and_refuses_others():
    import argparse
    assert speed.parse_points("2,2; 1,4") == [(2, 2), (1, 4)]
    for bad in ("2", "2,2,2", "a,b", ";"):
        with pytest.raises(argparse.ArgumentTypeError):
            speed.parse_points(bad)
