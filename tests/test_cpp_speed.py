"""scripts/cpp_speed.py, run as a developer runs it, on a stand-in for the author's program (a
C++ file that writes a known bottom-up BMP): each flag set is built and timed, and the output
is read back in the right orientation and colour order against a PPM reference (a smoke test:
speed itself is never asserted in a test)."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "cpp_speed.py"

# Writes a 5x3 24-bit BMP (rows padded to 16 bytes, bottom row first, BGR) of pixel (x, y) =
# (10x + y, 100 + y, 200 - x) to the path after -o, as the author's program does.
STAND_IN = r"""
#include <cstdio>
#include <cstring>
int main(int argc, char** argv) {
    const char* out = 0;
    for (int i = 1; i + 1 < argc; ++i) if (!strcmp(argv[i], "-o")) out = argv[i + 1];
    const int w = 5, h = 3, stride = 16;
    unsigned char hdr[54] = {'B', 'M'};
    int size = 54 + stride * h, off = 54, dib = 40, planes_bits = 1 | (24 << 16);
    memcpy(hdr + 2, &size, 4); memcpy(hdr + 10, &off, 4); memcpy(hdr + 14, &dib, 4);
    memcpy(hdr + 18, &w, 4); memcpy(hdr + 22, &h, 4); memcpy(hdr + 26, &planes_bits, 4);
    FILE* f = fopen(out, "wb"); fwrite(hdr, 1, 54, f);
    for (int y = h - 1; y >= 0; --y) {
        unsigned char row[stride] = {0};
        for (int x = 0; x < w; ++x) {
            row[3 * x + 0] = 200 - x; row[3 * x + 1] = 100 + y; row[3 * x + 2] = 10 * x + y;
        }
        fwrite(row, 1, stride, f);
    }
    fclose(f);
    return 0;
}
"""


def test_builds_times_and_reads_the_output(tmp_path):
    if shutil.which("g++") is None:
        pytest.skip("no g++ on this machine")
    source = tmp_path / "src_checkout"
    (source / "src").mkdir(parents=True)
    (source / "include").mkdir()
    (source / "src" / "Main.cpp").write_text(STAND_IN)
    x, y = np.meshgrid(np.arange(5), np.arange(3))
    img = np.stack([10 * x + y, 100 + y, 200 - x], axis=-1).astype(np.uint8)
    ref = tmp_path / "data" / "goddard" / "seq0" / "reference_cpp_n5.ppm"
    ref.parent.mkdir(parents=True)
    ref.write_bytes(b"P6\n# stand-in\n5 3\n255\n" + img.tobytes())
    out = tmp_path / "cpp.json"
    p = subprocess.run([sys.executable, str(SCRIPT), "--source", str(source), "--rounds", "2",
                        "--flags=-O0", "--flags=-O2", "--data", str(tmp_path / "data"),
                        "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stdout + p.stderr
    rep = json.loads(out.read_text())
    assert [b["flags"] for b in rep["builds"]] == ["-O0", "-O2"]
    for b in rep["builds"]:
        assert len(b["runs_s"]) == 2 and b["median_s"] > 0
        assert b["reference_max_diff"] == 0, p.stdout       # orientation and BGR order read right
    assert p.stdout.count("max |diff| 0 levels") == 2


def test_no_source_is_a_clear_error(tmp_path):
    p = subprocess.run([sys.executable, str(SCRIPT), "--source", str(tmp_path)],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode != 0 and "no src/*.cpp" in p.stderr


FRAME_COSTS = ROOT / "scripts" / "frame_costs.py"


def test_frame_costs_times_the_cpp_beside_quieten(tmp_path):
    """frame_costs.py --cpp: each round runs the C++ (a stand-in that exits at once) and both
    quieten runs on RGB-only frames (as the Cornell sequence's: OIDN is skipped, with a line)
    and reports the C++'s seconds over quieten's marginal ones, wall and CPU."""
    if shutil.which("g++") is None:
        pytest.skip("no g++ on this machine")
    from quieten import exr
    source = tmp_path / "src_checkout"
    (source / "src").mkdir(parents=True)
    (source / "include").mkdir()
    (source / "src" / "Main.cpp").write_text("int main() { return 0; }\n")
    rng = np.random.default_rng(0)
    (tmp_path / "in").mkdir()
    for f in range(3):
        planes = {c: rng.gamma(4.0, 0.1, (9, 13)).astype(np.float16) for c in "RGB"}
        exr.write_exr_atomic(exr.in_memory(planes), tmp_path / "in" / f"c.{f:04d}.exr")
    out = tmp_path / "costs.json"
    p = subprocess.run([sys.executable, str(FRAME_COSTS), "--cpp", str(source), "--input",
                        str(tmp_path / "in" / "c.####.exr"), "--frames", "3", "--rounds", "2",
                        "--json", str(out)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    rep = json.loads(out.read_text())
    assert "OIDN not timed" in p.stderr and rep["median"]["oidn"] is None
    assert [r["cpp"] > 0 for r in rep["rounds"]] == [True, True]
    assert all(r["cpp_cpu"] >= 0 for r in rep["rounds"])
    m = rep["median"]
    assert m["cpp_flags"] == "-O2"
    # 9x13 frames: the marginal time is timing noise, so its sign is not asserted, only said
    assert m["cpp_ratio"] > 0 or "too small or too few to time" in p.stderr
    assert m["cpp_ratio"] == pytest.approx(np.median([r["cpp"] / r["marginal"]
                                                      for r in rep["rounds"]]))
    assert "x quieten's marginal time" in p.stdout and "radius 2 (5 samples)" in p.stdout
