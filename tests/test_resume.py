"""Resume after a kill: `quieten denoise` killed with SIGKILL mid-shot, rerun with --skip-existing."""
import os
import re
import signal
import subprocess
import sys
import time

import OpenEXR
import pytest

from quieten import atomic, exr, synthetic
from quieten.atomic import TEMP_PREFIX
from quieten.frames import FramePattern, parse_frames
from quieten.shot.run import denoise
from quieten.settings import Settings

FRAMES = 12
# every stage runs (stage 1 traces, rejection, blend, spatial): ~0.3 s a frame on 2 PoCL cores,
# so the shot takes a few seconds and a kill after the first frame lands mid-shot
ARGS = ["--id", "Pref", "--motion", "motion", "--radius", "2"]


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("resume")
    s = synthetic.make_shot(128, 96, FRAMES, camera="pan", spp=8, seed=21)
    return s.write(d, "r.####.exr", layout="simple", reference=False, truth=False)["noisy"]


def _cmd(shot, out, *extra):
    return [sys.executable, "-m", "quieten", "denoise", str(shot), "-o", str(out), *ARGS, *extra]


def _pixels(path):
    f = OpenEXR.File(str(path), separate_channels=True)
    return {(i, n): c.pixels.tobytes() for i, p in enumerate(f.parts) for n, c in p.channels.items()}


def _temps(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(TEMP_PREFIX))


def test_killed_run_resumes_to_complete_identical_output(shot, tmp_path, device):
    out = tmp_path / "out" / "o.####.exr"
    pattern = FramePattern(out)
    log = open(tmp_path / "killed.log", "w")
    proc = subprocess.Popen(_cmd(shot, out), stdout=subprocess.DEVNULL, stderr=log)
    deadline = time.monotonic() + 60
    try:
        # kill as soon as one complete frame (an atomic rename) exists: mid-shot, by design
        while not (out.parent.is_dir() and pattern.existing_frames()):
            assert proc.poll() is None, "denoise exited before writing a frame"
            assert time.monotonic() < deadline, "no frame written within 60 s"
            time.sleep(0.01)
        assert proc.poll() is None, "the run finished before the kill: the shot is too short"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        log.close()
    assert proc.returncode == -signal.SIGKILL
    done = pattern.existing_frames()
    assert 1 <= len(done) < FRAMES, done
    # no partial file under a frame's name: every file the kill left is a whole EXR
    for f in done:
        exr.read_exr(pattern.path(f))
    leftovers = _temps(out.parent)
    # a kill during a write leaves only a temp file, named after its frame, never a frame
    assert all(re.fullmatch(re.escape(TEMP_PREFIX) + r"o\.\d{4}\.exr\..+", n) for n in leftovers)

    rerun = subprocess.run(_cmd(shot, out, "--skip-existing"), capture_output=True, text=True,
                           timeout=120)
    assert rerun.returncode == 0, rerun.stderr
    m = re.search(r"skipping (\d+) frame\(s\) whose output exists: (\S+)", rerun.stderr)
    assert m, rerun.stderr
    assert int(m.group(1)) == len(done) and parse_frames(m.group(2)) == done
    for f in range(1, FRAMES + 1):  # only the frames the kill left undone are written again
        assert (f"frame {f} written" in rerun.stderr) == (f not in done), f
    assert pattern.existing_frames() == list(range(1, FRAMES + 1))
    # a temp file the kill left belongs to an unfinished frame, which the rerun wrote: removed
    assert _temps(out.parent) == [], f"left by the kill: {leftovers}"

    # an uninterrupted run on the same device: the resumed shot must equal it bit for bit
    whole = tmp_path / "whole" / "o.####.exr"
    denoise(Settings(input=str(shot), output=str(whole), ident="Pref", motion="motion",
                     radius=2), device=device)
    for f in range(1, FRAMES + 1):
        assert _pixels(pattern.path(f)) == _pixels(FramePattern(whole).path(f)), f"frame {f}"


def test_rerun_removes_temp_files_a_kill_left_for_its_frames(tmp_path, device):
    # planted, because a real kill lands inside a write only by chance
    s = synthetic.make_shot(16, 12, 4, spp=4, seed=2)
    shot = s.write(tmp_path, "t.####.exr", reference=False, truth=False)["noisy"]
    outdir = tmp_path / "out"
    outdir.mkdir()
    # what SIGKILL during frame 2's write leaves (the atomic writer's own naming; nobody holds
    # its lock: the writer is gone) ...
    stale = outdir / f"{atomic.temp_prefix('o.0002.exr')}k1ll3d"
    stale.write_bytes(b"half a file")
    # ... and a frame this run does not own: another chunk's writer may be live on it
    other = outdir / f"{TEMP_PREFIX}o.0009.exr.l1v3"
    other.write_bytes(b"another task's file")
    denoise(Settings(input=str(shot), output=str(outdir / "o.####.exr"), frames="1-4",
                     skip_existing=True), device=device)
    assert not stale.exists(), "stale temp file of an owned frame left behind"
    assert other.exists(), "a temp file of a frame outside the run was removed"
