"""scripts/frame_profile.py run as a developer runs it (tests never import scripts): on a small
synthetic shot it prints the marginal CPU per frame by thread role and the page faults. Skipped
where perf cannot sample this process (not installed, or perf_event_paranoid forbids it)."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from quieten import synthetic

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "frame_profile.py"


def _perf_works(tmp_path) -> bool:
    if shutil.which("perf") is None:
        return False
    p = subprocess.run(["perf", "record", "-q", "-o", str(tmp_path / "probe.data"), "--",
                        sys.executable, "-c", "pass"], capture_output=True, text=True)
    return p.returncode == 0


def test_frame_profile_prints_each_role_and_the_faults(tmp_path):
    if not _perf_works(tmp_path):
        pytest.skip("perf cannot sample here")
    shot = synthetic.make_shot(40, 24, 4, camera="static", spp=4, seed=3)
    paths = shot.write(tmp_path / "in", "s.####.exr", layout="simple", reference=False,
                       truth=False)
    p = subprocess.run([sys.executable, str(SCRIPT), "--input", str(paths["noisy"]),
                        "--frames", "3", "--reps", "1"], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    out = p.stdout
    assert "3 frames less 1, 1 runs each" in out
    for role in ("all threads:", "PoCL workers:", "main thread:"):
        assert role in out, out
    assert "page faults" in out and "process CPU" in out
