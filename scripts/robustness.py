#!/usr/bin/env python
"""Worst error of every stage's kernel against its float64 reference over adversarial inputs.

    python scripts/robustness.py                     # prints the markdown table
    python scripts/robustness.py --write docs/robustness.md   # replaces the table there
    python scripts/robustness.py --safety [CASE ...] [--write docs/robustness.md]
                                          # only the data-safety table (issue 28), or some rows

Cases (each a small window, S = 5 unless stated): HDR samples 1e-30..1e6 in one window,
fireflies 1e4 x their neighbours, all-equal samples (zero variance), denormals, one valid sample
per pixel, very large windows and radii (S = 33, K = 31, stage 1 R = 16 on a zoom-out),
half-float input (values and vectors rounded to float16, 65504 included). Stage 1 gets the
case's analogue for vectors. Each stage is fed the same float32 input as its reference (stage 4
gets the device's stage 3 statistics), so every figure is that stage's own error.

Per cell: worst relative error |dev - ref| / |ref| over elements with |ref| >= FLT_MIN, worst
absolute error, and in brackets anything worse than rounding: non-finite outputs for finite
input (nf), mask elements that disagree (mask), outputs where only one side is finite (1side).

The data-safety table (``--safety``): one row per case of issue 28, each run as a user runs it
(the CLI in a subprocess, on a small synthetic shot in a temp folder): what was run, the exit
status, the wall time, and whether the input frames are byte-identical afterwards.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import update_docs  # scripts/ is on sys.path when run as a script

FLT_MIN = float(np.finfo(np.float32).tiny)
CASES = ["hdr", "firefly", "all_equal", "denormal", "one_valid", "large", "half", "huge",
         "huge_outlier"]
HUGE = (2.0 ** 127, 3e38, float(np.finfo(np.float32).max))   # 2^127 .. FLT_MAX (issue 28)


def case_values(name, rng, S=5, C=3, H=14, W=18):
    """(samples (S,C,H,W) float32, valid (S,H,W) uint8) for a stage 2-4 case."""
    if name == "large":
        S = 33
    v = (1.0 + 0.1 * rng.standard_normal((S, C, H, W))).astype(np.float32)
    m = np.ones((S, H, W), np.uint8)
    if name == "hdr":
        v = (10.0 ** rng.uniform(-30, 6, (S, C, H, W))).astype(np.float32)
    elif name == "firefly":
        v[rng.integers(0, S, (C, H, W)), np.arange(C)[:, None, None],
          np.arange(H)[None, :, None], np.arange(W)[None, None, :]] *= 1e4
    elif name == "all_equal":
        v[:] = np.float32(0.37)
    elif name == "denormal":
        v = (rng.uniform(1e-45, 2e-38, (S, C, H, W))).astype(np.float32)
    elif name == "one_valid":
        m[:] = 0
        m[S // 2] = 1
    elif name == "large":
        v = (10.0 ** rng.uniform(-2, 3, (S, C, H, W))).astype(np.float32)
    elif name == "half":
        v = (10.0 ** rng.uniform(-6, 4.8, (S, C, H, W)))
        v[:, :, 0, 0] = 65504.0
        v = v.astype(np.float16).astype(np.float32)
    elif name == "huge":
        v = np.asarray(HUGE)[rng.integers(0, 3, (S, C, H, W))] * rng.uniform(0.9, 1.0, (S, C, H, W))
        v = np.minimum(v, HUGE[2])
        v[:, :, :2] = np.asarray(HUGE)[rng.integers(0, 3, (S, C, 2, W))]
    elif name == "huge_outlier":
        v[rng.integers(0, S, (C, H, W)), np.arange(C)[:, None, None],
          np.arange(H)[None, :, None], np.arange(W)[None, None, :]] = HUGE[2]
    return np.ascontiguousarray(v), m


def case_vectors(name, rng, H=14, W=18):
    """(forward (2,H,W) float32, forward_valid (H,W) uint8 | None, stage 1 radius)."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    F = np.stack([0.61 + 0.3 * np.sin(yy / 3), -0.6912 + 0.2 * np.cos(xx / 4)])
    fv, radius = None, 1.0
    if name == "hdr":
        F = F * 10.0 ** rng.uniform(-30, 0, (2, H, W))
    elif name == "firefly":
        F[:, 5, 6] *= 1e4
    elif name == "all_equal":
        F[0], F[1] = 2.25, -1.5
    elif name == "denormal":
        F = rng.uniform(-2e-38, 2e-38, (2, H, W))
    elif name == "one_valid":
        fv = np.zeros((H, W), np.uint8)
        fv[7, 9] = 1
    elif name == "large":
        F = np.stack([W / 2 - xx, H / 2 - yy]) + rng.uniform(-0.4, 0.4, (2, H, W))
        radius = 16.0
    elif name == "half":
        F = (F * 37.3).astype(np.float16)
    elif name.startswith("huge"):
        F[:, 3, :5] = HUGE[2]      # beyond max_motion: dropped
    return np.ascontiguousarray(F, np.float32), fv, radius


