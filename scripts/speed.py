#!/usr/bin/env python3
"""Stage speed on the device: per-kernel time, achieved rate as a fraction of the measured peak
and the bound it hits; the 200x-the-author's-C++ target; OIDN per frame; a scaling table.

    python scripts/speed.py --json build/speed.json            # everything (~15 min, 2 shared cores)
    python scripts/speed.py --mp 0.25 1 4                       # the issue's resolutions (much longer)
    python scripts/speed.py --quick                             # target row + stage table only
    python scripts/speed.py --sections aovs --no-peak --update-docs   # 1080p beauty alone vs
                                                                # + 4 light AOVs (--light-aov)
    python scripts/speed.py --sections scaling --axes resolution radius search \
        --mp 0.0576 2.0736 8.2944 --scaling-base 2.0736 --repeat 3   # 320x180, 1080p, 4K; r; search
      (scaling rows: per stage kernel seconds and the process's peak resident memory, which on
      PoCL's CPU device holds the device buffers too; the first frame after the buffers are
      allocated pays their first-touch page faults, hence medians of 3)

How: the pipeline's own plan and window (quieten.shot.plan, quieten.shot.window)
on an in-memory synthetic shot (smooth texture x log-normal noise, a uniform 1.3, 0.4 px/frame
pan, Pref constant on the moving surface, forward vectors only, so stage 1 runs), one pass, RGB.
A written frame in steady state costs one frame entering the ring (upload + stage 1) and stages
2-4 for the centre frame; every kernel launch is recorded (pyopencl's enqueue_nd_range_kernel is
wrapped, so kernels added later are counted too) and timed by OpenCL profiling events. Each
figure is the median over --repeat frames; the machine is shared, so the load average is
recorded and the peak is re-measured in the same process (--peak-quick) next to the stages.

Work models (minimum work; what "fraction of peak" divides; --sections stage4 compares stage 4's
two filters at 1080p, r=2, in one process):
  spatial_filter   (both rule sets: the normal-mode lane kernel and the Goddard scalar one)
                   2 exp per (pixel, channel, tap, valid sample): the sample weight and the
                   running log-sum-exp rescale; ~25 flops per sample; DRAM bytes = its inputs
                   read once + output written
  nlm_*            (the default stage 4) nlm_distance ~14 flops per channel, pixel and offset;
                   nlm_accumulate 1 exp per pixel and tap; nlm_tile (CPU devices) both in one
                   pass, without the distance planes; bytes as the other kernels
  other kernels    bytes = every buffer they read once + every buffer they write (DRAM bound)
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from harness import (CPP_SECONDS_512, ROOT, parse_points, point_label,  # scripts/ is on sys.path
                     update_docs)

import numpy as np

DOC_PEAK = {"gflops": 194.0, "gexps": 4.0, "copy_gbs": 30.5}   # docs/benchmarks.md "Device peak"
FLOPS_PER_SAMPLE = 25


# ----------------------------------------------------------------------------- the shot
@functools.lru_cache(maxsize=2)  # configurations timed side by side share their shots (read only)
def make_frames(h, w, n, seed=0, vx=1.3, vy=0.4):
    """n frames of a panning textured surface: (values, forward, forward_valid, pref) each."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    frames = []
    for t in range(n):
        u, v = xx + vx * t, yy + vy * t          # surface coordinates: constant along the motion
        clean = np.stack([0.5 + 0.4 * np.sin(u * 0.07) * np.cos(v * 0.05),
                          0.4 + 0.3 * np.sin(u * 0.031 + v * 0.02),
                          0.3 + 0.25 * np.cos(v * 0.09)]).astype(np.float32)
        noisy = clean * rng.lognormal(-0.18, 0.6, clean.shape).astype(np.float32)
        fwd = np.stack([np.full((h, w), -vx, np.float32), np.full((h, w), -vy, np.float32)])
        fv = ((xx - vx >= 0) & (yy - vy >= 0)).astype(np.uint8)
        pref = np.stack([u / 100, v / 100, np.zeros_like(u)]).astype(np.float32)
        # stage 4's guides as a renderer gives them: albedo (the texture, a little noise) and
        # normal (a gently curved surface, noisier), 6 planes
        albedo = clean * rng.lognormal(0.0, 0.05, clean.shape).astype(np.float32)
        nx, ny = 0.2 * np.sin(u * 0.013), 0.2 * np.cos(v * 0.017)
        normal = np.stack([nx, ny, np.sqrt(1 - nx * nx - ny * ny)]).astype(np.float32)
        normal += rng.normal(0, 0.05, normal.shape).astype(np.float32)
        guides = np.ascontiguousarray(np.concatenate([albedo, normal]))
        frames.append((np.ascontiguousarray(noisy), fwd, fv, pref, guides))
    return frames


