"""scripts/speed.py's round robin (the stage 4 section's timing) on a tiny bench frame: every
configuration gets one frame per round, its strip height applies to its own frames only, and
the same settings at two strip heights give the same pixels (a smoke test: speed itself is
never asserted in a test)."""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import speed  # noqa: E402

import pytest  # noqa: E402

import quieten.stages as stages  # noqa: E402


@pytest.fixture(scope="module")
def device():
    from quieten.device import Device
    return Device(profiling=True)   # the bench reads kernel times from the events


def test_round_robin_times_every_configuration_each_round(device):
    seen, default = [], stages.CPU_STRIP_ROWS
    orig = speed.Bench.frame

    def frame(self, t):
        seen.append((self.s.search, stages.CPU_STRIP_ROWS, t))
        return orig(self, t)
    speed.Bench.frame = frame
    try:
        configs = (("a", dict(spatial_filter="nlm", search=2)),
                   ("b", dict(spatial_filter="nlm", search=2, strip_rows=3)),
                   ("c", dict(spatial_filter="nlm", search=1, strip_rows=None)))
        runs = speed.run_round_robin(device, 24, 40, 2, 7, 2, configs)
    finally:
        speed.Bench.frame = orig
    assert stages.CPU_STRIP_ROWS == default
    timed = [s for s in seen if s[2] > 2]
    # round 1 for a, b, c, then round 2: each with its own strip height
    assert timed == [(2, default, 3), (2, 3, 3), (1, 1 << 30, 3),
                     (2, default, 4), (2, 3, 4), (1, 1 << 30, 4)]
    assert [r["strip_rows"] for r in runs] == [default, 3, None]
    for r in runs:
        assert len(r["wall_runs"]) == 2 and len(r["kernel_runs"]) == 2
        assert r["kernels"]["nlm_accumulate"] > 0


def test_strip_height_leaves_the_pixels_alone(device):
    outs = []
    for rows in (stages.CPU_STRIP_ROWS, 2):
        b = speed.Bench(device, 24, 40, 2, 7, "nearest", spatial_filter="nlm")
        got = []
        denoise = b.win.denoise
        b.win.denoise = lambda t, *a: got.append(denoise(t, *a)[0][""]) or ({}, {})
        with speed._strips(rows):
            b.frame(2)
            b.frame(3)
        outs.append(np.stack(got))
    assert np.array_equal(outs[0].view(np.uint32), outs[1].view(np.uint32))