class Cell:
    def __init__(self):
        self.rel = 0.0
        self.abs = 0.0
        self.flags = {}

    def add(self, dev, ref, *, finite_input=True):
        dev = np.asarray(dev, np.float64)
        ref = np.asarray(ref, np.float64)
        fd, fr = np.isfinite(dev), np.isfinite(ref)
        if finite_input and (~fd).any():
            self.flag("nf", int((~fd).sum()))
        if (fd != fr).any():
            self.flag("1side", int((fd != fr).sum()))
        both = fd & fr
        err = np.abs(dev - ref)[both]
        if err.size:
            self.abs = max(self.abs, float(err.max()))
            big = np.abs(ref[both]) >= FLT_MIN
            if big.any():
                self.rel = max(self.rel, float((err[big] / np.abs(ref[both][big])).max()))

    def mask(self, dev, ref):
        n = int((np.asarray(dev).astype(bool) != np.asarray(ref).astype(bool)).sum())
        if n:
            self.flag("mask", n)

    def flag(self, key, n):
        self.flags[key] = self.flags.get(key, 0) + n

    def text(self):
        extra = ", ".join(f"{k} {v}" for k, v in sorted(self.flags.items()))
        return f"{self.rel:.1e} / {self.abs:.1e}" + (f" [{extra}]" if extra else "")


STAGES = ["1 backward_vectors", "2 temporal_gather", "2b acceptance", "3 blend",
          "3 stats", "4 spatial_filter", "4 nlm_filter"]


