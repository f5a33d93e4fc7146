"""Stage 4 under the Goddard rules against the author's C++ outputs on a crop of the Goddard data,
through scripts/goddard_match.py as a user runs it (the script owns the 8-bit round trip).

The crop (64 x 64 from the top-left, so it includes the image's own clamped top and left
edges) is compared on the pixels at least R = 3 away from the crop's bottom/right cut, where
the C++ saw the same neighbours. The inputs go through 8-bit and back to linear in float64, as
the C++ read its PPMs. Bounds: the float64 reference must match every 8-bit level exactly
(same arithmetic as the C++, to ulps); the float32 kernel may differ by 1 level on at most
0.1 % of pixel-channels (results that land within float32 rounding of a level boundary).
"""
import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "goddard_match.py"


@pytest.mark.parametrize("seq,n", [(0, 5), (2, 10)])
def test_crop_matches_cpp(shared_data, tmp_path, seq, n):
    d = shared_data / "goddard"
    if not (d / f"seq{seq}").is_dir():
        pytest.skip(f"{d / f'seq{seq}'} missing")
    out = tmp_path / "match.json"
    run = subprocess.run([sys.executable, str(SCRIPT), "--data", str(d), "--seqs", str(seq),
                          "--n", str(n), "--crop", "64", "--json", str(out)],
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    (row,) = json.loads(out.read_text())
    assert row["elements"] == 3 * 61 * 61
    assert row["reference_max"] == 0 and row["reference_differ"] == 0
    assert row["kernel_max"] <= 1 and row["kernel_differ"] <= 1e-3 * row["elements"]
