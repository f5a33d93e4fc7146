#!/usr/bin/env python3
"""One command for a GPU machine: make quieten importable, find the vendor's OpenCL, list the
devices, run the device tests on the GPU, time every stage at 1080p and 4K against PoCL on the
same machine, and write the figures (JSON + a markdown block for docs/benchmarks.md).

    # here (network): the wheels the GPU machine needs (Python 3.12, manylinux, x86-64)
    python scripts/device_check.py --prepare-wheels .device-wheels [--with-pocl]
    # there (no network), from the checkout, in one go (< 5 minutes):
    python3 scripts/device_check.py --wheels .device-wheels --out device-check
    # a fast run on any machine (tiny sizes, one test file; what tests/test_device_check.py runs)
    python scripts/device_check.py --fast --out /tmp/dc

Steps (each recorded in the JSON, a failed step does not stop the later ones):
1. imports: with --wheels, pyopencl, OpenEXR, fileseq, numpy and pytest are installed from the
   folder (pip --no-index --target, or plain unzip where pip is missing) into a private
   folder, quieten is linked there from this checkout, and the script re-runs itself with it.
2. OpenCL: the ICD files of /etc/OpenCL/vendors are kept; where no GPU platform shows and an
   NVIDIA driver is installed, its libnvidia-opencl.so* is looked for under the driver's
   folders (ldconfig's cache, /usr/lib*, /usr/local/nvidia, /run/nvidia/driver) and an ICD file
   naming it is written to a private vendors folder that OCL_ICD_VENDORS points at (pyopencl's
   wheel carries its own ICD loader, which reads it); PoCL from the wheels joins it.
3. devices: every device with its shape (quieten devices).
4. tests: the device-relevant test files with QUIETEN_DEVICE set to the GPU.
5. timings: stage 1 (backward vectors), 2 (gather), 2b (sample weights), 3 (blend) and 4
   (Goddard's spatial filter, and the default NLM filter) on synthetic inputs (radius 2: 5 frames, 3 channels, Pref, 7x7 window),
   each stage timed by wall clock around its enqueue and a queue.finish (median of --reps
   after one warm-up), on the GPU and on PoCL, same inputs, same process.
6. agreement: the largest difference of each stage's output between the GPU and PoCL, and the
   accuracy of exp / native_exp / half_exp on each device (scripts/peak.py's probe); every
   --compare device (default: rusticl's llvmpipe where installed) runs the same stages once
   and is compared with PoCL the same way.
Exit status 0 when every step ran and the tests passed, 1 otherwise, 2 for bad options.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WHEEL_PACKAGES = ["pyopencl", "OpenEXR", "fileseq", "numpy", "pytest", "platformdirs"]
POCL_WHEEL = "pocl-binary-distribution"
ENV_CHILD = "QUIETEN_DEVICE_CHECK_CHILD"
DEVICE_TESTS = ["tests/test_device.py", "tests/test_device_shape.py",
                "tests/test_backward_vectors.py", "tests/test_temporal_gather.py",
                "tests/test_acceptance.py", "tests/test_temporal_blend.py",
                "tests/test_spatial_filter.py", "tests/test_pipeline.py"]
FAST_TESTS = ["tests/test_device.py"]
SIZES = {"1080p": (1920, 1080), "4K": (3840, 2160)}
FAST_SIZES = {"tiny": (64, 36), "small": (128, 72)}
STAGES = ("backward_vectors", "temporal_gather", "acceptance", "temporal_blend",
          "spatial_filter", "nlm_filter")
# --compare's default: Mesa's rusticl on llvmpipe where it is installed (a third compiler path,
# SPIR-V to NIR; docs/gpu.md), listed once RUSTICL_ENABLE names it
COMPARE_DEFAULT = "rusticl"
NVIDIA_DIRS = ["/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/usr/lib", "/usr/local/nvidia/lib64",
               "/usr/local/nvidia/lib", "/run/nvidia/driver/usr/lib/x86_64-linux-gnu",
               "/run/nvidia/driver/usr/lib64", "/usr/lib/x86_64-linux-gnu/nvidia/current",
               "/usr/local/cuda/lib64", "/usr/local/cuda/compat", "/opt/nvidia"]


def say(*a):
    print("[device_check]", *a, file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------- 0. wheels
def prepare_wheels(dest: Path, with_pocl: bool) -> int:
    """Download the cp312 manylinux x86-64 wheels the GPU machine needs (run where there is
    network)."""
    dest.mkdir(parents=True, exist_ok=True)
    base = [sys.executable, "-m", "pip", "download", "--python-version", "3.12",
            "--only-binary=:all:", "--implementation", "cp", "--abi", "cp312",
            "--platform", "manylinux_2_28_x86_64", "--platform", "manylinux_2_27_x86_64",
            "--platform", "manylinux_2_17_x86_64", "--platform", "manylinux2014_x86_64",
            "-d", str(dest)]
    pkgs = WHEEL_PACKAGES + ([POCL_WHEEL] if with_pocl else [])
    r = subprocess.run(base + pkgs)
    if r.returncode:
        say("pip download failed")
        return 1
    total = sum(p.stat().st_size for p in dest.glob("*.whl"))
    say(f"{len(list(dest.glob('*.whl')))} wheels, {total / 2 ** 20:.1f} MiB in {dest}")
    return 0


def install_wheels(wheels: Path, site: Path) -> list[str]:
    """Install every wheel of ``wheels`` into ``site`` without network; link quieten there."""
    notes = []
    site.mkdir(parents=True, exist_ok=True)
    whls = sorted(wheels.glob("*.whl"))
    if not whls:
        raise SystemExit(f"device_check: no wheels in {wheels}")
    r = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-index",
                        "--no-deps", "--target", str(site)] + [str(w) for w in whls],
                       capture_output=True, text=True)
    if r.returncode == 0:
        notes.append(f"pip installed {len(whls)} wheels into {site}")
    else:  # no pip on the machine: a wheel is a zip of site-packages
        for w in whls:
            with zipfile.ZipFile(w) as z:
                z.extractall(site)
        notes.append(f"unzipped {len(whls)} wheels into {site} (pip: {r.stderr.strip()[-200:]})")
    link = site / "quieten"
    if link.is_symlink() or link.exists():
        if link.is_symlink():
            link.unlink()
        else:
            shutil.rmtree(link)
    link.symlink_to(ROOT / "host", target_is_directory=True)  # kernels: ROOT/kernels (sibling)
    return notes


# ------------------------------------------------------------------------------- 2. OpenCL
def _icd_dirs() -> list[Path]:
    """The system's ICD folders ($QUIETEN_ICD_DIRS, colon-separated, replaces them: tests)."""
    env = os.environ.get("QUIETEN_ICD_DIRS")
    return [Path(d) for d in env.split(os.pathsep)] if env else [Path("/etc/OpenCL/vendors")]


