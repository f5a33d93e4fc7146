"""scripts/stage4_ab.py, run as a developer runs it on a tiny bench frame: the same source twice
gives the same pixels, a variant with another patch radius gives other pixels, and both are
timed (a smoke test: speed itself is never asserted in a test)."""
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "stage4_ab.py"
KERNEL = ROOT / "kernels" / "nlm_filter.cl"


def _run(*extra):
    p = subprocess.run([sys.executable, str(SCRIPT), str(KERNEL), str(KERNEL), "--rounds", "2",
                        "--width", "40", "--height", "24", *extra],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    diff = float(re.search(r"largest \|A - B\| (\S+)", p.stdout).group(1))
    ratio = float(re.search(r"B / A \(medians\): (\S+)", p.stdout).group(1))
    assert ratio > 0 and p.stdout.count("median") >= 2
    return diff


def test_same_source_same_pixels_and_another_patch_differs():
    assert _run() == 0.0
    assert _run("--patch-b", "1") > 0.0