def measure(device, name, seed=1):
    from quieten.reference.backward_vectors import backward_vectors as ref_bv
    from quieten.reference.acceptance import acceptance as ref_sw
    from quieten.reference.spatial_filter import spatial_filter as ref_sf
    from quieten.reference.temporal_blend import Stats, temporal_blend as ref_tb
    from quieten.reference.temporal_gather import temporal_gather as ref_tg
    from quieten.stages.backward_vectors import BackwardVectors
    from quieten.stages.acceptance import Acceptance
    from quieten.stages.spatial_filter import SpatialFilter
    from quieten.stages.temporal_blend import TemporalBlend
    from quieten.stages.temporal_gather import GatherOptions, TemporalGather
    rng = np.random.default_rng(seed)
    cells = {s: Cell() for s in STAGES}

    F, fv, radius = case_vectors(name, rng)
    st1 = BackwardVectors(device, {"radius": radius})
    b, v = st1.run(F, forward_valid_prev=fv)
    rb, rv = ref_bv(F, forward_valid_prev=fv, **st1.reference_kwargs())
    cells["1 backward_vectors"].add(b[:, (v > 0) & (rv > 0)], rb[:, (v > 0) & (rv > 0)])
    cells["1 backward_vectors"].mask(v, rv)

    samples, valid = case_values(name, rng)
    S, C, H, W = samples.shape
    # stage 2: the case's values traced along a gentle pan, every frame present
    fwd = np.repeat(case_vectors("all_equal", rng, H, W)[0][None] * 0.3, S, 0)
    ones = np.ones((S, H, W), np.uint8)
    tg = TemporalGather(device, GatherOptions(bilinear=True))
    present = np.ones(S, bool)
    gs, gv = tg.run(samples, present, fwd, ones, -fwd, ones, None)
    rs, rv2 = ref_tg(samples, present, fwd, ones, -fwd, ones, None, **tg.reference_kwargs())[:2]
    both = (gv > 0) & (rv2 > 0)
    cells["2 temporal_gather"].add(np.where(both[:, None], gs, 0), np.where(both[:, None], rs, 0))
    cells["2 temporal_gather"].mask(gv, rv2)

    sw = Acceptance(device)
    w, cen, nv, conf = sw.run(samples, valid)
    rw, rcen, rnv, rconf = ref_sw(samples, valid)
    for dv, rf in ((w, rw), (cen, rcen), (nv, rnv), (conf, rconf)):
        cells["2b acceptance"].add(dv, rf)

    tb = TemporalBlend(device)
    blend, stats = tb.run(samples, valid)
    rblend, rstats = ref_tb(samples, valid)
    cells["3 blend"].add(blend, rblend)
    for f in ("mean", "var", "min", "max"):
        cells["3 stats"].add(getattr(stats, f), getattr(rstats, f))
    cells["3 stats"].add(stats.count, rstats.count)

    K = 31 if name == "large" else 7
    sf = SpatialFilter(device, K=K)
    out = sf.run(samples, valid, stats, blend)
    st64 = Stats(*(np.asarray(f, np.float64) for f in stats))
    rout = ref_sf(samples, valid, st64, blend.astype(np.float64), K=K)
    cells["4 spatial_filter"].add(out, rout)

    # the default stage 4 (NLM) at its defaults (search 4), or search 8 (its largest) for the
    # large case, guided by two features made of the case's own blend (the same extremes in the
    # guides: their gradients, floors and differences)
    from quieten import guides as qguides
    from quieten.reference.nlm_filter import nlm_filter as ref_nlm
    from quieten.stages.nlm_filter import NLMFilter
    R = 8 if name == "large" else 4
    C = blend.shape[0]
    g = np.ascontiguousarray(np.concatenate([blend, blend[::-1] * np.float32(0.5)]))
    feats = [qguides.Feature("a", "albedo", C), qguides.Feature("n", "normal", C)]
    gs = qguides.guide_scales(g, feats)
    nout = NLMFilter(device, search=R).run(blend, stats, guides=g, guide_scale=gs,
                                           guide_features=(C, C))
    nref = ref_nlm(blend.astype(np.float64), st64.count, st64.var, search=R, guides=g,
                   guide_scale=gs, guide_features=(C, C))
    cells["4 nlm_filter"].add(nout, nref)
    return cells


def table(device) -> str:
    rows = {name: measure(device, name) for name in CASES}
    head = "| case | " + " | ".join(STAGES) + " |"
    sep = "|" + "---|" * (len(STAGES) + 1)
    lines = [head, sep]
    for name, cells in rows.items():
        lines.append(f"| {name} | " + " | ".join(cells[s].text() for s in STAGES) + " |")
    return "\n".join(lines)


# ------------------------------------------------------------------ data safety (issue 28)
SAFETY = {}  # case name -> function(folder) -> (what was run, result); rows in this order


def safety_case(name):
    def register(fn):
        SAFETY[name] = fn
        return fn
    return register


def _quieten(*args, timeout=120):
    t0 = time.perf_counter()
    try:
        r = subprocess.run([sys.executable, "-m", "quieten", *map(str, args)],
                           capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None, time.perf_counter() - t0, f"no exit within {timeout} s"
    return r.returncode, time.perf_counter() - t0, r.stderr


def _shot(folder, first=1001, frames=3):
    from quieten import synthetic
    synthetic.make_shot(16, 12, frames, camera="pan", spp=4, seed=3, first_frame=first).write(
        folder, "s.####.exr", reference=False, truth=False)
    return folder


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(Path(folder).iterdir()) if p.is_file()}


