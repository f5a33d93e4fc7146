"""quieten on a third OpenCL implementation: Mesa's rusticl on the llvmpipe CPU driver, whose
compiler path (SPIR-V to NIR) is the one Mesa's GPU drivers use, and which flushes denormals.

Runs where rusticl's llvmpipe device exists (CI: scripts/bootstrap.sh test installs Debian's
mesa-opencl-icd as root and sets RUSTICL_ENABLE=llvmpipe) and skips, saying why, elsewhere.
Everything runs in subprocesses with RUSTICL_ENABLE=llvmpipe (the ICD reads it once, when a
process first lists platforms). What it asserts:
* REFERENCE_SUBSET, a CI-sized list of every kernel file's reference tests (the scalar shape,
  QUIETEN_VECTOR_WIDTH=1, and builds of 1 or 2 lanes), passes with QUIETEN_DEVICE=rusticl;
  DENORMAL_CASES, the stability tests on values near and below FLT_MIN (every parameter), pass
  there too, on a device that flushes denormals (CL_FP_DENORM unset; issue 29, item 2);
* a whole denoise of a Cycles-layout synthetic shot with every layer (guides, light AOVs),
  scalar shape on rusticl, matches PoCL within the GPU tolerance of docs/gpu.md: relative to max(|PoCL|, 1e-3), at
  most 1e-3 at the 99.9th percentile and 1e-2 anywhere, finite everywhere (measured 2026-12-24:
  6e-6 at worst; before stage 4 ran its passes there, 190 %);
* the defect behind that: llvmpipe (Mesa 22.3) ends a work-item's loops after 65535 iterations
  of all its loops together, silently (gallivm's loop limiter). A 10-line reproducer is kept,
  expected to fail on the Mesa versions known to have it; quieten.device.loop_limit marks the
  device, and stage 4 runs its three passes there in place of nlm_tile (~10^5 iterations a
  work-item), which changes nothing on other devices.
Cost: rusticl's first compiles dominate (pyopencl's binary cache and Mesa's shader cache keep them):
with both caches empty 3.0 min of CPU (10 min wall at load 6 on 2 cores, 2026-12-24); warm, ~20 s."""
import json
import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ICD = Path("/etc/OpenCL/vendors/rusticl.icd")
pytestmark = pytest.mark.skipif(not ICD.is_file(), reason=(
    "rusticl not installed (apt-get install mesa-opencl-icd; scripts/bootstrap.sh test does it "
    "as root)"))

# Every kernel file's tests against its float64 reference (or, for stages 2b and 3, a 2-lane
# build against the scalar one, which tests/test_acceptance.py and test_temporal_blend.py hold
# to the reference), a few cases each, run in the scalar shape (QUIETEN_VECTOR_WIDTH=1, what
# GPUs run) and builds of 1 or 2 lanes only: rusticl's compiles grow fast with the lanes (stage
# 4's passes: 2 s at 1 lane, 20 s at 4; a 16-lane stage 2b over 10 minutes)
REFERENCE_SUBSET = (
    "tests/test_backward_vectors.py::test_random_vs_reference[1.7-shape3]",
    "tests/test_backward_vectors.py::test_identifiers_vs_reference[distance]",
    "tests/test_backward_vectors.py::test_adversarial_vectors",
    "tests/test_temporal_gather.py::test_random_vs_reference[distance-True-1]",
    "tests/test_temporal_gather.py::test_random_vs_reference[exact-False-1]",
    "tests/test_temporal_gather.py::test_adversarial",
    "tests/test_acceptance.py::test_vector_widths_and_row_tails[2-17]",
    "tests/test_temporal_blend.py::test_vector_widths_and_row_tails[std-2-17]",
    "tests/test_temporal_blend.py::test_vector_widths_and_row_tails[mad-2-17]",
    "tests/test_nlm_filter.py::test_kernel_matches_reference_random[kw0-1]",
    "tests/test_nlm_filter.py::test_kernel_matches_reference_with_guides[1]",
    "tests/test_nlm_filter.py::test_kernel_matches_reference_extreme_guides[huge-1]",
    "tests/test_spatial_filter.py::test_normal_mode_random[kw6-shape0-7]",
    "tests/test_spatial_filter.py::test_vector_widths_odd_widths[kw0-1-17]",
)
# tiny values on a device that flushes denormals (issue 29, item 2): each node id's every
# parameter (any_device: as it is and with -cl-denorms-are-zero) must pass
DENORMAL_CASES = (
    "tests/test_temporal_blend.py::test_tiny_values_do_not_collapse_to_the_median",
)
P999_REL, MAX_REL, FLOOR = 1e-3, 1e-2, 1e-3   # docs/gpu.md, "Tolerance between implementations"
LIGHT_AOVS = ("ViewLayer.Diffuse Direct", "ViewLayer.Diffuse Indirect", "ViewLayer.Glossy Direct",
              "ViewLayer.Glossy Indirect")
