"""scripts/device_check.py, the one-command GPU check, in its fast mode on this machine's
device (PoCL: the target and the reference are the same device here, so every stage's
difference is 0). Asserts that the JSON and the markdown it writes are complete (every step,
every size x stage, both devices, the test step's result) and that the numbers are real
(positive, finite timings; the markdown shows the JSON's figures); that the NVIDIA library is
found under a driver folder and an ICD file naming it is written for OCL_ICD_VENDORS; and that
bad options exit 2. About 15 s."""
import json
import os
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "device_check.py"


def test_fast_run_writes_complete_real_figures(tmp_path):
    # --compare none: rusticl's comparison is tests/test_rusticl.py's (its compiles are slow)
    p = subprocess.run([sys.executable, str(SCRIPT), "--fast", "--out", str(tmp_path),
                        "--compare", "none"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads((tmp_path / "device_check.json").read_text())
    md = (tmp_path / "device_check.md").read_text()
    assert rep["ok"] and rep["mode"] == "fast"
    assert set(rep["steps"]) == {"imports", "devices", "tests", "timings"}
    assert all(v == "ok" for v in rep["steps"].values()), rep["steps"]
    assert rep["devices"] and all("shape" in d and "lanes" in d["shape"] for d in rep["devices"])
    assert rep["tests"]["rc"] == 0 and "passed" in rep["tests"]["summary"]
    assert rep["reference"] is not None and rep["target"]
    assert set(rep["timings"]) == set(rep["sizes"])
    for label, row in rep["timings"].items():
        for who in ("target", "reference"):
            for s in list(rep["stages"]) + ["total"]:
                v = row[who][s]
                assert math.isfinite(v) and 0 < v < 60, (label, who, s, v)
            assert row[who]["total"] == pytest.approx(sum(row[who][s] for s in rep["stages"]))
        assert row["megapixels_per_s"] > 0
        ag = rep["agreement"][label]
        assert set(ag) == set(rep["stages"])
        for s, d in ag.items():  # one device here: the same kernels, the same bits
            assert d["max_abs"] == 0.0 and d["same_non_finite"], (label, s, d)
        for s in list(rep["stages"]) + ["total"]:
            assert f"| {label} | {s} | {row['target'][s] * 1e3:.2f} | " \
                   f"{row['reference'][s] * 1e3:.2f} |" in md
    for who in ("target", "reference"):
        e = rep["exp_accuracy"][who]
        assert 0 <= e["exp"]["max_rel"] < 1e-5, e   # OpenCL's exp: <= 3 ulp
    assert "### Device check" in md and "tests on the target" in md and "exp accuracy" in md


def test_nvidia_library_is_found_and_named_in_an_icd_file(tmp_path):
    drv = tmp_path / "driver"
    drv.mkdir()
    lib = drv / "libnvidia-opencl.so.555.42.06"
    lib.write_bytes(b"\x7fELF")
    (drv / "libnvidia-opencl.so.1").symlink_to(lib.name)
    env = dict(os.environ, QUIETEN_NVIDIA_DIRS=os.pathsep.join([str(tmp_path / "empty"), str(drv)]),
               QUIETEN_ICD_DIRS=str(tmp_path / "no-system-icds"))
    env.pop("OCL_ICD_VENDORS", None)
    p = subprocess.run([sys.executable, str(SCRIPT), "--find-opencl", str(tmp_path / "work")],
                       capture_output=True, text=True, env=env)
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout.strip().splitlines()[-1])
    assert info["nvidia_library"] == str(lib)
    icd = Path(info["vendors_dir"]) / "quieten-nvidia.icd"
    assert icd.read_text().strip() == str(lib)
    assert info["OCL_ICD_VENDORS"] == info["vendors_dir"]


def test_bad_options_exit_2(tmp_path):
    for args in (["--reps", "0"], ["--wheels", str(tmp_path / "missing")]):
        p = subprocess.run([sys.executable, str(SCRIPT), *args, "--out", str(tmp_path / "o")],
                           capture_output=True, text=True)
        assert p.returncode == 2, (args, p.stderr)
        assert not (tmp_path / "o" / "device_check.json").exists()