class Bench:
    """One (size, radius, window) configuration on the pipeline's own window
    (quieten.shot.window.Window: the ring and the stages on it)."""

    def __init__(self, device, h, w, radius, window, read="nearest", spatial=True, temporal=True,
                 aovs=0, guides=True, stage4_mode="auto", **extra):
        from quieten.aovs import LightAov
        from quieten.shot.plan import PassPlan, Plan
        from quieten.settings import Settings
        from quieten.shot.window import Window
        s = Settings(input="x.####.exr", output="y.####.exr", ident="Pref", motion="motion",
                     radius=radius, window=window, read=read, spatial=spatial,
                     temporal=temporal, **extra).validate()
        self.s, self.h, self.w, self.r = s, h, w, radius
        # --light-aov: `aovs` RGB light AOVs co-denoised with the pass (section "aovs")
        light = [LightAov(f"aov{i}", [f"aov{i}.{c}" for c in "RGB"], [0, 1, 2])
                 for i in range(aovs)]
        p = PassPlan("", ["R", "G", "B"] + [c for a in light for c in a.channels], s, light)
        self.aovs = aovs
        from quieten import guides as qguides
        from quieten.settings import stage4
        feats = [qguides.Feature("albedo", "albedo", 3), qguides.Feature("normal", "normal", 3)] \
            if guides else []
        self.plan = Plan([p], radius, "Pref", "distance", 3,
                         "motion", True, False, h, w, ((0, 0), (w - 1, h - 1)), feats,
                         bool(feats) and s.rules == "normal" and stage4(s) is not None)
        self.device = device
        self.win = Window(device, self.plan, stage4_mode=stage4_mode)
        self.inputs, self.spreads = {}, {}
        self.frames = list(make_frames(h, w, 2 * radius + 1 + 8))
        if aovs:  # light AOVs: shares of each frame with noise of their own, made untimed
            rng = np.random.default_rng(16)
            for t, (vals, *rest) in enumerate(self.frames):  # noqa: B007
                parts = [vals] + [(vals * np.float32(0.5 / (i + 1)) * rng.lognormal(
                    0.0, 0.3, (1, h, w)).astype(np.float32)).astype(np.float32)
                    for i in range(aovs)]
                self.frames[t] = (np.ascontiguousarray(np.concatenate(parts)), *rest)

    def _insert(self, t):
        from quieten import guides as qguides
        from quieten.shot.inputs import FrameInputs
        vals, fwd, fv, pref, guides = self.frames[t]
        g = guides if self.plan.guide_ring else None
        if g is not None and t not in self.spreads:  # the reader thread's work, not timed
            self.spreads[t] = qguides.feature_spreads(g, self.plan.guides)
        spreads = self.spreads.get(t)
        fi = FrameInputs(t, None, {"": vals}, {}, pref, fwd, fv, None, None, guides=g,
                         guide_spreads=spreads)
        self.win.insert(fi)
        self.inputs[t] = fi

    def frame(self, t):
        """Frame t written: frame t+r enters, stages 2-4 run; returns wall seconds, kernels."""
        r = self.r
        if t + r - 1 not in self.win:             # fill the window before timing
            for g in range(0, t + r):
                self._insert(g)
        self.win.evict_before(t - r)
        self.device.queue.finish()
        if self.plan.guide_ring and t + r not in self.spreads:
            from quieten import guides as qguides
            self.spreads[t + r] = qguides.feature_spreads(self.frames[t + r][4], self.plan.guides)
        with Recorder() as rec:
            t0 = time.perf_counter()
            self._insert(t + r)
            self.win.choose([self.inputs[g] for g in range(t - r, t + r + 1) if g in self.inputs])
            self.win.denoise(t)
            self.device.queue.finish()
            wall = time.perf_counter() - t0
        return wall, rec.times()

    def valid_fraction(self) -> float:
        return float(self.win.samples("")[1].mean())


class Recorder:
    """Wrap pyopencl.enqueue_nd_range_kernel: every kernel launched, with its event."""

    def __enter__(self):
        import pyopencl as cl
        self.cl, self.orig, self.events = cl, cl.enqueue_nd_range_kernel, []

        def wrapped(queue, kernel, *a, **kw):
            evt = self.orig(queue, kernel, *a, **kw)
            self.events.append((kernel.function_name, evt))
            return evt
        cl.enqueue_nd_range_kernel = wrapped
        return self

    def __exit__(self, *exc):
        self.cl.enqueue_nd_range_kernel = self.orig

    def times(self) -> dict:
        out = {}
        for name, evt in self.events:
            evt.wait()
            out[name] = out.get(name, 0.0) + (evt.profile.end - evt.profile.start) * 1e-9
        return out


def ready_bench(device, h, w, radius, window, read="nearest", **extra) -> "Bench":
    """A bench at h x w with its first frame run untimed: the programs (which depend on S and K,
    not the size) built on a tiny frame first, the first frame at this size paying its buffers'
    first touch."""
    Bench(device, 32, 48, radius, window, read, **extra).frame(radius)
    b = Bench(device, h, w, radius, window, read, **extra)
    b.frame(radius)
    return b


def summary(b: "Bench", window: int, read: str, walls: list, kernel_runs: list,
            extra: dict) -> dict:
    """One configuration's result: its walls and each kernel's median over the frames timed."""
    names = {n for k in kernel_runs for n in k}
    return {"h": b.h, "w": b.w, "radius": b.r, "window": window, "read": read,
            "wall_median": statistics.median(walls), "wall_runs": walls,
            "kernels": {n: statistics.median([k.get(n, 0.0) for k in kernel_runs])
                        for n in names},
            "valid_fraction": b.valid_fraction(), "settings": dict(extra),
            "search": b.s.search, "patch": b.s.patch}


def run_config(device, h, w, radius, window, repeat, read="nearest", **extra):
    b = ready_bench(device, h, w, radius, window, read, **extra)
    walls, kern = [], []
    for i in range(repeat):
        wall, k = b.frame(radius + 1 + i)
        walls.append(wall)
        kern.append(k)
    return summary(b, window, read, walls, kern, extra)


# ----------------------------------------------------------------------------- rates
def nlm_taps(res: dict) -> int:
    """Stage 4's taps per pixel other than the centre (its search window)."""
    from quieten.reference.nlm_filter import window_offsets
    return len(window_offsets(res.get("search", 2))) - 1


