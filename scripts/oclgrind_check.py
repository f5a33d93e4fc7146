#!/usr/bin/env python3
"""Run quieten under Oclgrind's checkers and fail on any report (docs/gpu.md).

    python scripts/oclgrind_check.py [--json FILE] [--only NAME ...] [--keep DIR]

Oclgrind (Debian package ``oclgrind``) is a second OpenCL implementation: a simulator that
presents one GPU-type device and checks every memory access. ``oclgrind CMD`` runs CMD with
its runtime preloaded, so the process sees only the platform "Oclgrind" (no ICD file is
needed). Each case below is a whole ``quieten denoise`` of a tiny synthetic shot run under
``oclgrind --check-api --data-races --uninitialized``, plus one case that runs the kernels the
pipeline does not (sanity.cl, peak.cl's exp probe) and the vector builds of stages 2b-4.

A report is any kernel error Oclgrind prints (uninitialised value, data race, invalid memory
access, out of bounds, a fatal plugin error) or any API error other than pyopencl's own probe:
pyopencl asks every device for CL_DEVICE_COMPUTE_CAPABILITY_MAJOR_NV (0x4000) when it builds a
program or makes a kernel, which a non-NVIDIA device answers with CL_INVALID_VALUE (benign: it
falls back). quieten's own device queries run first, between markers, and must raise none.

Each case's output is compared with the same run on the default OpenCL device (PoCL) in the
same process tree: the largest relative difference (|a - b| / max(|b|, 1e-3)) must be <= 1e-5.
Exit status 0 when every case is clean and agrees, 1 otherwise, 2 when Oclgrind is missing.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

AGREE_REL = 1e-5     # PoCL vs Oclgrind, relative to max(|PoCL|, AGREE_FLOOR)
AGREE_FLOOR = 1e-3
MARK_BEGIN = "@@quieten-device-queries-begin"
MARK_END = "@@quieten-device-queries-end"

# name -> (layout, make_shot kwargs, denoise args, band rows or None)
CYC = ["--pass", "ViewLayer.Combined", "--motion", "ViewLayer.Vector", "--motion-convention",
       "cycles"]
CASES = {
    # renderer's backward vectors, Pref rejection (distance), Pref as a stage 4 guide,
    # bilinear reads, the confidence AOV; every frame written, so the ends of the shot (absent
    # window slots) are run too
    "cycles-guides-bilinear-aov": ("cycles", dict(width=16, height=12, frames=3),
                                   CYC + ["--id", "ViewLayer.Pref", "--guide", "ViewLayer.Pref",
                                          "--read", "bilinear", "--confidence-aov",
                                          "--radius", "1"], None),
    # stage 1 derives backward vectors from forward ones; exact ids; the Goddard rules
    "forward-exact-reference": ("simple", dict(width=16, height=12, frames=3),
                                ["--motion", "motion", "--id", "id", "--id-mode", "exact",
                                 "--stats", "reference", "--radius", "1", "--frames", "2"], None),
    # bands (what --max-memory does to a larger frame): the rows per band forced down to the
    # smallest the halo allows, so that an 8x32 frame is processed in two overlapping bands
    "cycles-bands": ("cycles", dict(width=8, height=32, frames=3),
                     CYC + ["--id", "ViewLayer.Pref", "--radius", "1", "--window", "3",
                            "--search", "2", "--patch", "1", "--frames", "2"], "min"),
    # the first case in the CPU-like shape (16 lanes per work-item): Oclgrind runs the vector
    # builds too, and tests/test_oclgrind.py compares the two shapes' pixels (every frame
    # written in both: the guide bandwidths come from the first frame written)
    "cycles-vw16": ("cycles", dict(width=16, height=12, frames=3),
                    CYC + ["--id", "ViewLayer.Pref", "--guide", "ViewLayer.Pref", "--read",
                           "bilinear", "--confidence-aov", "--radius", "1",
                           "--vector-width", "16"], None),
    # a static shot: with rejection (ring vectors filled in) and without (samples copied)
    "static-reject": ("simple", dict(width=16, height=12, frames=3, camera="static"),
                      ["--id", "Pref", "--radius", "1", "--frames", "2"], None),
    "static-copy": ("simple", dict(width=16, height=12, frames=3, camera="static"),
                    ["--radius", "1", "--no-guides", "--frames", "2"], None),
}
KERNEL_CASE = "kernels"   # sanity.cl, peak.cl exp probe, the vector builds at each width
PEAK_CASE = "peak"        # peak.cl's throughput kernels: --check-api --data-races only
BUILDS_CASE = "builds"    # stage 1 with distance ids, stage 2 exact + bilinear
TILES_CASE = "stage4-tiles"   # stage 4's tile pass (the CPU devices' default) at each width
EXTRA_CASES = (KERNEL_CASE, PEAK_CASE, BUILDS_CASE, TILES_CASE)


# --------------------------------------------------------------------------- the driver side
def _driver(argv: list[str]) -> int:
    """Runs inside the checked process: quieten's own queries between markers, then the case."""
    band = None
    if argv and argv[0].startswith("--band-rows="):
        band = argv.pop(0).split("=", 1)[1]
    os.write(2, (MARK_BEGIN + "\n").encode())
    from quieten.device import Device, all_devices, choose_shape
    for info, _ in all_devices():
        choose_shape(info)
    dev = Device()
    os.write(2, (MARK_END + "\n").encode())
    if argv and argv[0] == KERNEL_CASE:
        return _kernels(dev)
    if argv and argv[0] == PEAK_CASE:
        return _peak(dev)
    if argv and argv[0] == BUILDS_CASE:
        return _builds(dev)
    if argv and argv[0] == TILES_CASE:
        return _tiles(dev)
    if band is not None:
        return _banded(argv)
    from quieten.cli import main
    return main(argv)