def find_nvidia_opencl() -> str | None:
    """Absolute path of the NVIDIA driver's OpenCL library, or None. $QUIETEN_NVIDIA_DIRS
    (colon-separated) replaces the search (ldconfig, the driver folders): tests."""
    env = os.environ.get("QUIETEN_NVIDIA_DIRS")
    if env:
        for d in env.split(os.pathsep):
            hits = sorted(glob.glob(os.path.join(d, "libnvidia-opencl.so*")))
            if hits:
                return max(hits, key=len)  # the fully versioned name
        return None
    try:
        out = subprocess.run(["ldconfig", "-p"], capture_output=True, text=True).stdout
        for ln in out.splitlines():
            if "libnvidia-opencl.so" in ln and "=>" in ln:
                path = ln.split("=>", 1)[1].strip()
                if os.path.exists(path):
                    return path
    except OSError:
        pass
    for d in NVIDIA_DIRS:
        hits = sorted(glob.glob(os.path.join(d, "libnvidia-opencl.so*")))
        if hits:
            return max(hits, key=len)  # the fully versioned name
    for pat in ("/usr/lib*/*/libnvidia-opencl.so*", "/usr/lib*/*/*/libnvidia-opencl.so*",
                "/usr/local/*/lib*/libnvidia-opencl.so*"):  # two levels, never a whole tree
        hits = sorted(glob.glob(pat))
        if hits:
            return hits[0]
    return None