def stage_rates(res: dict, peak: dict) -> list[dict]:
    """Each kernel's achieved rate against peak, and which resource it is nearest to."""
    from quieten.stages.acceptance import Acceptance   # stage 2b's plane counts
    h, w, r, K = res["h"], res["w"], res["radius"], res["window"]
    P, C, S, CI = h * w, 3, 2 * r + 1, 3
    fl = 4 * P * C                      # one float plane of the pass
    rows = []
    for name, t in res["kernels"].items():
        t = max(t, 1e-9)                  # a launch too short for the profiling clock
        exps = flops = 0.0
        if name in ("spatial_filter", "spatial_filter_vec"):   # scalar (reference mode) / vector
            n = P * C * (K * K - 1) * S * res["valid_fraction"]
            exps, flops = 2 * n, FLOPS_PER_SAMPLE * n
            nbytes = S * fl + S * P + 5 * fl + fl
        elif name == "nlm_distance":     # per (pixel, offset): C terms of ~14 flops
            T, dys = nlm_taps(res), 2 * res.get("search", 2) + 1
            flops = 14 * C * P * T
            nbytes = 6 * fl * dys + 4 * P * T     # u, sd, scale of both rows per row of offsets
        elif name == "nlm_box_y":        # per (pixel, offset): 2F+1 rows of D in, one sum out
            nbytes = 2 * 4 * P * nlm_taps(res)
        elif name == "nlm_accumulate":   # one exp per (pixel, tap), the C weighted sums
            T, dys = nlm_taps(res), 2 * res.get("search", 2) + 1
            exps = P * T
            flops = P * T * (4 + 2 * C)
            nbytes = 4 * P * T + dys * (fl + 2 * (fl + 4 * P))   # vertical sums, u; Z, V updated
        elif name == "nlm_tile":          # CPU devices: nlm_distance's and nlm_accumulate's work
            T, dys = nlm_taps(res), 2 * res.get("search", 2) + 1   # in one pass, no D or Dv planes
            exps = P * T
            flops = 14 * C * P * T + P * T * (4 + 2 * C)
            nbytes = dys * (6 * fl + fl + 2 * (fl + 4 * P))
        elif name == "nlm_prepare":
            nbytes = 3 * fl + 4 * fl + 4 * P      # blend, count, var in; u, sd, V, Z out
        elif name == "nlm_finish":
            nbytes = 3 * fl + 4 * P               # u, V, Z in; out
        elif name == "temporal_gather":
            nbytes = S * fl + S * (2 * 2 * 4 * P + 2 * P) + S * CI * 4 * P + S * fl + S * P
        elif name == "acceptance_luma":      # stage 2b's pre-pass: samples + masks in, Y + flag out
            nbytes = S * fl + S * P + S * 4 * P + S * P
        elif name == "acceptance_prep":      # Y + flag and the centre's samples in, the box terms out
            nbytes = S * 4 * P + S * P + fl + 4 * P * Acceptance.prep_planes(S, C)
        elif name == "acceptance_rows":      # the box terms in, their row sums out
            nbytes = 4 * P * (Acceptance.prep_planes(S, C) + Acceptance.row_planes(S, C))
        elif name in ("acceptance", "acceptance_vec"):
            # stage 2b: samples, Y + flags and the row sums in (acceptance_rows), weights +
            # centre + noise variance + confidence out; per (pixel, statistic) 2 BOX + 1 row
            # taps; exps: one per sample
            exps = S * P
            nbytes = (S * fl + S * 4 * P + S * P + 4 * P * Acceptance.row_planes(S, C)
                      + S * 4 * P + 2 * fl + 4 * P)
        elif name in ("temporal_blend", "temporal_blend_vec"):
            exps = S * P * C
            nbytes = S * fl + S * P + fl + 5 * fl
        elif name in ("bv_count", "bv_gather"):
            nbytes = 2 * 4 * P + P + 2 * CI * 4 * P + 2 * 4 * P + P
        elif name.startswith("bv_"):
            nbytes = 0.0                  # prefix sums and per-bin sorts over a coarse grid: small, not modelled
        else:                             # a kernel this model does not know: bytes of a plane
            nbytes = S * fl + S * P + fl
        frac = {"memory": nbytes / t / (peak["copy_gbs"] * 1e9),
                "exp": exps / t / (peak["gexps"] * 1e9),
                "fma": flops / t / (peak["gflops"] * 1e9)}
        bound = max(frac, key=frac.get) if nbytes or exps else "small kernel (not modelled)"
        rows.append({"kernel": name, "seconds": t, "gbs": nbytes / t / 1e9,
                     "gexps": exps / t / 1e9, "gflops": flops / t / 1e9, "fraction": frac,
                     "bound": bound})
    return rows


# ----------------------------------------------------------------------------- vectorisation
def vector_report(device, local_sizes=((None, "driver"), ((16, 1, 1), "16x1x1"),
                                       ((4, 4, 1), "4x4x1"), ((64, 1, 1), "64x1x1"))) -> list:
    """The paper's stage 4 at 320x180, r=2, K=7 under different work-group sizes, and whether PoCL's
    compiled code uses packed (ymm/zmm *ps) or scalar (*ss) float instructions."""
    import pyopencl as cl
    b = Bench(device, 180, 320, 2, 7, spatial_filter="goddard")   # the paper's filter's launch
    b.frame(2)                                    # builds and fills the buffers
    wk = b.win.stages.work[""]
    sf = wk.spatial
    shape = (wk.S, wk.C, b.h, b.w)
    rows = []
    for local, label in local_sizes:
        times = []
        orig = cl.enqueue_nd_range_kernel
        # the wrapper's own launch, with the work-group size forced
        force = lambda q, k, g, l, *a, **kw: orig(q, k, g, local, *a, **kw)
        for i in range(3):
            cl.enqueue_nd_range_kernel = force
            try:
                evt = sf.enqueue(wk.samples, wk.valid, wk.stats, wk.blend_buf, wk.out, shape)
            except cl.LogicError as exc:        # a size the NDRange does not divide (CL 1.2)
                evt = None
                rows.append({"local": label, "error": str(exc)})
                break
            finally:
                cl.enqueue_nd_range_kernel = orig
            evt.wait()
            if i:
                times.append((evt.profile.end - evt.profile.start) * 1e-9)
        if evt is not None:
            rows.append({"local": label, "seconds": statistics.median(times)})
    rows_isa = pocl_isa("spatial_filter")
    return {"worksize": rows, "isa": rows_isa}


def pocl_isa(kernel: str) -> list:
    """Packed vs scalar float instructions in PoCL's cached builds of ``kernel`` (one per
    work-group size), from objdump of the kernel's .so in POCL_CACHE_DIR."""
    cache = Path(os.environ.get("POCL_CACHE_DIR", Path.home() / ".cache" / "pocl" / "kcache"))
    out = []
    sos = sorted(cache.glob(f"*/*/{kernel}/*/{kernel}.so"), key=lambda p: p.stat().st_mtime)[-6:]
    for so in sos:
        try:
            asm = subprocess.run(["objdump", "-d", str(so)], capture_output=True, text=True,
                                 timeout=60).stdout
        except (OSError, subprocess.SubprocessError):
            return out
        ins = [ln.split("\t")[2] if ln.count("\t") >= 2 else "" for ln in asm.splitlines()]
        packed = sum(1 for i in ins if i.split(" ")[0].endswith("ps") and ("ymm" in i or "zmm" in i))
        scalar = sum(1 for i in ins if i.split(" ")[0].endswith("ss"))
        out.append({"build": so.parent.name, "packed_ymm_zmm_ps": packed, "scalar_ss": scalar})
    return out