def _banded(argv: list[str]) -> int:
    """``quieten denoise`` in the smallest bands the halo allows (as a tight --max-memory
    would), through ShotDenoiser's band_rows option."""
    from quieten import args, cli, errors, exr
    from quieten.frames import FramePattern
    from quieten.shot import plan as qplan, ring, run

    def denoise(ns) -> int:
        settings = args.denoise_settings(ns)
        inp = FramePattern(settings.input)
        first = inp.path(inp.existing_frames()[0])
        plan = qplan.make_plan(settings, exr.read_exr(first), first)  # structure only
        halo = ring.band_halo(plan, 1.0)  # the synthetic pan: < 1 px per frame
        rows = min(plan.height - 1, 2 * halo + 1 + 2)
        result = run.ShotDenoiser(settings, band_rows=rows).run()
        return errors.EXIT_OK if result.complete else errors.EXIT_IO
    return args.run_command(argv, cli.build_parser, {"denoise": denoise})


def _kernels(dev) -> int:
    import numpy as np
    from quieten.device import self_test
    import peak   # scripts/peak.py, beside this script
    print("sanity:", self_test(dev))
    acc = peak._exp_accuracy(dev, n=256)
    print("exp probe:", json.dumps(acc))


    from quieten.stages.acceptance import Acceptance
    from quieten.stages.spatial_filter import SpatialFilter
    from quieten.stages.temporal_blend import TemporalBlend
    rng = np.random.default_rng(3)
    S, C, H, W = 3, 3, 5, 11  # W = 11: a partial last work-item at every width
    x = rng.lognormal(0, 1, (S, C, H, W)).astype(np.float32)
    x[0, 0, 1, 2] = np.nan
    valid = (rng.random((S, H, W)) > 0.2).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    kept = []   # each width's stages (and scratch buffers) held, as in _tiles: with stage 2b's
    # row planes, a freed scratch buffer re-used by the next width read as unwritten
    for vw in (1, 4, 16):
        kept.append((Acceptance(dev, vector_width=vw), TemporalBlend(dev, vector_width=vw),
                     SpatialFilter(dev, K=3, vector_width=vw)))
        acc, tb, sf = kept[-1]
        w = acc.run(x, valid)
        blend, stats = tb.run(x, valid)
        sf.run(x, valid, stats, blend)
        print(f"vector width {vw}: ok ({len(w)} outputs)")
    return 0