def setup_vendors(site: Path | None, work: Path) -> dict:
    """Build a private vendors folder (system ICDs, NVIDIA's library, PoCL from the wheels)
    and point OCL_ICD_VENDORS at it when it adds anything to what the system offers."""
    info = {"system_icds": [], "nvidia_library": None, "pocl_library": None, "vendors_dir": None}
    vend = work / "vendors"
    vend.mkdir(parents=True, exist_ok=True)
    added = False
    for d in _icd_dirs():
        for icd in sorted(d.glob("*.icd")) if d.is_dir() else []:
            shutil.copy(icd, vend / icd.name)
            info["system_icds"].append(f"{icd.name}: {icd.read_text().strip()}")
    nv = find_nvidia_opencl()
    if nv and not any("nvidia" in s.lower() for s in info["system_icds"]):
        (vend / "quieten-nvidia.icd").write_text(nv + "\n")
        added = True
    info["nvidia_library"] = nv
    if site is not None:
        libs = sorted(glob.glob(str(site / "*" / "libpocl.so*")) +
                      glob.glob(str(site / "*" / "*" / "libpocl.so*")))
        if libs and not any("pocl" in s.lower() for s in info["system_icds"]):
            (vend / "quieten-pocl.icd").write_text(libs[0] + "\n")
            info["pocl_library"] = libs[0]
            added = True
    if added or site is not None:
        os.environ["OCL_ICD_VENDORS"] = str(vend)
        info["vendors_dir"] = str(vend)
    return info


# ------------------------------------------------------------------------------- 5. stages
def _inputs(H: int, W: int, seed: int = 0):
    """Synthetic window: 5 frames drifting (0.7, 0.3) px per frame with noise, Pref that follows
    the motion, every vector valid."""
    import numpy as np
    rng = np.random.default_rng(seed)
    S, C, R = 5, 3, 2
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    base = (0.5 + 0.4 * np.sin(xs / 7.0) * np.cos(ys / 11.0)).astype(np.float32)
    values = np.empty((S, C, H, W), np.float32)
    ident = np.empty((S, 3, H, W), np.float32)
    for s in range(S):
        k = s - R
        for c in range(C):
            values[s, c] = base * (1 + 0.2 * c) * rng.lognormal(0, 0.4, (H, W)).astype(np.float32)
        ident[s, 0] = (xs - 0.7 * k) * 0.01
        ident[s, 1] = (ys - 0.3 * k) * 0.01
        ident[s, 2] = 1.0
    fwd = np.empty((S, 2, H, W), np.float32)
    fwd[:, 0] = 0.7 + rng.normal(0, 0.05, (S, H, W))
    fwd[:, 1] = 0.3 + rng.normal(0, 0.05, (S, H, W))
    bwd = -fwd
    ones = np.ones((S, H, W), np.uint8)
    return dict(values=values, ident=ident, fwd=fwd, bwd=bwd, fv=ones, bv=ones, S=S, C=C, R=R)


