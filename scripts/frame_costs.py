#!/usr/bin/env python3
"""Per-frame fixed costs of ``quieten denoise`` against OIDN high, in one process (issue 31).

Each round runs ``quieten denoise`` (the command's own settings: the recognised layout, the
defaults, or the flags after ``--``) on the first N frames and on the first frame alone; the
marginal seconds per frame are (wall N - wall 1) / (N - 1). The N-frame run is split by the
run's own ``RunResult.io_seconds``: EXR decode and input preparation (``frame_inputs``: planes,
vectors, guides) on the reader thread, the write (header and EXR encode) on the writer thread;
kernel time (OpenCL
profiling of every launch), host work on the main thread (each frame's ``frame_seconds`` less
its kernels) and the launches per frame. The threads overlap, so the parts do not add up to the
wall. In the same round OIDN high (pyoidn, HDR, albedo and normal) denoises each of the N frames
(decoded untimed). Rounds interleave the three; the table gives medians. On a shared machine
the process's CPU seconds (every thread: PoCL's, OpenEXR's, OIDN's) are printed beside the
wall: they depend less on what else runs.

    python scripts/frame_costs.py --input ../shared/data/cycles/fast_object/noisy_016spp/fast_object.####.exr
    python scripts/frame_costs.py --width 320 --height 180 --frames 8 --rounds 3
    python scripts/frame_costs.py --input IN.####.exr -- --radius 1 --no-spatial

``--cpp DIR`` adds the author's C++ (scripts/cpp_speed.py's build of a goddardl/temporalDenoise
checkout, g++ ``--cpp-flags``, default -O2): each round also runs ``denoise -n 5`` on his
sequence ``--sequence`` (one 512x512 frame from 5 samples, wall seconds as a user sees them) and
prints the C++'s seconds over quieten's marginal seconds a frame (median of the rounds' ratios).
Without ``--input`` quieten then reads the same sequence's EXRs (../shared/data/goddard/seqS),
whose 5 samples are radius 2, the default; OIDN is skipped where a frame has no albedo and
normal (the Cornell frames are RGB only; so it is on any such --input).

    python scripts/frame_costs.py --cpp /work/src/temporalDenoise --frames 8 --rounds 3

``--compare kernel-cache`` adds, in each round, the same two runs with a new cl.Kernel made
for every launch (``Device.with_kernel_per_launch``, as before ``Device.kernel``), measured in
the same rounds as the default; ``--compare encode-all`` the same with every part of each output
encoded ($QUIETEN_CHUNK_COPY=0, as before quieten.chunk_copy); ``--compare one-finish`` (with
``-- --finish oidn``) the same with ``--finish-fallback none``: the cost of the own pass's second
OIDN run; ``--compare light-match`` the same with ``--light-match gain`` (its cost).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))   # speed.py's Recorder
from speed import Recorder  # noqa: E402
from harness import DATA  # noqa: E402
import cpp_speed  # noqa: E402


def _settings(pattern: str, frames: str, output: str, extra: list[str]):
    from quieten import cli
    from quieten.args import denoise_settings
    ns = cli.parse(["denoise", pattern, "-o", output, "--frames", frames, *extra])
    return denoise_settings(ns)


def _oidn_inputs(pattern: str, frames: list[int]):
    """(colour, albedo, normal) planes of each frame, as OIDN takes them (decoded untimed); None
    when a frame lacks one of them (OIDN is then not timed)."""
    from quieten import exr
    from quieten.frames import FramePattern
    fp = FramePattern(pattern)
    out = []
    for f in frames:
        im = exr.read_exr(fp.path(f))
        names = [_layer(im, s) for s in ("Combined", "Denoising Albedo",
                                                     "Denoising Normal")]
        if None in names:
            print(f"{im.path}: no Combined, albedo and normal layers: OIDN not timed",
                  file=sys.stderr)
            return None
        out.append(tuple(im.get_pass(n)[:3] for n in names))
    return out


def _layer(im, suffix: str) -> str | None:
    names = [n for n in im.layers() if n.endswith(suffix)]
    return names[0] if names else None


def one_run(device, pattern, frames, scratch, extra, label, alternative=None):
    from quieten.progress import Progress
    from quieten.shot.run import denoise
    out = os.path.join(scratch, label, "o.####.exr")
    quiet = Progress(1, stream=open(os.devnull, "w"), tty=False)
    if alternative == "one-finish":   # the OIDN finish without the own pass's second run
        extra = [*extra, "--finish-fallback", "none"]
    if alternative == "light-match":  # stage 2b's level-matched samples (a second pass)
        extra = [*extra, "--light-match", "gain"]
    s = _settings(pattern, frames, out, extra)
    if alternative == "kernel-cache":  # a kernel per launch, as before Device.kernel
        device = device.with_kernel_per_launch()
    with Recorder() as rec, _writer(alternative):
        t0, c0 = time.perf_counter(), _cpu()
        res = denoise(s, device=device, progress=quiet)
        wall, cpu = time.perf_counter() - t0, _cpu() - c0
    kernels = rec.times()
    return {"wall": wall, "cpu": cpu, "frames": len(res.written), "launches": len(rec.events),
            "kernel": sum(kernels.values()), "kernels": kernels,
            "frame_seconds": sum(res.frame_seconds.values()), **res.io_seconds}


ALTERNATIVES = {"kernel-cache": "with a new cl.Kernel per launch",
                "encode-all": "with every part encoded (no chunk copy)",
                "one-finish": "with --finish-fallback none (one OIDN run a frame)",
                "light-match": "with --light-match gain"}


@contextlib.contextmanager
def _writer(alternative):
    """$QUIETEN_CHUNK_COPY=0 for the encode-all alternative's runs, as it was otherwise."""
    from quieten import chunk_copy
    if alternative != "encode-all":
        yield
        return
    before = os.environ.get(chunk_copy.ENV_CHUNK_COPY)
    os.environ[chunk_copy.ENV_CHUNK_COPY] = "0"
    try:
        yield
    finally:
        if before is None:
            del os.environ[chunk_copy.ENV_CHUNK_COPY]
        else:
            os.environ[chunk_copy.ENV_CHUNK_COPY] = before


