"""scripts/speed.py's command line, run as a developer runs it (tests never import scripts): a
--points entry that is not a "radius,search" pair is refused before any device work, exit 2.
The stage 4 modes it times are tested in the package (tests/test_window.py)."""
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "speed.py"


@pytest.mark.parametrize("bad", ["2,2,2", "a,b"])
def test_points_that_are_not_radius_search_pairs_are_refused(bad):
    p = subprocess.run([sys.executable, str(SCRIPT), "--points", bad], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert "--points" in p.stderr and "radius,search" in p.stderr.replace(" ", "")
