"""scripts/acceptance_ab.py, run as a developer runs it on a small window: against HEAD's own
host and kernel every output has the same bits, and both are timed (a smoke test: speed itself
is never asserted in a test)."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "acceptance_ab.py"


def test_against_head_same_bits():
    if subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode:
        pytest.skip("not a git checkout")
    p = subprocess.run([sys.executable, str(SCRIPT), "--base", "HEAD", "--rounds", "2",
                        "--width", "45", "--height", "31"],
                       capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert p.returncode == 0, p.stdout + p.stderr
    shares = [float(v) for v in re.findall(r"equal bits (\S+),", p.stdout)]
    assert len(shares) == 4, p.stdout
    edited = subprocess.run(["git", "diff", "--quiet", "HEAD", "--", "kernels", "host"],
                            cwd=ROOT).returncode
    if not edited:   # the working tree's stage 2b is HEAD's: the same bits
        assert all(v == 1.0 for v in shares), p.stdout
    assert p.stdout.count("median") == 2
    assert float(re.search(r"working tree / HEAD: (\S+)", p.stdout).group(1)) > 0