def _cpu() -> float:
    """CPU seconds of this process so far, every thread."""
    import resource
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def per_frame(run_n: dict, n: int) -> dict:
    """The N-frame run's parts per frame (decode and prepare count the window's handles and the
    plan's reads)."""
    return {"decode": run_n.get("decode", 0.0) / n,
            "prepare": run_n.get("prepare", 0.0) / n,
            "write": run_n.get("write", 0.0) / n,
            "kernel": run_n["kernel"] / n,
            "host": (run_n["frame_seconds"] - run_n["kernel"]) / n,
            "launches": run_n["launches"] / n}


def _options(pattern: str, frames: list[int], scratch: str, extra: list[str]) -> str:
    """The settings the runs use that decide the work: the defaults unless flags are given."""
    s = _settings(pattern, str(frames[0]), os.path.join(scratch, "o.####.exr"), extra)
    return (f"{'flags ' + ' '.join(extra) if extra else 'defaults'}: radius {s.radius} "
            f"({2 * s.radius + 1} samples), window K={s.window}, identifier {s.ident}, motion "
            f"{s.motion}, accept {s.accept}, stage 4 {s.spatial_filter if s.spatial else 'off'} "
            f"(search {s.search}, patch {s.patch}), guides {s.guides or 'recognised/none'}")


def _cpp_round(cpp) -> dict:
    """The C++'s wall and CPU seconds of this round (None without --cpp)."""
    wall, cpu = cpp.run() if cpp else (None, None)
    return {"cpp": wall, "cpp_cpu": cpu}


class _CppTimer:
    """The author's C++ built once (cpp_speed.build), then timed one run a round."""

    def __init__(self, a, scratch: str):
        self.source, self.sequence = a.cpp.resolve(), a.sequence
        self.out = Path(scratch) / "cpp.bmp"
        self.binary = cpp_speed.build(self.source, a.cpp_flags, Path(scratch) / "denoise")

    def run(self) -> tuple[float, float]:
        """(wall seconds, CPU seconds) of one run (the CPU time of the child, every thread)."""
        import resource
        c0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        wall = cpp_speed.run_once(self.binary, self.source, self.sequence, self.out)
        c1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        return wall, (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime)


