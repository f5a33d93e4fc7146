#!/usr/bin/env python3
"""Device peak benchmark: FMA GFLOP/s, exp Gexp/s (exp, native_exp, half_exp), memory GB/s.

    python scripts/peak.py [--device SPEC] [--repeat N] [--json out.json] [--quick]

Prints a table of medians over N runs (with min..max) and optionally writes every figure,
the sweep behind it and the exp accuracy probe as JSON (kernels: scripts/peak.cl, a benchmark,
not part of the installed package).

Stage benchmarks divide their achieved rate by these figures to say how close to the device's
limit they run and which limit they hit (scripts/speed.py imports this file).

Method: every kernel is timed by OpenCL event profiling (device start to end, no host
overhead), once as warm-up, then ``repeat`` times; each figure is the median with its min and
max. Compute kernels calibrate their loop count to about ``target_s`` seconds a launch, and the
FMA and exp rates are the best median over a sweep of vector widths (float .. float16) and
independent chains per work-item (to cover both SIMD width and FMA/exp latency).
Bandwidth: a copy (STREAM convention: bytes read + bytes written, not counting the
write-allocate read a CPU cache may add) and a read-only sum, each with float4 and float16
accesses (best median kept), over buffers of ``mem_mib`` MiB each, far larger than any CPU
cache. The machine may be shared: contention only lowers a run, so ``max`` is the better
estimate of the device's own limit when ``spread`` is large.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pyopencl as cl

from quieten.errors import DeviceError, QuietenError

_PROGRAMS: dict = {}


def _program(device, defines: dict) -> "cl.Program":
    """peak.cl built once per device and defines (it lives beside this script)."""
    key = (id(device), tuple(sorted(defines.items())))
    if key not in _PROGRAMS:
        src = (Path(__file__).resolve().parent / "peak.cl").read_text()
        opts = [f"-D{k}={v}" for k, v in sorted(defines.items())] + ["-cl-std=CL1.2"]
        try:
            _PROGRAMS[key] = cl.Program(device.context, src).build(options=opts)
        except cl.RuntimeError as exc:
            raise DeviceError(f"building peak.cl {' '.join(opts)} failed:\n{exc}") from exc
    return _PROGRAMS[key]

# (vector width, chains per work-item, barrier in the loop, local size); None lets the driver
# choose. The scalar rows with a barrier and 16 work-items a group measure PoCL's implicit
# vectorisation across work-items (see WG_BARRIER in kernels/peak.cl).
FMA_SWEEP = [(1, 8, 0, None), (1, 8, 1, 16), (1, 16, 1, 16), (1, 8, 1, 64), (4, 8, 0, None),
             (8, 8, 0, None), (8, 16, 0, None), (16, 4, 0, None), (16, 8, 0, None),
             (16, 16, 0, None)]
# the best configurations of AVX-512 (float16 x 8) and AVX2 (float8 x 8; float16 x 8 spills there)
FMA_QUICK = [(8, 8, 0, None), (16, 8, 0, None)]
EXP_SWEEP = [(1, 8, 0, None), (1, 8, 1, 16), (8, 8, 0, None), (16, 4, 0, None),
             (16, 8, 0, None)]
EXP_QUICK = [(8, 8, 0, None), (16, 4, 0, None), (16, 8, 0, None)]
EXP_FLAVOURS = ("exp", "native_exp", "half_exp")


def _stats(values):
    med = statistics.median(values)
    return {"median": med, "min": min(values), "max": max(values),
            "spread": (max(values) - min(values)) / med if med else float("nan"),
            "runs": list(values)}


class _Timer:
    """Profiling queue on the device's context (the Device's own queue may lack profiling)."""

    def __init__(self, device):
        self.device = device
        self.queue = cl.CommandQueue(device.context,
                                     properties=cl.command_queue_properties.PROFILING_ENABLE)

    def once(self, kernel, gsize, args, lsize=None) -> float:
        evt = kernel(self.queue, gsize, lsize, *args)
        evt.wait()
        return (evt.profile.end - evt.profile.start) * 1e-9

    def runs(self, kernel, gsize, args, repeat, lsize=None) -> list[float]:
        self.once(kernel, gsize, args, lsize)  # warm-up: first-touch of buffers, thread start
        return [self.once(kernel, gsize, args, lsize) for _ in range(repeat)]


def _global_items(device) -> int:
    # enough work-groups for every compute unit many times over, so that none idles
    return max(4096, 2048 * device.info.compute_units)


def _calibrate(timer, kernel, gsize, make_args, target_s, lsize=None, iters=64,
               cap=1 << 22) -> int:
    """Loop count that makes one launch last about target_s seconds."""
    while True:
        t = timer.once(kernel, gsize, make_args(iters), lsize)
        if t >= 0.2 * target_s or iters >= cap:
            return int(min(cap, max(1, iters * target_s / max(t, 1e-9))))
        iters *= 8


def _config(vw, chains, bar, local):
    return {"vw": vw, "chains": chains, "wg_barrier": bool(bar), "local": local}


def _pick(row):
    return {k: row[k] for k in ("vw", "chains", "wg_barrier", "local")}


def describe_config(c) -> str:
    """'float16 x 8 chains' or 'float x 16 chains, barrier, local 16'."""
    name = "float" if c["vw"] == 1 else f"float{c['vw']}"
    extra = ", barrier" if c.get("wg_barrier") else ""
    extra += f", local {c['local']}" if c.get("local") else ""
    return f"{name} x {c['chains']} chains{extra}"


def _check_finite(device, buf, n, what):
    """The kernels store their chains' sum: a NaN/Inf means the loop left its safe range."""
    vals = device.read(buf, (n,))
    if not np.isfinite(vals).all():
        raise DeviceError(f"{what} produced non-finite values: the benchmark is invalid")