def run_stages(dev, H: int, W: int, reps: int, inputs=None) -> dict:
    """Per-stage wall-clock seconds (median of reps after a warm-up) and the outputs."""
    import numpy as np
    from quieten.stages.backward_vectors import BackwardVectors
    from quieten.stages.acceptance import Acceptance
    from quieten.stages.nlm_filter import NLMFilter
    from quieten.stages.spatial_filter import SpatialFilter
    from quieten.stages.temporal_blend import TemporalBlend
    from quieten.stages.temporal_gather import TemporalGather
    x = inputs or _inputs(H, W)
    S, C, R, CI = x["S"], x["C"], x["R"], 3
    vw = dev.shape.vector_width
    q = dev.queue
    up = dev.to_device
    b = dict(values=up(x["values"]), ident=up(x["ident"]), fwd=up(x["fwd"]), bwd=up(x["bwd"]),
             fv=up(x["fv"]), bv=up(x["bv"]), slots=up(np.arange(S, dtype=np.int32)),
             fprev=up(x["fwd"][R - 1]), idprev=up(x["ident"][R - 1]), idcur=up(x["ident"][R]))
    px = H * W
    e = dev.empty
    o = dict(bwd=e(2 * px * 4), bvalid=e(px), samples=e(S * C * px * 4), valid=e(S * px),
             score=e(S * px * 4), weights=e(S * px * 4), centre=e(C * px * 4),
             noise=e(C * px * 4), conf=e(px * 4), blend=e(C * px * 4), stats=e(5 * C * px * 4),
             out=e(C * px * 4), nlm=e(C * px * 4))
    st = dict(backward_vectors=BackwardVectors(dev), temporal_gather=TemporalGather(dev),
              acceptance=Acceptance(dev, vector_width=vw),
              temporal_blend=TemporalBlend(dev, vector_width=vw),
              spatial_filter=SpatialFilter(dev, K=7, vector_width=vw, texture=3.0),
              nlm_filter=NLMFilter(dev, vector_width=vw))
    shape = (S, C, H, W)
    launch = {
        "backward_vectors": lambda: st["backward_vectors"].enqueue(
            b["fprev"], b["idprev"], b["idcur"], o["bwd"], o["bvalid"], H=H, W=W, CI=CI),
        "temporal_gather": lambda: st["temporal_gather"].enqueue(
            b["values"], b["slots"], b["fwd"], b["fv"], b["bwd"], b["bv"], b["ident"],
            o["samples"], o["valid"], S=S, C=C, H=H, W=W, CI=CI, score=o["score"]),
        "acceptance": lambda: st["acceptance"].enqueue(
            o["samples"], o["valid"], o["weights"], o["centre"], o["noise"], o["conf"], S=S, C=C,
            H=H, W=W, score=o["score"], ident=b["ident"], ident_slot=R, CI=CI),
        "temporal_blend": lambda: st["temporal_blend"].enqueue(
            o["samples"], o["valid"], o["blend"], o["stats"], shape, weights=o["weights"],
            centre=o["centre"], noise_var=o["noise"]),
        "spatial_filter": lambda: st["spatial_filter"].enqueue(
            o["samples"], o["valid"], o["stats"], o["blend"], o["out"], shape),
        "nlm_filter": lambda: st["nlm_filter"].enqueue(o["stats"], o["blend"], o["nlm"], (C, H, W)),
    }
    times = {s: [] for s in STAGES}
    gathered = None
    for rep in range(reps + 1):  # rep 0 builds and warms up
        for s in STAGES:
            q.finish()
            t0 = time.perf_counter()
            launch[s]()
            q.finish()
            if rep:
                times[s].append(time.perf_counter() - t0)
            if s == "temporal_gather" and gathered is None:  # before stage 2b rewrites valid
                gathered = dev.read(o["samples"], (S, C, H, W))
    res = {"seconds": {s: statistics.median(v) for s, v in times.items()}}
    res["seconds"]["total"] = sum(res["seconds"][s] for s in STAGES)
    res["outputs"] = {"backward_vectors": dev.read(o["bwd"], (2, H, W)),
                      "temporal_gather": gathered,
                      "temporal_blend": dev.read(o["blend"], (C, H, W)),
                      "spatial_filter": dev.read(o["out"], (C, H, W)),
                      "nlm_filter": dev.read(o["nlm"], (C, H, W)),
                      "acceptance": dev.read(o["weights"], (S, H, W))}
    return res


def max_diff(a, b) -> dict:
    import numpy as np
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    fin = np.isfinite(a64) & np.isfinite(b64)
    same_nonfinite = bool(np.array_equal(np.isfinite(a64), np.isfinite(b64)))
    d = np.abs(a64[fin] - b64[fin])
    rel = d / np.maximum(np.abs(b64[fin]), 1e-3)
    return {"max_abs": float(d.max()) if d.size else 0.0,
            "max_rel": float(rel.max()) if rel.size else 0.0,
            "same_non_finite": same_nonfinite}


# ------------------------------------------------------------------------------- the run
def pick_devices(args):
    from quieten.device import all_devices
    devs = all_devices()
    pocl = next((i for i, _ in devs if "portable computing language" in i.platform.lower()
                 or "pocl" in i.platform_version.lower()), None)
    if args.reference:
        from quieten.device import find_device
        pocl = find_device(args.reference)[0]
    if args.device:
        from quieten.device import find_device
        target = find_device(args.device)[0]
    else:
        target = next((i for i, _ in devs if i.type == "GPU"), None) or (pocl or devs[0][0])
    return devs, target, pocl


def compared_devices(args, devs, target, pocl) -> list:
    """The --compare devices (default: rusticl's llvmpipe where listed), less the two above."""
    from quieten.device import find_device
    specs = args.compare or [COMPARE_DEFAULT]
    out = []
    for spec in specs:
        if spec == "none":
            return []
        try:
            info = find_device(spec)[0]
        except Exception:
            if args.compare:   # asked for by name: an error; the default is optional
                raise
            continue
        if info.index not in {target.index, getattr(pocl, "index", None)} | {i.index for i in out}:
            out.append(info)
    return out


def _new_report(args) -> dict:
    return {"date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
            "host": platform.node(), "python": platform.python_version(),
            "cpu_count": os.cpu_count(), "mode": "fast" if args.fast else "full",
            "argv": getattr(args, "rep_argv", ""),
            "steps": {}, "notes": json.loads(os.environ.get("QUIETEN_DEVICE_CHECK_NOTES", "[]"))}


