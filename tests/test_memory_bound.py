"""Issue 28: `--max-memory` bounds the whole process's peak resident memory, and the bound the
log states is the measured one. On PoCL (a CPU device) the device's buffers are host memory,
so the bound counts them with the baseline, the decoded frames, their float32 planes and the
output (quieten.shot.ring.MemoryBudget).

Shot: 512x288, 5 frames, r=2 (Cycles-like: RGBA half, Vector and Pref float32), so that the
buffers (~300 MiB) dominate the ~120 MiB baseline; each run takes a few seconds. The peak is
the child's ru_maxrss (os.wait4: that child's own, whatever ran before it).
"""
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from peak_rss import peak_run
from quieten.shot.ring import MemoryBudget, logged_bound
from quieten.synthetic import write_pan_shot  # the shot scripts/memory_peak.py's 4K figures use

W, H, FRAMES = 512, 288, 5


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    if sys.platform != "linux":
        pytest.skip("os.wait4's ru_maxrss and /proc/self/status are Linux's")
    d = tmp_path_factory.mktemp("membound")
    path = write_pan_shot(d, W, H, FRAMES)
    # the programs built once before any measured run: a cold kernel cache (a fresh machine, CI)
    # adds LLVM's transient (~150 MiB on PoCL) to the first run's peak, which no bound counts
    rc, _, err = peak_run(["denoise", str(path), "-o", str(d / "warm" / "o.####.exr"),
                                       "--radius", "2", "--frames", "3"])
    assert rc == 0, err[-3000:]
    return path


def _run(shot, out, *extra):
    rc, peak, err = peak_run(["denoise", str(shot), "-o", str(out), "--radius", "2",
                                          *extra])
    assert rc == 0, err[-3000:]
    bound = logged_bound(err)
    assert bound is not None, err[-3000:]
    return peak, bound, err


def _bytes(out):
    return [p.read_bytes() for p in sorted(Path(out).parent.glob("o.*.exr"))]


def test_logged_bound_is_the_measured_peak_and_a_tight_cap_holds(shot, tmp_path):
    # the uncapped run: its logged bound within 10 % of its measured peak (before issue 28 the
    # log said "9 decoded frames of 4.9 MiB", a fifth of the peak: no plane, no device buffer)
    peak, bound, err = _run(shot, tmp_path / "a" / "o.####.exr")
    assert "the device's memory is the host's" in err
    assert abs(peak - bound) <= 0.10 * peak, (peak / 2 ** 20, bound / 2 ** 20)
    # a cap well under the uncapped peak: bands and no overlap, the peak under the cap, the
    # logged bound still the truth, every output byte-identical
    cap = int(0.85 * peak)
    capped, cbound, cerr = _run(shot, tmp_path / "b" / "o.####.exr", "--max-memory", str(cap))
    assert "frames processed in bands of" in cerr
    assert capped <= cap, (capped / 2 ** 20, cap / 2 ** 20)
    assert cbound <= cap and abs(capped - cbound) <= 0.10 * capped, (capped, cbound)
    assert _bytes(tmp_path / "b" / "o.####.exr") == _bytes(tmp_path / "a" / "o.####.exr")


def test_cap_below_what_the_shot_needs_is_refused_before_allocating(shot, tmp_path):
    rc, peak, err = peak_run(["denoise", str(shot), "-o",
                                          str(tmp_path / "o.####.exr"), "--max-memory", "150M"])
    assert rc == 2, err[-2000:]
    assert re.search(r"--max-memory 150\.0 MiB is too small for this shot", err), err[-2000:]
    assert "Traceback" not in err
    assert not list(tmp_path.glob("o.*.exr"))


def test_without_a_cap_a_cpu_device_run_keeps_to_a_share_of_the_ram(shot, tmp_path, device,
                                                                     monkeypatch, caplog):
    # whole 4K frames on PoCL would take 8 GiB: without --max-memory the run keeps to a quarter
    # of the machine's RAM where the device's memory is the host's, in bands (the same bytes)
    import quieten
    from quieten.shot import ring
    caplog.set_level(logging.INFO, logger="quieten")
    monkeypatch.setattr(ring, "physical_memory", lambda: 1 << 50)
    quieten.denoise(str(shot), str(tmp_path / "whole" / "o.####.exr"), radius=2, device=device)
    assert "bands of" not in caplog.text and "no --max-memory" not in caplog.text
    whole = logged_bound(caplog.text)
    dev = float(re.search(r"device ring and scratch ([\d.]+) MiB", caplog.text).group(1)) * 2 ** 20
    caplog.clear()
    # a machine whose quarter holds this run with half its device buffers: bands
    ram = int((whole - dev / 2) / ring.CAP_HEADROOM / ring.DEFAULT_RAM_SHARE)
    monkeypatch.setattr(ring, "physical_memory", lambda: ram)
    quieten.denoise(str(shot), str(tmp_path / "band" / "o.####.exr"), radius=2, device=device)
    assert "no --max-memory: the run keeps to 25 % of this machine's RAM" in caplog.text, [
        r.getMessage() for r in caplog.records if "memory" in r.getMessage()]
    assert "frames processed in bands of" in caplog.text
    banded = logged_bound(caplog.text)
    cap = ring.CAP_HEADROOM * ring.DEFAULT_RAM_SHARE * ram
    # the log states the bound to 0.1 MiB, so a band planned up to the cap can read above it
    assert banded <= cap + 0.05 * 2 ** 20 and cap < whole
    assert _bytes(tmp_path / "band" / "o.####.exr") == _bytes(tmp_path / "whole" / "o.####.exr")
    assert ring.default_memory_cap(False) is None  # a GPU's buffers are its own


@pytest.mark.parametrize("unified", [True, False])
def test_logged_bound_reads_back_the_peak_describe_states(unified):
    # the log line and its parser live together in quieten.shot.ring: the tests and
    # scripts/memory_peak.py read the bound through logged_bound, not a pattern of their own
    mib = 2 ** 20
    budget = MemoryBudget(baseline=120 * mib, decoded=5 * mib, planes=9 * mib, output=6 * mib,
                          device_row=3 * 4096, height=288, size=5, unified=unified, rows=288)
    stated = budget.peak() if unified else budget.host()
    assert logged_bound(budget.describe()) == pytest.approx(stated, abs=0.05 * mib)
    assert logged_bound("no bound here") is None
