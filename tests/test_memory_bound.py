"""Issue 28: `--max-memory` bounds the whole process's peak resident memory, and the bound the
log states is what a farm requests (docs/farm.md): an upper bound of the measured peak at every
cap the run accepts (issue 31: at a small cap it was 1.06x under the peak), at most
BOUND_OVER_PEAK above it. On PoCL (a CPU device) the device's buffers are host memory, so the
bound counts them with the baseline, the runtime's growth after it, the decoded frames, their
float32 planes (the one being made at its peak) and the output (quieten.shot.ring.MemoryBudget).

Shot: 512x288, 5 frames, r=2 (Cycles-like: RGBA half, Vector and Pref float32), so that the
buffers (~300 MiB) dominate the ~120 MiB baseline; each run takes a few seconds. The peak is
the child's ru_maxrss (os.wait4: that child's own, whatever ran before it).
"""
import dataclasses
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from peak_rss import peak_run
from quieten.shot.ring import CAP_HEADROOM, RUNTIME_GROWTH, MemoryBudget, logged_bound
from quieten.synthetic import write_pan_shot  # the shot scripts/memory_peak.py's 4K figures use

W, H, FRAMES = 512, 288, 5
# How far the logged bound may stand above the peak: it counts the runtime's growth at
# RUNTIME_GROWTH, above what PoCL was measured adding, and with read-ahead and write-behind
# the frames being made and written at once, which a short shot rarely reaches
BOUND_OVER_PEAK = 1.2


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


@pytest.fixture(scope="module")
def uncapped(shot, tmp_path_factory):
    """The uncapped run: (peak, logged bound, log, output bytes)."""
    out = tmp_path_factory.mktemp("uncapped") / "o.####.exr"
    peak, bound, err = _run(shot, out)
    return peak, bound, err, _bytes(out)


def _holds(peak, bound):
    assert peak <= bound <= BOUND_OVER_PEAK * peak, (peak / 2 ** 20, bound / 2 ** 20)


@pytest.fixture(scope="module")
def smallest_cap(shot, tmp_path_factory):
    """The smallest --max-memory the run accepts: the need a cap far too small is refused with,
    over the headroom."""
    out = tmp_path_factory.mktemp("refused") / "o.####.exr"
    rc, _, err = peak_run(["denoise", str(shot), "-o", str(out), "--radius", "2",
                           "--max-memory", "1M"])
    assert rc == 2, err[-2000:]
    return int(logged_bound(err) / CAP_HEADROOM) + 2 ** 20


def test_logged_bound_is_above_the_peak_and_a_tight_cap_holds(shot, uncapped, smallest_cap,
                                                               tmp_path):
    # the uncapped run: its logged bound above its measured peak and close to it (before issue
    # 28 the log said "9 decoded frames of 4.9 MiB", a fifth of the peak: no plane, no device)
    peak, bound, err, whole = uncapped
    assert "the device's memory is the host's" in err
    _holds(peak, bound)
    # the run says its own peak against the bound (VmHWM, what ru_maxrss reads)
    assert re.search(r"peak resident [\d.]+ MiB \(VmHWM\), [\d.]+ of the memory bound", err), \
        err[-2000:]
    # a cap well under the uncapped peak: bands and no overlap, the peak under the cap, the
    # logged bound still above it, every output byte-identical
    # (not below the smallest cap accepted: the baseline, and so the margin between the two,
    # depends on the environment's libraries; a clean clone's CI had 221 MiB and was refused)
    cap = max(int(0.85 * peak), smallest_cap)
    capped, cbound, cerr = _run(shot, tmp_path / "b" / "o.####.exr", "--max-memory", str(cap))
    assert "frames processed in bands of" in cerr
    assert capped <= cap and cbound <= cap, (capped / 2 ** 20, cbound / 2 ** 20, cap / 2 ** 20)
    _holds(capped, cbound)
    assert _bytes(tmp_path / "b" / "o.####.exr") == whole