def _find_devices(args, rep: dict):
    """Steps imports and devices: (target, PoCL reference or None, the other implementations
    compared), or None when either failed (nothing else can run)."""
    try:
        import numpy as np
        import pyopencl as cl
        from quieten.version import __version__
        from quieten.device import choose_shape
        rep["versions"] = {"quieten": __version__,
                           "pyopencl": cl.VERSION_TEXT, "numpy": np.__version__}
        rep["steps"]["imports"] = "ok"
    except Exception as exc:  # nothing else can run
        rep["steps"]["imports"] = f"failed: {exc}"
        return None
    try:
        devs, target, pocl = pick_devices(args)
        rep["devices"] = [{"index": i.index, "describe": i.describe(),
                           "shape": choose_shape(i).describe(), "type": i.type}
                          for i, _ in devs]
        rep["target"] = target.describe()
        rep["reference"] = pocl.describe() if pocl else None
        extra = compared_devices(args, devs, target, pocl)
        rep["compared"] = {i.describe(): {} for i in extra}
        rep["steps"]["devices"] = "ok"
        for d in rep["devices"]:
            say(d["describe"]); say("    shape:", d["shape"])
    except Exception as exc:
        rep["steps"]["devices"] = f"failed: {exc}"
        return None
    return target, pocl, extra


def _run_tests(args, rep: dict, target) -> bool:
    """Step 4: the device tests on the target, in a pytest subprocess; True when they passed."""
    files = FAST_TESTS if args.fast else DEVICE_TESTS
    env = dict(os.environ, QUIETEN_DEVICE=str(target.index))
    t0 = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                            "-x", *files], cwd=ROOT, env=env, capture_output=True, text=True,
                           timeout=args.test_timeout)
    except subprocess.TimeoutExpired:
        rep["steps"]["tests"] = f"timed out after {args.test_timeout} s"
        return False
    tail = (r.stdout.strip().splitlines() or [""])[-1]
    rep["tests"] = {"files": files, "rc": r.returncode, "summary": tail,
                    "seconds": round(time.perf_counter() - t0, 1),
                    "device_index": target.index}
    if r.returncode:
        rep["tests"]["output_tail"] = r.stdout[-4000:] + r.stderr[-2000:]
    rep["steps"]["tests"] = "ok" if r.returncode == 0 else "failed"
    return r.returncode == 0


def _time_size(args, rep: dict, label: str, W: int, H: int, tdev, rdev, extra) -> None:
    """One size: the target's stage timings, PoCL's and their agreement, then each other
    implementation's one timed run against the reference."""
    from quieten.device import Device
    x = _inputs(H, W)
    t = run_stages(tdev, H, W, args.reps, x)
    row = {"target": t["seconds"]}
    if rdev is not None:
        # PoCL is the slow side (about 6 s per 1080p frame on 2 cores): at most two
        # timed runs after its warm-up, so that the check stays inside its budget
        r_reps = min(args.reps, 2)
        r = run_stages(rdev, H, W, r_reps, x)
        row["reference"] = r["seconds"]
        row["reference_reps"] = r_reps
        row["speedup"] = {s: r["seconds"][s] / max(t["seconds"][s], 1e-9)
                          for s in list(STAGES) + ["total"]}
        rep["agreement"][label] = {s: max_diff(t["outputs"][s], r["outputs"][s])
                                   for s in t["outputs"]}
    row["megapixels_per_s"] = (W * H / 1e6) / max(t["seconds"]["total"], 1e-9)
    rep["timings"][label] = row
    say(f"{label}: target {t['seconds']['total'] * 1e3:.1f} ms per frame"
        + (f", PoCL {row['reference']['total'] * 1e3:.1f} ms" if rdev else ""))
    # the other implementations: one timed run each, every stage against the reference
    for info in extra:
        c = run_stages(Device(str(info.index)), H, W, 1, x)
        rep["compared"][info.describe()][label] = {
            "seconds": c["seconds"],
            "agreement": ({s: max_diff(c["outputs"][s], r["outputs"][s]) for s in c["outputs"]}
                          if rdev is not None else {})}
        say(f"{label}: {info.name} {c['seconds']['total'] * 1e3:.1f} ms per frame")