def _tiles(dev) -> int:
    """Stage 4's tile pass (CPU devices' default; Oclgrind is GPU-type, so asked for), in a
    process of its own: after the kernels case's stages 2b-4 in one process, Oclgrind reported
    reads of stage 4's freshly written work buffers as unwritten, in the passes and the tiles
    alike (the buffer bookkeeping of the builds case's note)."""
    import numpy as np
    rng = np.random.default_rng(3)
    C = 3
    # a frame wide enough for vectors whose taps lie on the row, guides with a NaN (the exact
    # rule's rerun). Widths 1, 2, 4, 8: at 16 lanes Oclgrind 21.10 reports the result of a two-vector
    # __builtin_shufflevector with indices past 15 as uninitialised (the row sums of nlm_tile and
    # of nlm_accumulate alike; a 5-line kernel on constant inputs shows it too: docs/gpu.md)
    from quieten.stages.nlm_filter import NLMFilter
    H, W = 6, 45
    b = rng.lognormal(0, 1, (C, H, W)).astype(np.float32)
    st = np.stack([np.full((C, H, W), 4.0, np.float32), b, 0.1 * b, b, 0.1 * b])
    g = rng.random((2, H, W)).astype(np.float32)
    g[1, 2, 20] = np.nan
    kept = []   # each width's buffers held: freed ones re-used read as unwritten again
    for vw in (1, 2, 4, 8):
        kept.append(NLMFilter(dev, search=2, patch=1, vector_width=vw, tiles=True))
        kept[-1].run(b, st, guides=g, guide_scale=np.ones(2, np.float32))
        print(f"stage 4 tiles, vector width {vw}: ok")
    return 0


def _builds(dev) -> int:
    """Stage 1 with distance identifiers and stage 2 with exact ids read bilinearly: builds
    the denoise cases leave out. Its own process: run before the stage 2b-4 calls of
    _kernels in one process, Oclgrind reported stage 2b's reads of its own scratch buffers
    as unwritten, which the whole denoises (stage 1 then 2b in one process) do not show."""
    import numpy as np
    # stage 1 and stage 2 in the builds the denoise cases leave out: stage 1 with distance
    # identifiers, stage 2 with exact ids read bilinearly
    from quieten.stages.backward_vectors import BackwardVectors
    from quieten.stages.temporal_gather import GatherOptions, TemporalGather
    H, W = 6, 9
    fw = np.full((2, H, W), 0.6, np.float32)
    fw[0, 2, 3] = np.nan
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float32)
    pref = np.stack([xs * 0.01, ys * 0.01, np.ones_like(xs)]).astype(np.float32)
    BackwardVectors(dev).run(fw, pref, pref + 0.006)
    S = 5
    vals = np.random.default_rng(5).random((S, 2, H, W)).astype(np.float32)
    vec = np.full((S, 2, H, W), 0.4, np.float32)
    ok = np.ones((S, H, W), np.uint8)
    ids = np.zeros((S, 1, H, W), np.float32)
    ids[:, :, :, 5:] = 2.0
    ids[3, :, :, 2:4] = 2.0                         # hidden at t+1: chains carried past it
    TemporalGather(dev, GatherOptions(bilinear=True, ident_mode="exact", hidden=1)).run(
        vals, [False, True, True, True, True], vec, ok, -vec, ok, ids, return_score=True)
    print("stage 1 (distance), stage 2 (exact, bilinear, --hidden-frames 1): ok")
    return 0


def _peak(dev) -> int:
    """peak.cl's throughput kernels (scripts/peak.py), a few items and iterations each. Run
    without --uninitialized: Oclgrind 21.10's plugin crashes (a segfault) on fma_peak,
    exp_peak and read_mem, which keep vectors in private arrays (docs/gpu.md)."""
    import numpy as np
    import peak   # scripts/peak.py, beside this script
    import pyopencl as cl
    n = 16  # peak.cl's throughput kernels, a few items and iterations each
    out = dev.empty(4 * n)
    for defs in ({}, {"WG_BARRIER": 1}):
        prog = peak._program(dev, {"VW": 4, "CHAINS": 2, **defs})
        cl.Kernel(prog, "fma_peak")(dev.queue, (n,), (4,), out, np.float32(0.999),
                                    np.float32(1e-3), np.int32(3))
        cl.Kernel(prog, "exp_peak")(dev.queue, (n,), (4,), out, np.int32(3))
    for mw, strided in ((4, 0), (16, 1)):
        prog = peak._program(dev, {"MW": mw, "STRIDED": strided})
        src = dev.to_device(np.ones(n * 4 * mw, np.float32))
        dst = dev.empty(n * 4 * mw * 4)
        cl.Kernel(prog, "copy_mem")(dev.queue, (n,), None, src, dst)
        cl.Kernel(prog, "read_mem")(dev.queue, (n,), None, src, out, np.int32(4))
    dev.queue.finish()
    print("peak kernels: ok", dev.read(out, n)[:2])
    return 0