def _fma(device, timer, repeat, target_s, sweep):
    n = _global_items(device)
    out = cl.Buffer(device.context, cl.mem_flags.WRITE_ONLY, 4 * n)
    rows = []
    for vw, chains, bar, local in sweep:
        k = cl.Kernel(_program(device, {"VW": vw, "CHAINS": chains,
                                                 "WG_BARRIER": bar}), "fma_peak")
        ls = None if local is None else (local,)
        args = lambda it: (out, np.float32(0.999999), np.float32(1e-6), np.int32(it))
        iters = _calibrate(timer, k, (n,), args, target_s, ls)
        times = timer.runs(k, (n,), args(iters), repeat, ls)
        flops = 2.0 * vw * chains * iters * n
        rows.append({**_config(vw, chains, bar, local), "iters": iters, "work_items": n,
                     "gflops": _stats([flops / t * 1e-9 for t in times])})
    _check_finite(device, out, n, "fma_peak")
    best = max(rows, key=lambda r: r["gflops"]["median"])
    return {"gflops": best["gflops"], "best": _pick(best), "sweep": rows}


def _exp(device, timer, repeat, target_s, sweep):
    n = _global_items(device)
    out = cl.Buffer(device.context, cl.mem_flags.WRITE_ONLY, 4 * n)
    result = {}
    for fn in EXP_FLAVOURS:
        rows = []
        for vw, chains, bar, local in sweep:
            k = cl.Kernel(_program(device, {"VW": vw, "CHAINS": chains, "EXPF": fn,
                                                     "WG_BARRIER": bar}), "exp_peak")
            ls = None if local is None else (local,)
            args = lambda it: (out, np.int32(it))
            iters = _calibrate(timer, k, (n,), args, target_s, ls)
            times = timer.runs(k, (n,), args(iters), repeat, ls)
            count = float(vw * chains * iters * n)
            rows.append({**_config(vw, chains, bar, local), "iters": iters, "work_items": n,
                         "gexps": _stats([count / t * 1e-9 for t in times])})
        _check_finite(device, out, n, f"exp_peak ({fn})")
        best = max(rows, key=lambda r: r["gexps"]["median"])
        result[fn] = {"gexps": best["gexps"], "best": _pick(best), "sweep": rows}
    return result


