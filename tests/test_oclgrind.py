"""quieten on a second OpenCL implementation: Oclgrind's checkers (scripts/oclgrind_check.py).

Runs where the ``oclgrind`` command exists (CI installs it: scripts/bootstrap.sh) and skips
elsewhere. What it asserts:
* the checker's parser sees real Oclgrind reports (a kernel reading a buffer nobody wrote, and
  one writing past its buffer), so "zero reports" below means something;
* every case of scripts/oclgrind_check.py (whole denoises of tiny shots with guides, bilinear
  reads, bands, the confidence AOV, the Goddard rules, stage 1, static shots; the kernels the
  pipeline does not run) gives zero kernel reports (uninitialised values, races, invalid
  accesses, fatal plugin errors) and no API error of quieten's own under
  ``oclgrind --check-api --data-races --uninitialized``;
* each denoise equals the same run on PoCL within 1e-5 relative (|a - b| / max(|b|, 1e-3));
* on Oclgrind (a GPU-type device: 1 lane, 32x8 groups) the CPU shape (--vector-width 16) gives
  the same pixels within the vector-exp bound of tests/test_device_shape.py (64 eps of
  max(|pixel|, 1)).
About 2 minutes on 2 cores (tiny shots: 16x12 and 8x32, 3 frames)."""
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(shutil.which("oclgrind") is None,
                                reason="oclgrind not installed (apt-get install oclgrind; "
                                       "scripts/bootstrap.sh test does it as root)")
SCRIPT = ROOT / "scripts" / "oclgrind_check.py"


def _script(*args) -> dict:
    """scripts/oclgrind_check.py run as a user runs it; its JSON answer."""
    p = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout.strip().splitlines()[-1])

EPS = float(np.finfo(np.float32).eps)


def test_the_parser_sees_real_reports(tmp_path):
    oc = _script("--describe")
    bad = tmp_path / "bad.py"
    bad.write_text(textwrap.dedent(f"""
        import os, numpy as np, pyopencl as cl
        os.write(2, b"{oc['mark_begin']}\\n")
        d = cl.get_platforms()[0].get_devices()[0]
        try:
            d.get_info(0x4000)  # NV-only query, invalid here, inside the markers: quieten's
        except cl.Error:
            pass
        os.write(2, b"{oc['mark_end']}\\n")
        ctx = cl.Context([d]); q = cl.CommandQueue(ctx)
        p = cl.Program(ctx, "__kernel void k(__global const float *a, __global float *b)"
                            "{{ int i = get_global_id(0); if (a[i] > 0.0f) b[i + 8] = a[i]; }}").build()
        a = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 32)   # never written
        b = cl.Buffer(ctx, cl.mem_flags.READ_WRITE, 32)
        p.k(q, (8,), None, a, b); q.finish()
        """))
    r = subprocess.run(["oclgrind", "--check-api", "--data-races", "--uninitialized",
                        sys.executable, str(bad)], capture_output=True, text=True)
    log = tmp_path / "bad.log"
    log.write_text(r.stdout + r.stderr)
    res = _script("--parse", str(log))
    assert res["kernel_reports"] > 0 and res["api_errors_quieten"] == 1 and not res["clean"]
    kinds = " ".join(res["kernel_report_kinds"])
    assert "uninitialized" in kinds.lower()


def test_quieten_is_clean_under_oclgrind_and_agrees_with_pocl(tmp_path):
    oc = _script("--describe")
    out = tmp_path / "res.json"
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "oclgrind_check.py"), "--json",
                        str(out), "--keep", str(tmp_path / "work")],
                       capture_output=True, text=True, timeout=600)
    assert out.is_file(), p.stdout + p.stderr
    res = {r["case"]: r for r in json.loads(out.read_text())}
    assert set(res) == set(oc["cases"]) | set(oc["extra_cases"])
    for name, r in res.items():
        assert r["rc"] == 0 and r["kernel_reports"] == 0, (name, r["examples"][:3])
        assert r["api_errors_quieten"] == 0 and r["api_errors_other"] == 0, (name, r["examples"][:3])
        if name not in oc["extra_cases"]:
            assert "Oclgrind" in (r["device"] or ""), r
            assert r["max_rel_diff_vs_default_device"] <= oc["agree_rel"], (name, r)
    assert res["cycles-bands"]["banded"]
    assert p.returncode == 0, p.stdout[-3000:]
    # the two shapes on Oclgrind: the first case (1 lane) and cycles-vw16, every frame
    from quieten import exr
    w = tmp_path / "work"
    for n in (1, 2, 3):
        a = exr.read_exr(w / "cycles-guides-bilinear-aov" / "oclgrind" / f"f.{n:04d}.exr")
        b = exr.read_exr(w / "cycles-vw16" / "oclgrind" / f"f.{n:04d}.exr")
        for layer, chans in a.layers().items():
            x, y = a.get_channels(chans), b.get_channels(chans)
            assert np.isfinite(x).all() and np.isfinite(y).all()
            assert np.max(np.abs(x - y) / np.maximum(np.abs(x), 1.0)) <= 64 * EPS, (n, layer)