# ----------------------------------------------------------------------------- OIDN
def run_presets(device, a, rep):
    """Each preset, and each --points (radius, search), at 1920x1080 with guides, interleaved in
    one process with OIDN high per frame: round i times frame i of every configuration and one
    OIDN high run (the machine's speed moves between minutes; the ratios are the figures). A
    configuration's time is its device stages (Bench) plus, for a preset with the OIDN
    finisher, OIDN at that quality on the frame (the pipeline runs it on the host after them)."""
    from quieten.presets import PRESET_NAMES, preset_values
    configs = {}
    for name in PRESET_NAMES:
        v = preset_values(name)
        configs[name] = (v["radius"], v["window"],
                         {k: v[k] for k in ("search", "read", "spatial", "finish") if k in v},
                         v.get("finish_quality", "high") if v.get("finish") == "oidn" else None)
    for r, k in a.points:   # other points of the trade, stage 4 by NLM, the other knobs default
        configs[point_label(r, k)] = (r, 3, {"search": k, "read": "nearest"}, None)
    benches = {name: ready_bench(device, 1080, 1920, r, K, **knobs)
               for name, (r, K, knobs, _) in configs.items()}
    oidn_run = oidn_runner(1080, 1920)
    has_oidn = oidn_run is not None
    if has_oidn:
        oidn_run("high")   # warm-up: OIDN's first call builds its filter
    stages = {name: [] for name in configs}
    finish = {name: [] for name in configs}
    peer = []
    for i in range(a.target_repeat):
        for name, (r, _, _, fq) in configs.items():
            stages[name].append(benches[name].frame(r + 1 + i)[0])
            if fq is not None and has_oidn:
                finish[name].append(oidn_run(fq))
        if has_oidn:
            peer.append(oidn_run("high"))
    rows = {}
    for name, (_, _, _, fq) in configs.items():
        st = statistics.median(stages[name])
        fin = statistics.median(finish[name]) if finish[name] else None
        # a finisher's preset without pyoidn has no whole time, not its stages' alone
        total = None if fq is not None and fin is None else st + (fin or 0.0)
        rows[name] = {"stages_s": st, "finish_s": fin, "total_s": total,
                      "stages_runs": stages[name], "finish_runs": finish[name]}
        print(f"{name}: {rows[name]}", flush=True)
    high = statistics.median(peer) if peer else None
    rep["presets_1080p"] = {"presets": rows, "oidn_high_s": high, "oidn_high_runs": peer,
                            "rounds": a.target_repeat, "loadavg": os.getloadavg()}
    if high is not None:
        for name, r in rows.items():
            if r["total_s"] is None:
                continue
            print(f"  {name}: {r['total_s']:.3f} s = {r['total_s'] / high:.2f}x OIDN "
                  f"high's time ({high:.3f} s)", flush=True)


def oidn_runner(h, w):
    """quality -> seconds of one OIDN run on an h x w bench frame with its own guides; None
    without pyoidn."""
    from quieten import oidn
    if not oidn.available():
        return None
    first = make_frames(h, w, 1)[0]
    vals, alb, nrm = first[0], first[4][:3], first[4][3:]   # the frames' own guides

    def run(quality="high"):
        t0 = time.perf_counter()
        oidn.denoise_oidn(vals, alb, nrm, hdr=True, quality=quality)
        return time.perf_counter() - t0
    return run


def oidn_time(h, w, repeat=3, quality="high"):
    run = oidn_runner(h, w)
    if run is None:
        return None
    run(quality)   # warm-up: OIDN's first call builds its filter
    times = [run(quality) for _ in range(repeat)]
    return {"median": statistics.median(times), "runs": times}


# ----------------------------------------------------------------------------- main
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, default=ROOT / "build" / "speed.json")
    ap.add_argument("--repeat", type=int, default=2, help="frames timed per scaling row")
    ap.add_argument("--target-repeat", type=int, default=1, help="frames timed at 1920x1080")
    ap.add_argument("--mp", type=float, nargs="+", default=[0.0625, 0.25, 1.0],
                    help="resolutions (MP) of the scaling table's resolution rows")
    ap.add_argument("--quick", action="store_true", help="target and stage table only")
    ap.add_argument("--sections", nargs="+", default=["target", "oidn", "vector", "scaling"],
                    choices=["target", "oidn", "vector", "scaling", "stage4", "aovs", "presets"],
                    help="which parts to run (a saved --json keeps the others)")
    ap.add_argument("--update-docs", action="store_true",
                    help="replace the stage speed section of docs/benchmarks.md")
    ap.add_argument("--markdown-only", action="store_true", help="tables of an existing --json")
    ap.add_argument("--no-peak", action="store_true", help="use the documented peak only")
    ap.add_argument("--aov-runs", type=int, default=5,
                    help="section aovs: runs of each configuration (interleaved)")
    ap.add_argument("--aov-accept-also", choices=["beauty", "joint"], default=None,
                    help="section aovs: also 4 AOVs under this --aov-accept, interleaved")
    ap.add_argument("--aov-accept", action="store_true",
                    help="section aovs: also 4 AOVs under --aov-accept joint, interleaved")
    ap.add_argument("--axes", nargs="+", default=["resolution", "radius", "search", "window"],
                    choices=["resolution", "radius", "search", "window"],
                    help="the scaling table's axes (--sections scaling)")
    ap.add_argument("--points", type=parse_points, default=[],
                    help="section presets: more (radius, search) points, 'r,search;r,search'")
    ap.add_argument("--scaling-base", type=float, default=0.0625,
                    help="MP of the radius and window rows of the scaling table")
    return ap