# Mesa versions whose llvmpipe is known to stop loops at 65535 iterations (Debian 12's)
LOOP_LIMIT_MESA = ((22, 3, 6),)


def _env(**extra) -> dict:
    """rusticl's llvmpipe listed; the scalar shape (GPUs' shape; rusticl's 4-lane builds take
    ~10x as long to compile, and PoCL and Oclgrind run the lane builds)."""
    return dict(os.environ, RUSTICL_ENABLE="llvmpipe", QUIETEN_VECTOR_WIDTH="1", **extra)


@pytest.fixture(scope="module")
def rusticl() -> dict:
    """The rusticl llvmpipe device's facts, from a process that sees it (skip where none)."""
    code = textwrap.dedent("""
        import json, pyopencl as cl
        out = [dict(platform=p.name, name=d.name, driver=d.driver_version,
                    denorm=bool(d.single_fp_config & cl.device_fp_config.DENORM))
               for p in cl.get_platforms() for d in p.get_devices()
               if "rusticl" in p.name.lower() and "llvmpipe" in d.name.lower()]
        print(json.dumps(out))""")
    p = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True)
    found = json.loads(p.stdout.strip().splitlines()[-1]) if p.returncode == 0 and p.stdout.strip() else []
    if not found:
        pytest.skip(f"rusticl lists no llvmpipe device with RUSTICL_ENABLE=llvmpipe: {p.stderr[-300:]}")
    return found[0]


def _mesa_version(driver: str) -> tuple[int, ...]:
    return tuple(int(v) for v in driver.split("-")[0].split(".")[:3] if v.isdigit())


@pytest.fixture(scope="module")
def reference_results(rusticl, tmp_path_factory) -> tuple[dict, str]:
    """({node id: passed / failed / skipped}, the run's output) of REFERENCE_SUBSET and
    DENORMAL_CASES, run on rusticl in one process (the builds shared)."""
    xml = tmp_path_factory.mktemp("rusticl") / "junit.xml"
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        f"--junitxml={xml}", *REFERENCE_SUBSET, *DENORMAL_CASES], cwd=ROOT,
                       env=_env(QUIETEN_DEVICE="rusticl"), capture_output=True, text=True,
                       timeout=900)
    log = p.stdout[-4000:] + p.stderr[-2000:]
    assert xml.is_file(), log
    out = {}
    for case in ET.parse(xml).getroot().iter("testcase"):
        kinds = {child.tag for child in case}
        node = f"{case.get('classname').replace('.', '/')}.py::{case.get('name')}"
        out[node] = ("failed" if kinds & {"failure", "error"} else
                     "skipped" if "skipped" in kinds else "passed")
    return out, log


def test_every_kernels_reference_subset_passes_on_rusticl(reference_results):
    res, log = reference_results
    missing = [i for i in REFERENCE_SUBSET if i not in res]
    assert not missing, (f"not collected: {missing}", log)
    bad = {i: res[i] for i in REFERENCE_SUBSET if res[i] != "passed"}
    assert not bad, (bad, log)


def test_denormal_cases_pass_on_rusticl(rusticl, reference_results):
    res, log = reference_results
    assert not rusticl["denorm"]            # llvmpipe flushes: what these cases are about
    for case in DENORMAL_CASES:              # a parametrised test's node ids end in [...]
        got = {n: r for n, r in res.items() if n == case or n.startswith(case + "[")}
        assert got and all(r == "passed" for r in got.values()), (case, got, log)


def _denoise(shot: Path, out: Path, device: str, env: dict) -> None:
    args = [sys.executable, "-m", "quieten", "denoise", str(shot), "-o", str(out / "f.####.exr"),
            "--device", device]
    for aov in LIGHT_AOVS:
        args += ["--light-aov", aov]
    p = subprocess.run(args, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]