# --------------------------------------------------------------------------- the check side
_KERNEL_ERR = re.compile(r"^(Uninitialized value|Controlflow depends on uninitialized|"
                         r"Invalid (read|write)|Read-write data race|Write-write data race|"
                         r"Data race|.*out of bounds|OCLGRIND FATAL ERROR|Work item needed|"
                         r"Uniform|Unsupported|Barrier divergence|Division by zero|"
                         r"Work-group divergence)", re.I)


def parse_log(text: str) -> dict:
    """Oclgrind's stderr -> counts: kernel reports, pyopencl's probes, other API errors."""
    lines = text.splitlines()
    out = {"kernel_reports": 0, "kernel_report_kinds": {}, "api_errors_quieten": 0,
           "api_errors_pyopencl_probe": 0, "api_errors_other": 0, "examples": []}
    in_queries = False
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith(MARK_BEGIN):
            in_queries = True
        elif ln.startswith(MARK_END):
            in_queries = False
        elif ln.startswith("Oclgrind - OpenCL runtime error detected"):
            block = "\n".join(lines[i:i + 4])
            probe = "clGetDeviceInfo" in block and "CL_INVALID_VALUE" in block \
                and "param_name" in block
            if in_queries:
                out["api_errors_quieten"] += 1
            elif probe:
                out["api_errors_pyopencl_probe"] += 1
            else:
                out["api_errors_other"] += 1
            if in_queries or not probe:
                out["examples"].append(block)
        elif _KERNEL_ERR.match(ln.strip()):
            kind = re.sub(r"0x[0-9a-f]+", "ADDR", ln.strip())
            out["kernel_reports"] += 1
            out["kernel_report_kinds"][kind] = out["kernel_report_kinds"].get(kind, 0) + 1
            if len(out["examples"]) < 6:
                out["examples"].append("\n".join(lines[i:i + 7]))
        i += 1
    out["clean"] = (out["kernel_reports"] == 0 and out["api_errors_quieten"] == 0
                    and out["api_errors_other"] == 0)
    return out


def _make_shot(root: Path, layout: str, kw: dict) -> Path:
    from quieten.synthetic import make_shot
    kw = dict(kw)
    camera = kw.pop("camera", "pan")
    shot = make_shot(camera=camera, seed=1, **kw)
    return Path(shot.write(root, layout=layout, reference=False, truth=False)["noisy"])


def _max_rel_diff(a_dir: Path, b_dir: Path) -> float:
    import numpy as np
    from quieten import exr
    worst = 0.0
    files = sorted(b_dir.glob("*.exr"))
    if not files:
        raise RuntimeError(f"no output in {b_dir}")
    for fb in files:
        fa = a_dir / fb.name
        ia, ib = exr.read_exr(fa), exr.read_exr(fb)
        for layer, chans in ib.layers().items():
            x = ia.get_channels(chans).astype(np.float64)
            y = ib.get_channels(chans).astype(np.float64)
            if not np.array_equal(np.isfinite(x), np.isfinite(y)):
                return float("inf")
            m = np.isfinite(y)
            if m.any():
                d = np.abs(x[m] - y[m]) / np.maximum(np.abs(y[m]), AGREE_FLOOR)
                worst = max(worst, float(d.max()))
    return worst