def measure(a, pattern: str, frames: list[int], scratch: str) -> dict:
    from quieten import oidn
    from quieten.device import Device
    device = Device(a.device, profiling=True)
    n = len(frames)
    span, first = f"{frames[0]}-{frames[-1]}", str(frames[0])
    one_run(device, pattern, first, scratch, a.extra, "warm")   # programs built, untimed
    oidn_in = _oidn_inputs(pattern, frames) if oidn.available() else None
    cpp = _CppTimer(a, scratch) if a.cpp else None
    if oidn_in:
        oidn.denoise_oidn(*oidn_in[0], hdr=True, quality="high")  # OIDN's filter built
    rounds = []
    for i in range(a.rounds):
        r1 = one_run(device, pattern, first, scratch, a.extra, f"one{i}")
        rn = one_run(device, pattern, span, scratch, a.extra, f"all{i}")
        oidn_s = oidn_cpu = None
        if oidn_in:
            ts, c0 = [], _cpu()
            for c, al, nr in oidn_in:
                t0 = time.perf_counter()
                oidn.denoise_oidn(c, al, nr, hdr=True, quality="high")
                ts.append(time.perf_counter() - t0)
            oidn_s, oidn_cpu = statistics.median(ts), (_cpu() - c0) / n
        marginal = (rn["wall"] - r1["wall"]) / (n - 1)
        rounds.append({"marginal": marginal, "one": r1["wall"], "all": rn["wall"],
                       "marginal_cpu": (rn["cpu"] - r1["cpu"]) / (n - 1), "oidn_cpu": oidn_cpu,
                       "oidn": oidn_s, "parts": per_frame(rn, n), "kernels": rn["kernels"],
                       **_cpp_round(cpp)})
        if a.compare:
            b1 = one_run(device, pattern, first, scratch, a.extra, f"bone{i}", a.compare)
            bn = one_run(device, pattern, span, scratch, a.extra, f"ball{i}", a.compare)
            rounds[-1]["alternative"] = {"marginal": (bn["wall"] - b1["wall"]) / (n - 1),
                                         "marginal_cpu": (bn["cpu"] - b1["cpu"]) / (n - 1),
                                         "parts": per_frame(bn, n)}
        print(f"round {i + 1}/{a.rounds}: marginal {marginal * 1e3:.1f} ms/frame, OIDN high "
              f"{(oidn_s or 0) * 1e3:.1f} ms, C++ {rounds[-1]['cpp'] or 0:.2f} s; load "
              f"{os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)
    short = sum(r["marginal"] <= 0 for r in rounds)
    if short:   # the N-frame run no slower than the 1-frame one: per-frame time below the noise
        print(f"warning: quieten's marginal time was <= 0 in {short} of {len(rounds)} rounds: "
              "the frames are too small or too few to time, so its ratios are noise",
              file=sys.stderr, flush=True)
    med = {k: statistics.median(r[k] for r in rounds)
           for k in ("marginal", "one", "all", "marginal_cpu")}
    med["oidn"] = statistics.median(r["oidn"] for r in rounds) if oidn_in else None
    med["oidn_cpu"] = statistics.median(r["oidn_cpu"] for r in rounds) if oidn_in else None
    med["ratio"] = statistics.median(r["marginal"] / r["oidn"] for r in rounds) if oidn_in \
        else None
    med["parts"] = {k: statistics.median(r["parts"][k] for r in rounds)
                    for k in rounds[0]["parts"]}
    med["kernels"] = {k: statistics.median(r["kernels"].get(k, 0.0) for r in rounds) / n
                      for k in rounds[0]["kernels"]}
    if cpp:
        med["cpp"] = statistics.median(r["cpp"] for r in rounds)
        med["cpp_ratio"] = statistics.median(r["cpp"] / r["marginal"] for r in rounds)
        med["cpp_cpu"] = statistics.median(r["cpp_cpu"] for r in rounds)
        med["cpp_cpu_ratio"] = statistics.median(r["cpp_cpu"] / r["marginal_cpu"]
                                                 for r in rounds)
        med["cpp_flags"] = a.cpp_flags
    if a.compare:
        alt = [r["alternative"] for r in rounds]
        med["alternative"] = {
            "name": a.compare, "marginal": statistics.median(x["marginal"] for x in alt),
            "marginal_cpu": statistics.median(x["marginal_cpu"] for x in alt),
            "parts": {k: statistics.median(x["parts"][k] for x in alt) for k in alt[0]["parts"]}}
    return {"device": device.info.name, "frames": n, "rounds": rounds, "median": med,
            "pyoidn": _pyoidn_version(), "loadavg": os.getloadavg(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def _pyoidn_version() -> str | None:
    try:
        from importlib.metadata import version
        return version("pyoidn")
    except Exception:  # noqa: BLE001  not installed
        return None


def report(res: dict, label: str) -> str:
    m, p = res["median"], res["median"]["parts"]
    ms = 1e3
    lines = [f"shot: {label}, {res['frames']} frames; device {res['device']}; pyoidn "
             f"{res['pyoidn']}; {res['date']}; load {tuple(round(v, 1) for v in res['loadavg'])}",
             f"medians of {len(res['rounds'])} interleaved rounds:",
             f"  quieten marginal per frame {m['marginal'] * ms:.1f} ms (1 frame {m['one']:.2f} s,"
             f" {res['frames']} frames {m['all']:.2f} s)"]
    if m["oidn"] is not None:
        lines.append(f"  OIDN high per frame        {m['oidn'] * ms:.1f} ms: quieten/OIDN "
                     f"{m['ratio']:.2f}x the time (median of the rounds' ratios)")
        lines.append(f"  CPU seconds per frame: quieten {m['marginal_cpu'] * ms:.1f} ms "
                     "(marginal), "
                     f"OIDN high {m['oidn_cpu'] * ms:.1f} ms: "
                     f"{m['marginal_cpu'] / m['oidn_cpu']:.2f}x")
    if m.get("cpp") is not None:
        lines.append(f"  author's C++ (g++ {m['cpp_flags']}, denoise -n 5, one 512x512 frame) "
                     f"{m['cpp']:.2f} s: {m['cpp_ratio']:.0f}x quieten's marginal time "
                     "(median of the rounds' ratios)")
        lines.append(f"  CPU seconds: C++ {m['cpp_cpu']:.2f} s (one thread), quieten marginal "
                     f"{m['marginal_cpu'] * ms:.1f} ms (every thread): {m['cpp_cpu_ratio']:.0f}x "
                     "(less load-dependent; an idle machine's wall ratio is at most cores x it)")
    lines.append(f"  per frame: decode {p['decode'] * ms:.1f} ms, prepare {p['prepare'] * ms:.1f} "
                 f"ms (reader thread), write {p['write'] * ms:.1f} ms (writer thread), kernels "
                 f"{p['kernel'] * ms:.1f} ms, host {p['host'] * ms:.1f} ms (main thread), "
                 f"{p['launches']:.1f} launches")
    if "alternative" in m:
        x, q = m["alternative"], m["alternative"]["parts"]
        lines.append(f"  {ALTERNATIVES[x['name']]}: marginal {x['marginal'] * ms:.1f} ms, CPU "
                     f"{x['marginal_cpu'] * ms:.1f} ms; decode {q['decode'] * ms:.1f} ms, write "
                     f"{q['write'] * ms:.1f} ms, host {q['host'] * ms:.1f} ms (main thread)")
    kernels = sorted(m["kernels"].items(), key=lambda kv: -kv[1])
    lines.append("  kernels per frame (ms): " + ", ".join(f"{k} {v * ms:.1f}" for k, v in kernels))
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", metavar="PATTERN",
                    help="EXR frames (default: a synthetic Cycles-layout shot, every layer)")
    ap.add_argument("--frames", type=int, default=8, help="N, the frames of the long run")
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--device")
    ap.add_argument("--compare", choices=sorted(ALTERNATIVES),
                    help="also time each round with this alternative (module docstring)")
    ap.add_argument("--cpp", type=Path, metavar="DIR",
                    help="a checkout of goddardl/temporalDenoise: time the author's C++ each "
                         "round and print its time over quieten's (module docstring)")
    ap.add_argument("--cpp-flags", default="-O2", help="g++ flags of the C++'s build")
    ap.add_argument("--sequence", type=int, default=0,
                    help="with --cpp: the author's sequence (and without --input its EXRs)")
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    if a.cpp and not a.input:
        a.input = str(DATA / "goddard" / f"seq{a.sequence}" / "cornell.####.exr")
    a.extra = extra
    import logging
    logging.getLogger("quieten").setLevel(logging.WARNING)
    from quieten import exr
    from quieten.frames import FramePattern
    with tempfile.TemporaryDirectory(prefix="quieten-costs-") as tmp:
        if a.input:
            pattern = a.input
            frames = FramePattern(pattern).existing_frames()[:a.frames]
            label = pattern
        else:
            from quieten import synthetic
            shot = synthetic.make_shot(a.width, a.height, a.frames, camera="pan", seed=3)
            pattern = str(Path(tmp) / "in" / "s.####.exr")
            shot.write(Path(tmp) / "in", "s.####.exr", layout="cycles", guides=True,
                       light_aovs=True, reference=False, truth=False)
            frames = list(range(1, a.frames + 1))
            label = f"synthetic {a.width}x{a.height} Cycles layout, every layer"
        if len(frames) < 2:
            sys.exit("need at least 2 frames")
        parts = len(exr.read_header(FramePattern(pattern).path(frames[0])).parts)
        label += f" ({parts} parts)" + (f", flags {' '.join(extra)}" if extra else "")
        label += "; quieten " + _options(pattern, frames, tmp, extra)
        res = measure(a, pattern, frames, tmp)
    print(report(res, label))
    if a.json:
        Path(a.json).write_text(json.dumps(dict(res, shot=label), indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