def _time_stages(args, rep: dict, target, pocl, extra, t_start: float) -> bool:
    """Steps 5-6: stage timings and agreement at each size, inside the time budget; True
    when they ran."""
    from quieten.device import Device
    sizes = FAST_SIZES if args.fast else SIZES
    if args.sizes:
        sizes = {k: v for k, v in sizes.items() if k in args.sizes.split(",")}
    rep["sizes"] = {k: list(v) for k, v in sizes.items()}
    rep["stages"] = list(STAGES)
    rep["timings"] = {}
    rep["agreement"] = {}
    try:
        from peak import _exp_accuracy   # scripts/peak.py, beside this script
        tdev = Device(str(target.index))
        rdev = Device(str(pocl.index)) if pocl is not None else None
        rep["shapes"] = {"target": tdev.shape.describe(),
                         "reference": rdev.shape.describe() if rdev else None}
        rep["exp_accuracy"] = {"target": _exp_accuracy(tdev, n=1 << 16)}
        if rdev is not None:
            rep["exp_accuracy"]["reference"] = _exp_accuracy(rdev, n=1 << 16)
        for label, (W, H) in sizes.items():
            left = args.budget - (time.perf_counter() - t_start)
            if left < 20:
                rep["notes"].append(f"{label}: skipped, time budget spent")
                continue
            _time_size(args, rep, label, W, H, tdev, rdev, extra)
        rep["steps"]["timings"] = "ok"
    except Exception as exc:
        import traceback
        rep["steps"]["timings"] = f"failed: {exc}"
        rep["notes"].append(traceback.format_exc()[-2000:])
        return False
    return True


def child(args) -> int:
    t_start = time.perf_counter()
    # rusticl lists llvmpipe only when told to, and reads this once, when OpenCL first starts
    os.environ.setdefault("RUSTICL_ENABLE", "llvmpipe")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rep = _new_report(args)
    site = Path(args.site) if args.site else None
    rep["opencl"] = setup_vendors(site, out / "work")
    found = _find_devices(args, rep)
    if found is None:
        return _finish(rep, out, False, t_start)
    target, pocl, extra = found
    if target.type != "GPU":
        rep["notes"].append(f"no GPU among the devices: the target is {target.name} ({target.type})")
    ok = True
    if not args.no_tests:  # 4. tests on the target
        ok &= _run_tests(args, rep, target)
    ok &= _time_stages(args, rep, target, pocl, extra, t_start)
    return _finish(rep, out, ok, t_start)


def markdown(rep: dict) -> str:
    lines = [f"### Device check, {rep['date_utc']} UTC ({rep['mode']} mode)", "",
             f"Command: `python3 scripts/device_check.py {rep.get('argv', '')}` on {rep['host']} "
             f"({rep['cpu_count']} CPU cores, Python {rep['python']}).", "",
             f"- target: {rep.get('target')}", f"- reference: {rep.get('reference')}",
             f"- shapes: {rep.get('shapes')}"]
    if "tests" in rep:
        t = rep["tests"]
        lines.append(f"- tests on the target ({', '.join(t['files'])}): {t['summary']} "
                     f"({t['seconds']} s)")
    lines += ["", "| size | stage | target ms | PoCL ms | speed-up | max abs diff | max rel diff |",
              "|---|---|---|---|---|---|---|"]
    for label, row in rep.get("timings", {}).items():
        agree = rep.get("agreement", {}).get(label, {})
        for s in list(STAGES) + ["total"]:
            ref = row.get("reference", {}).get(s)
            ag = agree.get(s, {})
            lines.append(
                f"| {label} | {s} | {row['target'][s] * 1e3:.2f} | "
                + (f"{ref * 1e3:.2f}" if ref is not None else "-") + " | "
                + (f"{row['speedup'][s]:.1f}x" if ref is not None else "-") + " | "
                + (f"{ag['max_abs']:.2e}" if ag else "") + " | "
                + (f"{ag['max_rel']:.2e}" if ag else "") + " |")
    if rep.get("compared"):
        lines += ["", "Other implementations against the reference (one run each):", "",
                  "| device | size | stage | ms | max abs diff | max rel diff |", "|---|---|---|---|---|---|"]
        for who, rows in rep["compared"].items():
            for label, c in rows.items():
                for s in list(STAGES) + ["total"]:
                    ag = c["agreement"].get(s, {})
                    lines.append(f"| {who.split(' (')[0][:40]} | {label} | {s} | {c['seconds'][s] * 1e3:.2f} | "
                                 + (f"{ag['max_abs']:.2e} | {ag['max_rel']:.2e}" if ag else " | ") + " |")
    ea = rep.get("exp_accuracy", {})
    if ea:
        lines += ["", "exp accuracy (max relative error vs float64 on [-20, 20]): " + "; ".join(
            f"{who}: " + ", ".join(f"{fn} {v['max_rel']:.1e}" for fn, v in d.items()
                                  if isinstance(v, dict))
            for who, d in ea.items())]
    for n in rep.get("notes", []):
        if len(n) < 300:
            lines.append(f"- note: {n}")
    return "\n".join(lines) + "\n"