def test_pipeline_matches_pocl_within_the_gpu_tolerance(rusticl, tmp_path):
    from quieten import exr
    from quieten.synthetic import make_shot
    shot = make_shot(24, 16, 3, camera="pan", seed=1)
    src = shot.write(tmp_path / "in", layout="cycles", reference=False, truth=False,
                     guides=True, light_aovs=True)["noisy"]
    _denoise(src, tmp_path / "pocl", "pocl", _env())
    _denoise(src, tmp_path / "rusticl", "rusticl", _env())
    layers = set()
    for n in (1, 2, 3):
        a = exr.read_exr(tmp_path / "rusticl" / f"f.{n:04d}.exr")
        b = exr.read_exr(tmp_path / "pocl" / f"f.{n:04d}.exr")
        assert a.layers().keys() == b.layers().keys()
        for layer, chans in b.layers().items():
            x = a.get_channels(chans).astype(np.float64)
            y = b.get_channels(chans).astype(np.float64)
            assert np.isfinite(x).all() and np.isfinite(y).all(), (n, layer)
            rel = np.abs(x - y) / np.maximum(np.abs(y), FLOOR)
            assert np.percentile(rel, 99.9) <= P999_REL and rel.max() <= MAX_REL, (n, layer, rel.max())
            if rel.max() > 0:
                layers.add(layer)
    # the denoised layers differ in rounding only; the beauty and every light AOV were denoised
    assert {"ViewLayer.Combined", *LIGHT_AOVS} <= layers


LOOP_KERNEL = """
__kernel void count(__global const float *in, __global float *out, const int n)
{
    float s = 0.0f;
    for (int i = 0; i < n; ++i) s += in[i & 255];   /* a load per iteration: no closed form */
    out[get_global_id(0)] = s;
}
"""


def test_reproducer_llvmpipe_stops_loops_at_65535_iterations(rusticl, request):
    if _mesa_version(rusticl["driver"]) in LOOP_LIMIT_MESA:
        request.applymarker(pytest.mark.xfail(
            reason=f"Mesa {rusticl['driver']}'s llvmpipe ends a work-item's loops after 65535 "
                   "iterations (quieten.device.loop_limit: stage 4 runs its passes there)",
            strict=True))
    code = textwrap.dedent(f"""
        import numpy as np, pyopencl as cl
        dev = [d for p in cl.get_platforms() if "rusticl" in p.name.lower()
               for d in p.get_devices() if "llvmpipe" in d.name.lower()][0]
        ctx = cl.Context([dev]); q = cl.CommandQueue(ctx)
        k = cl.Kernel(cl.Program(ctx, {LOOP_KERNEL!r}).build(), "count")
        mf = cl.mem_flags
        src = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ones(256, np.float32))
        out = cl.Buffer(ctx, mf.READ_WRITE, 16); r = np.empty(4, np.float32)
        for n in (1000, 70000):
            k(q, (4,), None, src, out, np.int32(n)); cl.enqueue_copy(q, r, out)
            print(n, int(r.min()), int(r.max()))""")
    p = subprocess.run([sys.executable, "-c", code], env=_env(), capture_output=True, text=True)
    assert p.returncode == 0, p.stderr[-2000:]
    got = {int(a): (int(lo), int(hi)) for a, lo, hi in (ln.split() for ln in p.stdout.split("\n") if ln)}
    assert got[1000] == (1000, 1000)          # short loops are right
    assert got[70000] == (70000, 70000), got  # Mesa 22.3.6: 65535


def test_device_check_compares_rusticl_with_pocl(rusticl, tmp_path):
    # scripts/device_check.py, the GPU check, runs every stage on rusticl too (--compare's
    # default where it is installed) and compares each output with PoCL's
    p = subprocess.run([sys.executable, str(ROOT / "scripts" / "device_check.py"), "--fast",
                        "--no-tests", "--sizes", "tiny", "--out", str(tmp_path)], env=_env(),
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads((tmp_path / "device_check.json").read_text())
    (who, rows), = rep["compared"].items()
    assert "rusticl" in who and "llvmpipe" in who and set(rows) == {"tiny"}
    ag = rows["tiny"]["agreement"]
    assert set(ag) == set(rep["stages"]) and "nlm_filter" in ag
    for s, d in ag.items():   # one stage at a time, the same inputs: rounding only
        assert d["same_non_finite"] and d["max_rel"] <= 1e-5, (s, d)
    assert f"| {who.split(' (')[0]} | tiny | nlm_filter |" in (tmp_path / "device_check.md").read_text()