def run_case(name: str, root: Path, oclgrind: str, env: dict) -> dict:
    me = [sys.executable, str(Path(__file__).resolve()), "--driver"]
    res = {"case": name}
    t0 = time.perf_counter()
    if name in EXTRA_CASES:
        cmd = me + [name]
    else:
        layout, kw, args, band = CASES[name]
        shot = _make_shot(root / name / "in", layout, kw)
        res["shot"] = f"{kw['width']}x{kw['height']}, {kw['frames']} frames, {layout}"
        res["args"] = args
        cmd = me + ([f"--band-rows={band}"] if band else []) + ["denoise", str(shot)] + args
    out_og = root / name / "oclgrind"
    full = cmd + (["-o", str(out_og / "f.####.exr")] if name not in EXTRA_CASES else [])
    checks = ["--check-api", "--data-races"] + ([] if name == PEAK_CASE else ["--uninitialized"])
    res["checks"] = checks
    p = subprocess.run([oclgrind] + checks + full,
                       env=env, capture_output=True, text=True)
    res["seconds_oclgrind"] = round(time.perf_counter() - t0, 1)
    res["rc"] = p.returncode
    log = p.stdout + "\n" + p.stderr
    res.update(parse_log(log))
    res["banded"] = "processed in bands" in log
    res["device"] = next((ln.split("device ", 1)[1][:80] for ln in log.splitlines()
                          if " INFO: device [" in ln), None)
    if p.returncode != 0 or (name in CASES and CASES[name][3] and not res["banded"]):
        res["clean"] = False
        res["examples"].append(log[-3000:])
    if name not in EXTRA_CASES and p.returncode == 0:
        out_ref = root / name / "pocl"
        q = subprocess.run(cmd + ["-o", str(out_ref / "f.####.exr")], env=env,
                           capture_output=True, text=True)
        if q.returncode != 0:
            res["agree"] = False
            res["examples"].append(q.stderr[-2000:])
        else:
            res["max_rel_diff_vs_default_device"] = _max_rel_diff(out_og, out_ref)
            res["agree"] = res["max_rel_diff_vs_default_device"] <= AGREE_REL
    res["ok"] = res["clean"] and res.get("agree", True)
    return res


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--driver"]:
        return _driver(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", help="write the per-case results here")
    ap.add_argument("--only", nargs="*", help=f"cases to run (default all: "
                    f"{', '.join(list(CASES) + list(EXTRA_CASES))})")
    ap.add_argument("--keep", help="keep the shots and outputs in this folder")
    ap.add_argument("--parse", metavar="LOG", help="only classify the reports of an Oclgrind "
                    "log (a file) and print them as JSON")
    ap.add_argument("--describe", action="store_true",
                    help="print the cases, the agreement bound and the query markers as JSON")
    a = ap.parse_args(argv)
    if a.parse:
        print(json.dumps(parse_log(Path(a.parse).read_text(errors="replace"))))
        return 0
    if a.describe:
        print(json.dumps({"cases": list(CASES), "extra_cases": list(EXTRA_CASES),
                          "agree_rel": AGREE_REL, "mark_begin": MARK_BEGIN,
                          "mark_end": MARK_END}))
        return 0
    oclgrind = shutil.which("oclgrind")
    if not oclgrind:
        print("oclgrind_check: oclgrind not found (apt-get install oclgrind)", file=sys.stderr)
        return 2
    names = a.only or (list(CASES) + list(EXTRA_CASES))
    for n in names:
        if n not in CASES and n not in EXTRA_CASES:
            print(f"oclgrind_check: unknown case {n!r}", file=sys.stderr)
            return 2
    env = dict(os.environ)
    # a private kernel cache: binaries built for PoCL must not be offered to Oclgrind
    tmp = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="quieten-oclgrind-"))
    tmp.mkdir(parents=True, exist_ok=True)
    env.setdefault("QUIETEN_CACHE_DIR", str(tmp / "kernel-cache"))
    env.pop("QUIETEN_DEVICE", None)
    env.pop("QUIETEN_VECTOR_WIDTH", None)
    results = []
    try:
        for n in names:
            r = run_case(n, tmp, oclgrind, env)
            results.append(r)
            diff = r.get("max_rel_diff_vs_default_device")
            print(f"{n:28s} {'ok  ' if r['ok'] else 'FAIL'} {r['seconds_oclgrind']:6.1f} s  "
                  f"kernel reports {r['kernel_reports']}, quieten API errors "
                  f"{r['api_errors_quieten'] + r['api_errors_other']}, pyopencl probes "
                  f"{r['api_errors_pyopencl_probe']}"
                  + (f", max rel diff vs PoCL {diff:.2e}" if diff is not None else ""))
            if not r["ok"]:
                for ex in r["examples"][:4]:
                    print("    " + ex.replace("\n", "\n    "))
    finally:
        if not a.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