def _exp_accuracy(device, n=1 << 20, lo=-20.0, hi=20.0):
    """Relative error of exp, native_exp, half_exp against float64 exp on [lo, hi]."""
    x = np.linspace(lo, hi, n, dtype=np.float32)
    k = cl.Kernel(_program(device, {}), "exp_values")
    xb = device.to_device(x)
    bufs = [device.empty(4 * n) for _ in EXP_FLAVOURS]
    k(device.queue, (n,), None, xb, *bufs)
    device.queue.finish()
    ref = np.exp(x.astype(np.float64))
    out = {"range": [lo, hi], "points": n}
    for fn, b in zip(EXP_FLAVOURS, bufs):
        rel = np.abs(device.read(b, (n,)).astype(np.float64) / ref - 1.0)
        out[fn] = {"max_rel": float(rel.max()), "mean_rel": float(rel.mean())}
    return out


BW_WIDTHS = (4, 16)  # floats per work-item access: float4 and float16 (one cache line)
READ_PER = 16  # vectors summed per work-item: long enough a loop, many work-items to share out


def _bandwidth(device, timer, repeat, mem_mib):
    nbytes = int(mem_mib) << 20
    mf = cl.mem_flags
    src = cl.Buffer(device.context, mf.READ_WRITE, nbytes)
    dst = cl.Buffer(device.context, mf.READ_WRITE, nbytes)
    cl.enqueue_fill_buffer(timer.queue, src, np.float32(1.0), 0, nbytes)
    cl.enqueue_fill_buffer(timer.queue, dst, np.float32(0.0), 0, nbytes)  # first touch
    timer.queue.finish()
    copy_rows, read_rows = [], []
    for mw in BW_WIDTHS:
        prog = _program(device, {"MW": mw})
        n = nbytes // (4 * mw)
        copy_k, read_k = cl.Kernel(prog, "copy_mem"), cl.Kernel(prog, "read_mem")
        t = timer.runs(copy_k, (n,), (src, dst), repeat)
        copy_rows.append({"mw": mw, "gbs": _stats([2 * nbytes / x * 1e-9 for x in t])})
        partial = cl.Buffer(device.context, mf.WRITE_ONLY, 4 * (n // READ_PER))
        t = timer.runs(read_k, (n // READ_PER,), (src, partial, np.int32(READ_PER)),
                       repeat)
        read_rows.append({"mw": mw, "gbs": _stats([nbytes / x * 1e-9 for x in t])})
    best = lambda rows: max(rows, key=lambda r: r["gbs"]["median"])
    return {"buffer_mib": int(mem_mib),
            "copy_gbs": best(copy_rows)["gbs"], "copy_best_mw": best(copy_rows)["mw"],
            "read_gbs": best(read_rows)["gbs"], "read_best_mw": best(read_rows)["mw"],
            "copy_sweep": copy_rows, "read_sweep": read_rows}


def measure_peak(device, repeat: int = 5, target_s: float = 0.15, mem_mib: int = 256,
                 quick: bool = False) -> dict:
    """Measure the device's FMA and exp throughput and memory bandwidth.

    ``device``: a ``quieten.device.Device``. Returns a JSON-ready dict: ``fma.gflops``,
    ``exp.<flavour>.gexps`` and ``bandwidth.copy_gbs`` / ``read_gbs``, each
    ``{median, min, max, spread, runs}`` (spread = (max - min) / median), the sweep behind each
    best figure, and ``exp_accuracy`` (max and mean relative error of each exp flavour).
    ``quick`` measures only the configurations that peak on AVX2 and AVX-512 CPUs.
    """
    timer = _Timer(device)
    t0 = time.perf_counter()
    res = {
        "device": device.info.describe(),
        "repeat": int(repeat),
        "target_s": float(target_s),
        "fma": _fma(device, timer, repeat, target_s, FMA_QUICK if quick else FMA_SWEEP),
        "exp": _exp(device, timer, repeat, target_s, EXP_QUICK if quick else EXP_SWEEP),
        "exp_accuracy": _exp_accuracy(device),
        "bandwidth": _bandwidth(device, timer, repeat, mem_mib),
    }
    res["seconds"] = time.perf_counter() - t0
    return res


def format_table(res: dict) -> str:
    """The headline figures as a plain-text table (median, min..max over the repeats)."""
    def row(name, s, unit, note=""):
        return (f"{name:<22} {s['median']:>9.2f} {unit:<8} {s['min']:>9.2f} .. {s['max']:<9.2f}"
                f" {100 * s['spread']:>5.1f} %  {note}")

    fma = res["fma"]
    lines = [res["device"], f"median of {res['repeat']} runs",
             f"{'measure':<22} {'median':>9} {'unit':<8} {'min .. max':^22} {'spread':>7}  config",
             row("FMA", fma["gflops"], "GFLOP/s", describe_config(fma["best"]))]
    for fn, e in res["exp"].items():
        lines.append(row(fn, e["gexps"], "Gexp/s", describe_config(e["best"])))
    bw = res["bandwidth"]
    lines.append(row("copy bandwidth", bw["copy_gbs"], "GB/s",
                     f"float{bw['copy_best_mw']}, read+write, {bw['buffer_mib']} MiB buffers"))
    lines.append(row("read bandwidth", bw["read_gbs"], "GB/s",
                     f"float{bw['read_best_mw']}, {bw['buffer_mib']} MiB buffer"))
    acc = res["exp_accuracy"]
    lines.append(f"exp accuracy on [{acc['range'][0]:g}, {acc['range'][1]:g}] (relative error, "
                 "max / mean): " + ", ".join(
                     f"{fn} {acc[fn]['max_rel']:.1e} / {acc[fn]['mean_rel']:.1e}"
                     for fn in EXP_FLAVOURS))
    return "\n".join(lines)


def format_sweep(res: dict) -> str:
    """Every configuration of the FMA and exp sweeps (median, max), for docs and tuning."""
    lines = [f"{'kernel':<12} {'configuration':<40} {'median':>8} {'max':>8}"]
    for r in res["fma"]["sweep"]:
        lines.append(f"{'fma GFLOP/s':<12} {describe_config(r):<40} "
                     f"{r['gflops']['median']:>8.2f} {r['gflops']['max']:>8.2f}")
    for fn, e in res["exp"].items():
        for r in e["sweep"]:
            lines.append(f"{fn:<12} {describe_config(r):<40} "
                         f"{r['gexps']['median']:>8.2f} {r['gexps']['max']:>8.2f}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="device index or name substring")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per kernel (median)")
    ap.add_argument("--target-s", type=float, default=0.15,
                    help="seconds per compute-kernel launch")
    ap.add_argument("--mem-mib", type=int, default=256, help="bandwidth buffer size, MiB each")
    ap.add_argument("--quick", action="store_true",
                    help="the configurations that peak on AVX2 and AVX-512 CPUs, not the sweep")
    ap.add_argument("--sweep", action="store_true", help="also print every configuration")
    ap.add_argument("--json", default=None, help="write the full results here")
    args = ap.parse_args(argv)
    try:
        from quieten.device import Device
        res = measure_peak(Device(args.device), repeat=args.repeat, target_s=args.target_s,
                           mem_mib=args.mem_mib, quick=args.quick)
    except QuietenError as exc:
        print(f"peak: {exc}", file=sys.stderr)
        return exc.exit_code
    print(format_table(res))
    if args.sweep:
        print()
        print(format_sweep(res))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