def _print_stored(a) -> int:
    """--markdown-only: the tables of a saved --json, rates recomputed with this script's work
    models (and with --update-docs written)."""
    rep = json.loads(a.json.read_text())
    if "target" in rep:   # rates from the stored times, with this script's work models
        rep["target"]["rates_doc_peak"] = stage_rates(rep["target"], DOC_PEAK)
        if rep.get("peak_same_process"):
            rep["target"]["rates_same_process"] = stage_rates(rep["target"],
                                                              rep["peak_same_process"])
    md = markdown(rep)
    print(md)
    if a.update_docs:
        update_docs(md, "speed", "Stage speed against peak")
    return 0


def _peak_now(device) -> dict:
    """The device's peak measured in this process (scripts/peak.py, beside this script)."""
    from peak import measure_peak
    pk = measure_peak(device, repeat=3, quick=True, mem_mib=128)
    best = lambda d: d["median"]
    return {"gflops": best(pk["fma"]["gflops"]), "gexps": best(pk["exp"]["exp"]["gexps"]),
            "copy_gbs": best(pk["bandwidth"]["copy_gbs"])}


def main(argv=None) -> int:
    ap = _parser()
    a = ap.parse_args(argv)
    for opt, n in (("--target-repeat", a.target_repeat),
                   ("--repeat", a.repeat if "scaling" in a.sections else 1)):
        if not 1 <= n <= 8:   # a Bench holds 2 r + 9 frames: 8 to time after its first
            ap.error(f"{opt} must be 1..8, not {n}")
    if a.markdown_only:
        return _print_stored(a)
    from quieten.device import Device
    device = Device(profiling=True)
    rep = json.loads(a.json.read_text()) if a.json.exists() else {}
    rep.update({"device": device.info.describe(), "loadavg": [os.getloadavg()], "doc_peak": DOC_PEAK})
    print(f"device {rep['device']}\nload {os.getloadavg()}", flush=True)
    a.json.parent.mkdir(parents=True, exist_ok=True)
    save = lambda: a.json.write_text(json.dumps(rep, indent=1, default=float))
    peak_now = None
    if not a.no_peak:
        peak_now = _peak_now(device)
        rep["peak_same_process"] = peak_now
        print(f"peak now {peak_now}", flush=True)

    # the target: 1920x1080 RGB, r=2, K=7, all stages
    if "target" in a.sections:
        run_target(device, a, rep, peak_now)
        save()
    if "stage4" in a.sections:
        run_stage4(device, a, rep, peak_now)
        save()
    if "aovs" in a.sections:
        run_aovs(device, a, rep)
        save()
        if a.update_docs:
            update_docs(aovs_markdown(rep, " ".join(["python", "scripts/speed.py"] + (
                argv if argv is not None else sys.argv[1:]))), "light-aovs-speed",
                "Light AOVs: cost")
    if "presets" in a.sections:
        run_presets(device, a, rep)
        save()
    if "oidn" in a.sections:
        rep["oidn_1080p"] = oidn_time(1080, 1920)
        print(f"OIDN 1080p {rep['oidn_1080p']}", flush=True)
        save()
    if "vector" in a.sections:
        rep["vector"] = vector_report(device)
        print(json.dumps(rep["vector"]), flush=True)
        save()
    if "scaling" in a.sections:
        run_scaling(device, a, rep)
    rep["loadavg"].append(os.getloadavg())
    save()
    if set(a.sections) == {"aovs"}:  # its own block (written above): the stage table stays
        return 0
    md = markdown(rep)
    print(md)
    if a.update_docs:
        update_docs(md, "speed", "Stage speed against peak")
    return 0


def run_target(device, a, rep, peak_now):
    tgt = run_config(device, 1080, 1920, 2, 7, a.target_repeat)
    cpp_pps = 512 * 512 / CPP_SECONDS_512
    q_pps = 1920 * 1080 / tgt["wall_median"]
    tgt["rates_doc_peak"] = stage_rates(tgt, DOC_PEAK)
    if peak_now:
        tgt["rates_same_process"] = stage_rates(tgt, peak_now)
    rep["target"] = tgt
    rep["target_summary"] = {"cpp_px_per_s": cpp_pps, "quieten_px_per_s": q_pps,
                             "speedup_vs_cpp": q_pps / cpp_pps, "target": 200,
                             "needed_s_per_frame": 1920 * 1080 / (200 * cpp_pps)}
    rep["loadavg"].append(os.getloadavg())
    print(json.dumps(rep["target_summary"]), flush=True)
    for row in tgt["rates_doc_peak"]:
        print(f"  {row['kernel']:16s} {row['seconds']:.3f} s  {row['gbs']:.2f} GB/s "
              f"{row['gexps']:.3f} Gexp/s {row['gflops']:.1f} GFLOP/s  bound {row['bound']} "
              f"{100 * row['fraction'].get(row['bound'], float('nan')):.1f} % of peak", flush=True)


STAGE4_KERNELS = ("spatial_filter", "spatial_filter_vec", "nlm_prepare", "nlm_guides",
                  "nlm_distance", "nlm_box_y", "nlm_accumulate", "nlm_tile", "nlm_finish")