def _refusals(runs):
    """Summary of (exit, seconds, inputs identical) runs that should each be exit 2."""
    exits = sorted({e for e, _, _ in runs})
    ok = sum(e == 2 for e, _, _ in runs)
    same = sum(s for _, _, s in runs)
    worst = max(t for _, t, _ in runs)
    return (f"exit 2 in {ok}/{len(runs)} (exits seen: {', '.join(map(str, exits))}); inputs "
            f"byte-identical in {same}/{len(runs)}; slowest {worst:.1f} s")


@safety_case("output names the input")
def _output_is_input(folder):
    runs = []
    cases = [(1001, f"r/{o}") for o in ("s.%d.exr", "s.@.exr", "s.$F.exr", "s.##.exr",
                                          "s.%03d.exr")]
    cases += [(1, "r/s.0###.exr"), (1001, "link/s.%d.exr"), (1001, "hard/s.####.exr")]
    for i, (first, out) in enumerate(cases):
        d = Path(folder) / f"c{i}"
        r = _shot(d / "r", first)
        (d / "link").symlink_to(r, target_is_directory=True)
        (d / "hard").mkdir()
        os.link(r / "s.1003.exr" if first == 1001 else r / "s.0003.exr", d / "hard" / "s.1003.exr")
        before = _snapshot(r)
        code, secs, _ = _quieten("denoise", r / "s.####.exr", "-o", d / out, "--radius", "1")
        runs.append((code, secs, _snapshot(r) == before))
    what = ("`quieten denoise r/s.####.exr -o OUT`, frames 1001-1003, OUT = r/s.%d.exr, "
            "s.@.exr, s.$F.exr, s.##.exr, s.%03d.exr, a symlink to r/ + s.%d.exr, a folder of "
            "hard links; frames 1-3 with s.0###.exr")
    return what, _refusals(runs)


@safety_case("quieten farm, output names the input")
def _farm_output_is_input(folder):
    r = _shot(Path(folder) / "r")
    before = _snapshot(r)
    code, secs, err = _quieten("farm", r / "s.####.exr", "-o", r / "s.%d.exr", "--chunk-size", "1")
    started = " started on " in err
    return ("`quieten farm r/s.####.exr -o r/s.%d.exr --chunk-size 1`",
            _refusals([(code, secs, _snapshot(r) == before)])
            + ("; a chunk started" if started else "; no chunk started"))


# In a new PID namespace: SPARE short-lived processes first (so the two runs' pids differ, as
# in two containers), then three rounds of `quieten ARGS` in one process; worst exit status.
_NAMESPACE = ("import subprocess, sys; [subprocess.run(['true']) for _ in range(int(sys.argv[1]))]; "
              "from quieten.cli import main; sys.exit(max(main(sys.argv[2:]) for _ in range(3)))")