def test_at_the_smallest_cap_accepted_the_bound_is_above_the_peak(shot, uncapped, smallest_cap,
                                                                 tmp_path):
    # issue 31: at 960x540 `--max-memory 320M` peaked at 1.06x its logged bound (the planes'
    # temporaries while made and the programs loaded after the baseline were not counted),
    # and a farm kills a job over its request
    cap = smallest_cap
    # frames 1-3 of 5 (seconds, not a minute, of the smallest bands): frames 4 and 5 are still
    # read and made beside the first frames' outputs, where the peak of a longer shot is
    peak, bound, cerr = _run(shot, tmp_path / "c" / "o.####.exr", "--max-memory", str(cap),
                             "--frames", "1-3")
    assert "frames processed in bands of" in cerr
    _holds(peak, bound)
    assert peak <= cap, (peak / 2 ** 20, cap / 2 ** 20)
    assert _bytes(tmp_path / "c" / "o.####.exr") == uncapped[3][:3]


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


def test_allocation_peak_sees_the_temporaries_not_only_what_is_kept():
    # a frame's planes peak at about twice what they keep while made (quieten.shot.ring
    # .allocation_peak): the temporary, freed before the return, is what the peak counts
    import numpy as np
    from quieten.shot.ring import allocation_peak

    def make():
        temporary = np.ones(4 << 20)           # 32 MiB of float64, freed on return
        return temporary[: 1 << 20].astype(np.float32)   # 4 MiB kept
    kept, peak = allocation_peak(make)
    assert kept.nbytes == 4 << 20
    assert peak >= (32 << 20) + kept.nbytes


def test_the_plane_being_made_is_counted_at_its_peak():
    mib = 2 ** 20
    budget = MemoryBudget(baseline=120 * mib, decoded=5 * mib, planes=9 * mib, output=6 * mib,
                          device_row=3 * 4096, height=288, size=5, unified=True, rows=288,
                          prefetch=2)
    making = dataclasses.replace(budget, making=20 * mib)
    assert making.host() - budget.host() == 11 * mib   # one frame made at once, not every one
    assert "20.0 MiB while made" in making.describe()
    assert f"the runtime's growth {RUNTIME_GROWTH / mib:.0f} MiB" in budget.describe()


def test_without_overlap_a_frame_made_banded_and_written_in_turn_counts_the_largest():
    # without read-ahead and write-behind the reader, the bands and the writer wait for each
    # other (quieten.shot.run): a frame's planes being made, a band and the encoder's copy
    # never coincide, so the bound counts the largest of them, not their sum (with overlap:
    # the sum)
    mib = 2 ** 20
    budget = MemoryBudget(baseline=120 * mib, decoded=5 * mib, planes=9 * mib, output=6 * mib,
                          device_row=0, height=288, size=5, unified=True, making=40 * mib)
    assert budget.host(rows=36) == budget.host(rows=72)          # under the planes' peak
    assert budget.host(rows=36, prefetch=2, pending=2) < budget.host(rows=72, prefetch=2,
                                                                      pending=2)
    assert budget.host(rows=36) < budget.host(rows=36, prefetch=2, pending=2)


def test_a_peak_over_the_bound_is_a_warning_and_a_caller_s_own_peak_says_nothing(monkeypatch):
    # a cold kernel cache compiles during the first window (about 175 MiB on PoCL, not counted):
    # the log says so where the process's peak (VmHWM) passed the bound it logged; a process
    # that had peaked above the bound before the run (a test session) cannot tell
    from quieten.shot import ring
    mib = 2 ** 20
    budget = MemoryBudget(baseline=120 * mib, decoded=5 * mib, planes=9 * mib, output=6 * mib,
                          device_row=0, height=288, size=5, unified=True, rows=288)
    bound = budget.peak()
    monkeypatch.setattr(ring, "peak_resident_bytes", lambda: bound + mib)
    exceeded, line = ring.peak_against_bound(budget, peak_before=50 * mib)
    assert exceeded and "exceeded the logged memory bound" in line
    monkeypatch.setattr(ring, "peak_resident_bytes", lambda: bound - mib)
    assert ring.peak_against_bound(budget, peak_before=50 * mib)[0] is False
    assert ring.peak_against_bound(budget, peak_before=bound) is None
    monkeypatch.setattr(ring, "peak_resident_bytes", lambda: 0)   # no /proc
    assert ring.peak_against_bound(budget, peak_before=0) is None