def run_stage4(device, a, rep, peak_now):
    """Stage 4 at 1920x1080, r=2, with guides, in one process: the paper's filter (K=7) and the
    NLM filter at search radius 2, 3 and 4 (the default; patch 2), on the same synthetic shot.
    The configurations take turns frame by frame (round robin, --target-repeat rounds), so that
    the shared machine's slow minutes fall on all of them alike; medians per configuration. The
    eight benches are held at once, sharing one shot: ~14 GiB peak resident at 1080p
    (`/usr/bin/time -v`)."""
    configs = (("goddard K=7", dict(spatial_filter="goddard")),
               ("nlm search=2", dict(spatial_filter="nlm", search=2)),
               ("nlm search=3", dict(spatial_filter="nlm", search=3)),
               ("nlm search=4 (default)", dict(spatial_filter="nlm", search=4)),
               # the same filter as three passes over 128-row strips (before tiles), and over
               # the frame as one strip (what GPUs launch)
               ("nlm search=4 (default), passes in strips",
                dict(spatial_filter="nlm", search=4, strip_rows=128)),
               ("nlm search=4 (default), passes, one strip",
                dict(spatial_filter="nlm", search=4, strip_rows=None)),
               # colour only, as the paper's filter and the 1.69 s baseline were
               # measured (the bench had no guides then)
               ("goddard K=7, no guides", dict(spatial_filter="goddard", guides=False)),
               ("nlm search=4 (default), no guides",
                dict(spatial_filter="nlm", search=4, guides=False)))
    runs = run_round_robin(device, 1080, 1920, 2, 7, a.target_repeat, configs)
    rows = []
    for (label, _), res in zip(configs, runs):
        res["rates"] = stage_rates(res, peak_now or DOC_PEAK)
        s4 = sum(v for k, v in res["kernels"].items() if k in STAGE4_KERNELS)
        res["stage4_runs"] = [sum(v for k, v in kr.items() if k in STAGE4_KERNELS)
                              for kr in res.pop("kernel_runs")]
        rows.append({"label": label, "stage4_s": s4, **res})
        print(f"{label}: stage 4 {s4:.3f} s of {res['wall_median']:.3f} s per frame (runs "
              f"{' '.join(f'{v:.3f}' for v in res['stage4_runs'])})", flush=True)
        for row in res["rates"]:
            if row["kernel"] in STAGE4_KERNELS:
                print(f"  {row['kernel']:16s} {row['seconds']:.3f} s  {row['gbs']:.2f} GB/s "
                      f"{row['gexps']:.3f} Gexp/s {row['gflops']:.1f} GFLOP/s  bound "
                      f"{row['bound']}", flush=True)
    rep["stage4_1080p"] = rows
    rep["loadavg"].append(os.getloadavg())


def run_round_robin(device, h, w, radius, window, rounds, configs):
    """run_config's results for each (label, extra) of ``configs``, their frames timed in turns:
    round i times frame i of every configuration before round i + 1 (``strip_rows`` in extra:
    stage 4 as three passes over CPU strips of that height, None the frame as one strip; absent:
    the device's default, tiles on CPU devices)."""
    benches, strips = [], []
    for _, extra in configs:
        extra = dict(extra)
        strips.append(extra.pop("strip_rows", "tiles"))
        mode = {"tiles": "auto", None: "passes"}.get(strips[-1], strips[-1])
        benches.append((ready_bench(device, h, w, radius, window, "nearest", stage4_mode=mode,
                                    **extra), extra))
    walls, kern = [[] for _ in configs], [[] for _ in configs]
    for i in range(rounds):
        for j, (b, _) in enumerate(benches):
            wall, k = b.frame(radius + 1 + i)
            walls[j].append(wall)
            kern[j].append(k)
    return [dict(summary(b, window, "nearest", walls[j], kern[j], extra), kernel_runs=kern[j],
                 strip_rows=strips[j]) for j, (b, extra) in enumerate(benches)]


def run_aovs(device, a, rep):
    """1920x1080 RGB, r=2, the defaults: the beauty alone and with 4 RGB light AOVs
    (--light-aov; with --aov-accept-also MODE also under --aov-accept MODE), in one process,
    the configurations interleaved run by run (--aov-runs each); each run is the median over
    --repeat written frames. Marginal cost per AOV = (t4 - t0) / 4 / t0."""
    also = getattr(a, "aov_accept_also", None)
    configs = {0: (0, {}), 4: (4, {})} | ({also: (4, {"aov_accept": also})} if also else {})
    runs = {n: [] for n in configs}
    kern = {n: {} for n in configs}
    benches = {}
    for n, (k, extra) in configs.items():  # programs built untimed on a tiny frame
        Bench(device, 32, 48, 2, 7, aovs=k, **extra).frame(2)
    for n, (k, extra) in configs.items():
        benches[n] = Bench(device, 1080, 1920, 2, 7, aovs=k, **extra)
        benches[n].frame(2)  # first frame at this size: buffers allocated, untimed
    step = {n: 3 for n in configs}
    for i in range(a.aov_runs):
        for n in configs:
            walls = []
            for _ in range(a.repeat):
                wall, k = benches[n].frame(step[n])
                step[n] += 1
                if step[n] + 2 >= len(benches[n].frames):  # the frames end: start again
                    benches[n].win.reset()
                    step[n] = 2
                walls.append(wall)
                for name, v in k.items():
                    kern[n].setdefault(name, []).append(v)
            runs[n].append(statistics.median(walls))
            print(f"aovs={n} run {i}: {runs[n][-1]:.3f} s", flush=True)
    t0, t4 = statistics.median(runs[0]), statistics.median(runs[4])
    ratios = [b / a_ - 1 for a_, b in zip(runs[0], runs[4])]
    rep["aovs_1080p"] = {
        "runs_beauty": runs[0], "runs_4aovs": runs[4], "beauty_s": t0, "aovs4_s": t4,
        "marginal_per_aov": (t4 - t0) / 4 / t0,
        "marginal_per_aov_pairs_median": statistics.median(ratios) / 4,
        "kernels_beauty": {k: statistics.median(v) for k, v in kern[0].items()},
        "kernels_4aovs": {k: statistics.median(v) for k, v in kern[4].items()},
        "loadavg": os.getloadavg(), "date": time.strftime("%Y-%m-%d %H:%M")}
    if also:
        tm = statistics.median(runs[also])
        rep["aovs_1080p"] |= {
            f"runs_4aovs_{also}": runs[also], f"aovs4_{also}_s": tm,
            f"marginal_per_aov_{also}": (tm - t0) / 4 / t0,
            f"marginal_per_aov_{also}_pairs_median": statistics.median(
                [b / a_ - 1 for a_, b in zip(runs[0], runs[also])]) / 4,
            f"kernels_4aovs_{also}": {k: statistics.median(v) for k, v in kern[also].items()}}
    print(json.dumps({k: v for k, v in rep["aovs_1080p"].items() if not k.startswith("kernels")},
                     default=float), flush=True)