@safety_case("two PID namespaces, one hostname")
def _pid_namespaces(folder):
    what = ("two `unshare -pf --mount-proc` runs (one hostname) writing frames 1001-1003 and "
            "1002-1003 into one folder at once, 3 rounds each")
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "-pf", "--mount-proc", "true"], capture_output=True).returncode != 0:
        return what, "not run: `unshare -pf --mount-proc` is unavailable here"
    from quieten import atomic, exr
    r = _shot(Path(folder) / "r")
    out = Path(folder) / "o" / "s.####.exr"
    t0 = time.perf_counter()
    runs = [subprocess.Popen(["unshare", "-pf", "--mount-proc", sys.executable, "-c", _NAMESPACE,
                              str(spare), "denoise", str(r / "s.####.exr"), "-o", str(out),
                              "--radius", "1", "--frames", frames],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for spare, frames in ((0, "1001-1003"), (2, "1002-1003"))]
    codes = [p.wait(timeout=300) for p in runs]
    whole = 0
    for f in (1001, 1002, 1003):
        try:
            exr.read_exr(out.parent / f"s.{f}.exr")
            whole += 1
        except Exception:
            pass
    temps = [n for n in os.listdir(out.parent) if n.startswith(atomic.TEMP_PREFIX)]
    return what, (f"exits {codes[0]} and {codes[1]}; {whole}/3 frames whole; {len(temps)} temp "
                  f"file(s) left; {time.perf_counter() - t0:.1f} s")


@safety_case("a FIFO named like a frame")
def _fifo(folder):
    r = _shot(Path(folder) / "r")
    os.unlink(r / "s.1003.exr")
    os.mkfifo(r / "s.1003.exr")
    code, secs, err = _quieten("denoise", r / "s.####.exr", "-o", Path(folder) / "o" / "s.####.exr",
                               "--frames", "1001", "--radius", "1", timeout=30)
    named = "s.1003.exr: is a FIFO" in err
    return ("frame 1003 a FIFO; `quieten denoise ... --frames 1001 --radius 1` (30 s limit)",
            f"exit {code} in {secs:.1f} s; " + ("the FIFO named" if named else err.strip()[-200:]))


@safety_case("a newline in the output name")
def _newline(folder):
    r = _shot(Path(folder) / "r")
    out = Path(folder) / "new\nline" / "o\n.####.exr"
    code, secs, err = _quieten("denoise", r / "s.####.exr", "-o", out, "--radius", "1")
    lines = err.splitlines()
    split = [l for l in lines if l.startswith(("line/", ".100"))]  # the rest of a name cut in two
    escaped = sum("new\\nline/o\\n." in l for l in lines)
    return ("`-o 'DIR/new<LF>line/o<LF>.####.exr'`, frames 1001-1003",
            f"exit {code}; {escaped} log lines name the output, escaped "
            f"(`new\\nline/o\\n.1001.exr`); {len(split)} lines begin with the rest of a split name")


def safety_table(names) -> str:
    lines = ["| case | what is run | result |", "|---|---|---|"]
    with tempfile.TemporaryDirectory(prefix="quieten-safety-") as tmp:
        for i, name in enumerate(names):
            folder = Path(tmp) / f"case{i}"
            folder.mkdir()
            what, result = SAFETY[name](folder)
            lines.append(f"| {name} | {what} | {result} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--write", metavar="MD", help="replace the table between the markers in MD")
    ap.add_argument("--safety", nargs="*", metavar="CASE", choices=list(SAFETY),
                    help="only the data-safety table (all its rows, or the named ones)")
    ap.add_argument("--flush-denormals", action="store_true",
                    help="build the kernels with -cl-denorms-are-zero (a GPU that flushes)")
    a = ap.parse_args(argv)
    if a.safety is not None:
        names = a.safety or list(SAFETY)
        t0 = time.perf_counter()
        text = safety_table(names)
        rows = "" if names == list(SAFETY) else " " + " ".join(f"'{n}'" for n in names)
        block = (f"Measured on {os.cpu_count()} host cores, load average "
                 f"{tuple(round(v, 1) for v in os.getloadavg())}, {time.strftime('%Y-%m-%d')}, "
                 f"`python scripts/robustness.py --safety{rows}` "
                 f"({time.perf_counter() - t0:.0f} s).\n\n{text}")
        print(block)
        if a.write:
            update_docs(block, "robustness-safety", "Data safety: the cases of issue 28",
                        Path(a.write))
        return 0
    from quieten.device import Device
    device = Device(a.device, flush_denormals=a.flush_denormals)
    t0 = time.perf_counter()
    text = table(device)
    stamp = (f"Measured on {device.info.name} ({device.info.platform_version}), "
             f"{time.strftime('%Y-%m-%d')}, `python scripts/robustness.py` "
             f"({time.perf_counter() - t0:.0f} s). Cell: worst relative / worst absolute error.")
    block = f"{stamp}\n\n{text}"
    print(block)
    if a.write:
        update_docs(block, "robustness", "Kernels against their references", Path(a.write))
    return 0


if __name__ == "__main__":
    sys.exit(main())