def _finish(rep, out: Path, ok: bool, t_start: float) -> int:
    rep["seconds"] = round(time.perf_counter() - t_start, 1)
    rep["ok"] = bool(ok)
    (out / "device_check.json").write_text(json.dumps(rep, indent=1, default=str))
    (out / "device_check.md").write_text(markdown(rep))
    say(f"wrote {out / 'device_check.json'} and {out / 'device_check.md'} "
        f"({rep['seconds']} s, {'ok' if ok else 'FAILED'})")
    return 0 if ok else 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--prepare-wheels", metavar="DIR", help="download the wheels (network) and stop")
    ap.add_argument("--with-pocl", action="store_true",
                    help="with --prepare-wheels: also PoCL's wheel (58 MiB) for machines without PoCL")
    ap.add_argument("--wheels", metavar="DIR", help="install quieten's dependencies from DIR")
    ap.add_argument("--out", default="device-check", help="folder for the JSON and markdown")
    ap.add_argument("--device", help="target device spec (default: the first GPU)")
    ap.add_argument("--reference", help="reference device spec (default: PoCL)")
    ap.add_argument("--compare", action="append", metavar="SPEC",
                    help="another device to run every stage on and compare with the reference, "
                         "repeatable; 'none': no other (default: rusticl's llvmpipe where "
                         "installed)")
    ap.add_argument("--fast", action="store_true", help="tiny sizes and one test file")
    ap.add_argument("--reps", type=int, default=None, help="timed runs per stage (default 5, fast 1)")
    ap.add_argument("--no-tests", action="store_true", help="skip the test step")
    ap.add_argument("--sizes", help=f"comma-separated subset of {', '.join(SIZES)} (default all)")
    ap.add_argument("--budget", type=float, default=270.0, help="seconds before sizes are skipped")
    ap.add_argument("--test-timeout", type=float, default=150.0)
    ap.add_argument("--find-opencl", metavar="DIR",
                    help="only find the vendors' OpenCL libraries, write the ICD folder in DIR, "
                         "print what was found as JSON and stop")
    ap.add_argument("--site", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.find_opencl:
        info = setup_vendors(None, Path(a.find_opencl))
        info["OCL_ICD_VENDORS"] = os.environ.get("OCL_ICD_VENDORS")
        print(json.dumps(info))
        return 0
    if a.reps is None:
        a.reps = 1 if a.fast else 5
    if a.reps < 1:
        print("device_check: --reps must be >= 1", file=sys.stderr)
        return 2
    if a.sizes and not set(a.sizes.split(",")) <= set(FAST_SIZES if a.fast else SIZES):
        print(f"device_check: --sizes {a.sizes!r}: choose from "
              f"{', '.join(FAST_SIZES if a.fast else SIZES)}", file=sys.stderr)
        return 2
    if a.prepare_wheels:
        return prepare_wheels(Path(a.prepare_wheels), a.with_pocl)
    if os.environ.get(ENV_CHILD) == "1" or not a.wheels:
        a.rep_argv = " ".join(x for x in argv if not x.startswith("--site"))
        return child(a)
    wheels = Path(a.wheels)
    if not wheels.is_dir():
        print(f"device_check: --wheels {wheels}: not a folder", file=sys.stderr)
        return 2
    site = Path(tempfile.gettempdir()) / "quieten-device-site"
    notes = install_wheels(wheels, site)
    env = dict(os.environ, **{ENV_CHILD: "1", "QUIETEN_DEVICE_CHECK_NOTES": json.dumps(notes)})
    env["PYTHONPATH"] = os.pathsep.join([str(site)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return subprocess.run([sys.executable, str(Path(__file__).resolve()), *argv,
                           f"--site={site}"], env=env).returncode


if __name__ == "__main__":
    sys.exit(main())