def aovs_markdown(rep: dict, command: str) -> str:
    r = rep["aovs_1080p"]
    k0, k4 = r["kernels_beauty"], r["kernels_4aovs"]
    rows = ["| kernel | beauty alone (s) | beauty + 4 AOVs (s) | per AOV, % of the beauty's frame |",
            "|---|---|---|---|"]
    for name in sorted(set(k0) | set(k4), key=lambda n: -k4.get(n, 0.0)):
        a_, b = k0.get(name, 0.0), k4.get(name, 0.0)
        rows.append(f"| {name} | {a_:.3f} | {b:.3f} | {100 * (b - a_) / 4 / r['beauty_s']:.1f} |")
    return "\n".join([
        f"1920x1080, r = 2, the defaults (NLM stage 4), the synthetic pan of scripts/speed.py; "
        f"4 RGB light AOVs co-denoised (`--light-aov`). {len(r['runs_beauty'])} runs of each, "
        f"interleaved in one process, each the median of its frames. Device: {rep['device']}; "
        f"load average {tuple(round(v, 2) for v in r['loadavg'])}; {r['date']}; `{command}`.",
        "",
        f"Beauty alone **{r['beauty_s']:.3f} s** per frame (runs "
        f"{', '.join(f'{v:.3f}' for v in r['runs_beauty'])}), with 4 light AOVs "
        f"**{r['aovs4_s']:.3f} s** (runs {', '.join(f'{v:.3f}' for v in r['runs_4aovs'])}): "
        f"marginal cost **{100 * r['marginal_per_aov']:.1f} % of the beauty's time per AOV** "
        f"(medians; the median of the run-by-run ratios gives "
        f"{100 * r['marginal_per_aov_pairs_median']:.1f} %). Target: <= 15 %. The least "
        f"loaded runs (the fastest of each): {min(r['runs_beauty']):.3f} s and "
        f"{min(r['runs_4aovs']):.3f} s, "
        f"{100 * (min(r['runs_4aovs']) / min(r['runs_beauty']) - 1) / 4:.1f} % per AOV. "
        f"Kernel time alone (sums of the medians below): {sum(k0.values()):.3f} s and "
        f"{sum(k4.values()):.3f} s, "
        f"{100 * (sum(k4.values()) / sum(k0.values()) - 1) / 4:.1f} % per AOV, of which "
        f"temporal_gather (one gathered window of every channel) "
        f"{100 * (k4.get('temporal_gather', 0) - k0.get('temporal_gather', 0)) / 4 / sum(k0.values()):.1f} %.",
        "", "Kernel time per frame (OpenCL profiling, medians):", "", *rows])


def aovs_docs(json_path, command):
    """The block of an existing --json (scripts/speed.py --sections aovs): rewrite the docs."""
    rep = json.loads(Path(json_path).read_text())
    update_docs(aovs_markdown(rep, command), "light-aovs-speed", "Light AOVs: cost")


def _host_peak_mib() -> float:
    """This process's peak resident memory so far (MiB; on PoCL's CPU device the device
    buffers are host memory, so it holds them too)."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_scaling(device, a, rep):
    if not a.quick:
        rows = []
        base_h = int(round((a.scaling_base * 1e6 * 9 / 16) ** 0.5))
        base = (base_h, int(round(base_h * 16 / 9)))
        axes = a.axes
        if "resolution" in axes:
            for mp in sorted(a.mp):     # ascending: the running host peak is the row's own
                hh = int(round((mp * 1e6 * 9 / 16) ** 0.5))
                rows.append(("resolution", run_config(device, hh, int(round(hh * 16 / 9)), 2, 7,
                                                      a.repeat)))
                rows[-1][1]["host_peak_mib"] = _host_peak_mib()
                # each kernel's rate against the documented peak, as the target row has it
                rows[-1][1]["rates"] = stage_rates(rows[-1][1], DOC_PEAK)
                print(f"scaling {mp} MP done {rows[-1][1]['wall_median']:.2f}", flush=True)
        if "radius" in axes:
            for r in (1, 2, 3, 4):
                rows.append(("radius", run_config(device, *base, r, 7, a.repeat)))
                print(f"scaling r={r} done {rows[-1][1]['wall_median']:.2f}", flush=True)
        if "search" in axes:            # stage 4's (NLM) search radius: (2R+1)^2 taps
            for sr in (1, 2, 3, 4):
                rows.append(("search", run_config(device, *base, 2, 7, a.repeat, search=sr)))
                print(f"scaling search={sr} done {rows[-1][1]['wall_median']:.2f}", flush=True)
        if "window" in axes:            # the paper's filter's window (--spatial goddard)
            for K in (3, 5, 7, 9, 11):
                rows.append(("window", run_config(device, *base, 2, K, a.repeat,
                                                  spatial_filter="goddard")))
                print(f"scaling K={K} done {rows[-1][1]['wall_median']:.2f}", flush=True)
        rep["scaling"] = [{"axis": ax, **r} for ax, r in rows]
        rep["loadavg_scaling_run"] = [os.getloadavg()]


STAGE_KERNELS = {"stage 1": ("bv_",), "stage 2": ("temporal_gather",),
                 "stage 2b": ("acceptance",), "stage 3": ("temporal_blend",),
                 "stage 4": ("nlm_", "spatial_filter")}


def stage_seconds(kernels: dict) -> dict:
    """Kernel seconds summed per stage (by kernel name prefix)."""
    return {st: sum(v for n, v in kernels.items() if n.startswith(pre))
            for st, pre in STAGE_KERNELS.items()}


def markdown(rep: dict) -> str:
    la = ", ".join(f"{v[0]:.1f}" for v in rep.get("loadavg", []))
    out = [f"Device: {rep['device']}. 1-minute load average at start / after the target / end: {la}.", ""]
    if "target" not in rep:   # a run of other sections only
        return "\n".join(out + [_rest(rep)])
    t, s = rep["target"], rep["target_summary"]
    pn = rep.get("peak_same_process")
    if pn:
        out += [f"Peak re-measured in the same process (quick sweep, under the same load): FMA {pn['gflops']:.0f} "
                f"GFLOP/s, exp {pn['gexps']:.2f} Gexp/s, copy {pn['copy_gbs']:.1f} GB/s; documented "
                f"peak FMA {DOC_PEAK['gflops']:.0f}, exp {DOC_PEAK['gexps']}, copy {DOC_PEAK['copy_gbs']:.0f}.", ""]
    out += ["| 1920x1080 RGB, r=2, K=7, all stages | figure | target | gap |", "|---|---|---|---|",
            f"| s/frame (median of {len(t['wall_runs'])}) | {t['wall_median']:.2f} | "
            f"{s['needed_s_per_frame']:.3f} | {t['wall_median'] / s['needed_s_per_frame']:.1f}x too slow |"
            if t['wall_median'] > s['needed_s_per_frame'] else
            f"| s/frame | {t['wall_median']:.2f} | {s['needed_s_per_frame']:.3f} | met |",
            f"| pixels/s vs the author's C++ ({s['cpp_px_per_s'] / 1e3:.1f} kpx/s) | "
            f"{s['speedup_vs_cpp']:.1f}x | 200x | {200 / s['speedup_vs_cpp']:.1f}x short |"
            if s['speedup_vs_cpp'] < 200 else f"| vs C++ | {s['speedup_vs_cpp']:.0f}x | 200x | met |"]
    pn = rep.get("peak_same_process")
    if pn:
        # the C++ figure is from an idle machine: scale our time by how far the same-process exp
        # peak sat below the documented one (stage 4, the bulk of the time, is exp-bound)
        f = pn["gexps"] / DOC_PEAK["gexps"]
        adj = t["wall_median"] * f
        out.append(f"| contention-adjusted estimate (x {f:.3f}, same-process / documented exp peak) | "
                   f"{adj:.1f} s/frame = {s['speedup_vs_cpp'] / f:.1f}x the C++ | 200x | "
                   f"{200 * f / s['speedup_vs_cpp']:.0f}x short |")
    o = rep.get("oidn_1080p")
    if o:
        ok = t["wall_median"] < o["median"]
        gap = "met" if ok else f"{t['wall_median'] / o['median']:.1f}x slower"
        out.append(f"| vs OIDN 2.5 high per frame, same run ({o['median']:.2f} s) | "
                   f"{o['median'] / t['wall_median']:.2f}x OIDN's speed | faster than OIDN | "
                   f"{gap} |")
    out += ["", "| kernel | s/frame | GB/s | Gexp/s | GFLOP/s | bound | % of documented peak | % of same-process peak |",
            "|---|---|---|---|---|---|---|---|"]
    same = {r["kernel"]: r for r in t.get("rates_same_process", [])}
    for r in t["rates_doc_peak"]:
        b = r["bound"]
        sp = same.get(r["kernel"])
        out.append(f"| {r['kernel']} | {r['seconds']:.3f} | {r['gbs']:.2f} | {r['gexps']:.3f} | "
                   f"{r['gflops']:.1f} | {b} | {100 * r['fraction'].get(b, float('nan')):.2f} | "
                   + (f"{100 * sp['fraction'].get(b, float('nan')):.2f} |" if sp else "n/a |"))
    return "\n".join(out + [_rest(rep)])


def _rest(rep: dict) -> str:
    out = []
    v = rep.get("vector")
    if v:
        out += ["", "Stage 4 work-group size (320x180, r=2, K=7, kernel time, median of 2): " +
                ", ".join(f"{r['local']} {r['seconds']:.3f} s" for r in v["worksize"] if "seconds" in r), "",
                "PoCL's compiled spatial_filter (objdump of the cached .so per work-group size): " +
                "; ".join(f"{r['build']}: {r['packed_ymm_zmm_ps']} packed ymm/zmm, {r['scalar_ss']} scalar ss"
                          for r in v["isa"])]
    if rep.get("scaling"):
        if rep.get("loadavg_scaling_run"):
            out += ["", "Scaling rows from a separate run (1-minute load average " + ", ".join(
                f"{v[0]:.1f}" for v in rep["loadavg_scaling_run"]) + "); medians of --repeat frames after the window is filled."]
        out += ["", "| axis | size | r | search | K | s/frame all stages | s per MP | stage 1 | "
                "stage 2 | stage 2b | stage 3 | stage 4 | host peak MiB |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rep["scaling"]:
            mp = r["h"] * r["w"] / 1e6
            st = stage_seconds(r["kernels"])
            peak = r.get("host_peak_mib")
            out.append(f"| {r['axis']} | {r['w']}x{r['h']} ({mp:.2f} MP) | {r['radius']} | "
                       f"{r.get('search', '')} | {r['window']} | {r['wall_median']:.3f} | "
                       f"{r['wall_median'] / mp:.3f} | " +
                       " | ".join(f"{st[k]:.3f}" for k in STAGE_KERNELS) +
                       f" | {'' if peak is None else f'{peak:.0f}'} |")
        res_rows = [r for r in rep["scaling"] if r["axis"] == "resolution" and r.get("rates")]
        if res_rows:
            names = [x["kernel"] for x in res_rows[-1]["rates"] if x["bound"] in x["fraction"]]
            out += ["", "Per kernel at each resolution: seconds and % of the documented peak of "
                    "the bound it is nearest to (the work models of the target table):", "",
                    "| kernel | bound | " + " | ".join(f"{r['w']}x{r['h']}" for r in res_rows) + " |",
                    "|---|---|" + "---|" * len(res_rows)]
            for n in names:
                cells = []
                bound = ""
                for r in res_rows:
                    x = next((x for x in r["rates"] if x["kernel"] == n), None)
                    if x is None or x["bound"] not in x["fraction"]:
                        cells.append("")
                        continue
                    bound = x["bound"]
                    cells.append(f"{x['seconds']:.3f} s, {100 * x['fraction'][x['bound']]:.1f} %")
                out.append(f"| {n} | {bound} | " + " | ".join(cells) + " |")
    return "\n".join(out)




if __name__ == "__main__":
    sys.exit(main())
