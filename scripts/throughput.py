#!/usr/bin/env python3
"""Shot throughput: frames per second and peak host memory, with and without I/O overlap.

Each run is a fresh process (so its peak RSS, VmHWM, is its own) that opens the device, warms
the kernel programs on one frame, then times ``denoise`` of the whole shot in one of two modes:
``--compare overlap`` (the default) ``Settings.io_overlap`` on or off; ``--compare exr-threads``
OpenEXR's chunk threads as the pipeline sets them (``quieten.exr.use_cpus``: the job's CPUs)
or 0 (the bindings' default: every chunk in the calling thread), I/O overlap on. Modes alternate
run by run so that load drift on a shared machine falls on both alike; the table gives medians
of --repeat runs.

    python scripts/throughput.py --width 640 --height 360 --frames 12 --radius 2 --repeat 3
    python scripts/throughput.py --input render/shot.####.exr --pass ViewLayer.Combined \\
        --id ViewLayer.Pref --motion ViewLayer.Vector --motion-convention cycles --json t.json
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time


def _child(spec: dict) -> dict:
    """One measured run, in its own process."""
    import resource
    from quieten.device import Device
    from quieten.shot.run import denoise
    from quieten.progress import Progress
    from quieten.settings import Settings
    import logging
    logging.getLogger("quieten").setLevel(logging.WARNING)
    if spec.get("exr_threads") is not None:   # the baseline of --compare exr-threads
        from quieten.exr import ENV_EXR_THREADS
        os.environ[ENV_EXR_THREADS] = str(spec["exr_threads"])
    device = Device(spec["device"])
    base = dict(input=spec["input"], passes=spec["passes"] or [""], ident=spec["ident"],
                motion=spec["motion"], motion_convention=spec["motion_convention"],
                radius=spec["radius"], window=spec["window"], io_overlap=spec["io_overlap"],
                device=spec["device"])
    quiet = Progress(1, stream=open(os.devnull, "w"), tty=False)
    # programs built and cached before the clock starts: the table is about the shot loop
    denoise(Settings(output=os.path.join(spec["scratch"], "warm", "w.####.exr"),
                     frames=str(spec["first"]), **base), device=device, progress=quiet)
    t0 = time.perf_counter()
    res = denoise(Settings(output=spec["output"], frames=spec["frames"], **base), device=device,
                  progress=quiet)
    wall = time.perf_counter() - t0
    with open("/proc/self/status") as fh:
        hwm = next(int(l.split()[1]) for l in fh if l.startswith("VmHWM")) * 1024
    ru = resource.getrusage(resource.RUSAGE_SELF)
    return {"frames": len(res.written), "seconds": wall, "fps": len(res.written) / wall,
            "peak_bytes": hwm, "cpu_seconds": ru.ru_utime + ru.ru_stime,
            "device": device.info.name}


def _run_child(spec: dict) -> dict:
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"measured run failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_argument_group("shot (synthetic unless --input)")
    src.add_argument("--input", metavar="PATTERN", help="an EXR frame pattern to denoise")
    src.add_argument("--pass", dest="passes", action="append", metavar="NAME")
    src.add_argument("--id", dest="ident", metavar="NAME", help="(synthetic default: Pref)")
    src.add_argument("--motion", metavar="NAME", help="(synthetic default: motion)")
    src.add_argument("--motion-convention", default="forward")
    src.add_argument("--frames", type=int, default=12, help="synthetic: shot length; "
                     "--input: the first N frames (default 12)")
    src.add_argument("--width", type=int, default=640)
    src.add_argument("--height", type=int, default=360)
    ap.add_argument("--radius", type=int, default=2)
    ap.add_argument("--window", type=int, default=7)
    ap.add_argument("--device")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--compare", choices=["overlap", "exr-threads"], default="overlap",
                    help="the two modes timed (module docstring)")
    ap.add_argument("--json", metavar="FILE", help="also write the runs and medians here")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    return ap


def _shot(a, tmp: str) -> tuple[str, list[int], str | None, str | None, str]:
    """(pattern, frames, id layer, motion layer, label): --input's first frames, else a
    synthetic pan written to ``tmp``."""
    from quieten.frames import FramePattern
    if a.input:
        frames = FramePattern(a.input).existing_frames()[:a.frames]
        if not frames:
            sys.exit(f"{a.input}: no frames found")
        return a.input, frames, a.ident, a.motion, f"{a.input}"
    from quieten import synthetic
    shot = synthetic.make_shot(a.width, a.height, a.frames, camera="pan", spp=8, seed=1)
    pattern = str(shot.write(tmp, "s.####.exr", layout="simple", reference=False,
                             truth=False)["noisy"])
    return (pattern, list(range(1, a.frames + 1)), a.ident if a.ident is not None else "Pref",
            a.motion if a.motion is not None else "motion", f"synthetic {a.width}x{a.height} pan")


def _timed_runs(a, spec: dict, tmp: str) -> tuple[list[str], dict]:
    """(the two modes, their runs): a.repeat rounds, the order alternating round by round."""
    if a.compare == "overlap":
        modes = {"io overlap on": dict(io_overlap=True), "io overlap off": dict(io_overlap=False)}
    else:
        modes = {"exr threads: CPUs": dict(io_overlap=True),
                 "exr threads: 0": dict(io_overlap=True, exr_threads=0)}
    names = list(modes)
    runs = {m: [] for m in names}
    for i in range(a.repeat):
        for m in names if i % 2 == 0 else names[::-1]:
            out = os.path.join(tmp, f"out-{names.index(m)}-{i}", "o.####.exr")
            r = _run_child(dict(spec, **modes[m], output=out))
            runs[m].append(r)
            print(f"  run {i + 1}/{a.repeat} {m}: {r['fps']:.3f} fps, {r['seconds']:.2f} s, "
                  f"peak {r['peak_bytes'] / 2**20:.0f} MiB", file=sys.stderr)
    return names, runs


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    if a.child:
        print(json.dumps(_child(json.loads(a.child))))
        return 0

    with tempfile.TemporaryDirectory(prefix="quieten-throughput-") as tmp:
        pattern, frames, ident, mot, label = _shot(a, tmp)
        spec = dict(input=pattern, passes=a.passes, ident=ident, motion=mot,
                    motion_convention=a.motion_convention, radius=a.radius, window=a.window,
                    device=a.device, first=frames[0], frames=f"{frames[0]}-{frames[-1]}",
                    scratch=tmp)
        names, runs = _timed_runs(a, spec, tmp)

    med = {}
    for m, rs in runs.items():
        med[m] = {k: statistics.median(r[k] for r in rs)
                  for k in ("fps", "seconds", "peak_bytes", "cpu_seconds")}
    device = runs[names[0]][0]["device"]
    print(f"shot: {label}, {len(frames)} frames, passes {a.passes or ['(default)']}, id {ident}, "
          f"motion {mot}, r={a.radius}, K={a.window}; device {device}; "
          f"medians of {a.repeat} runs")
    print(f"{'mode':<20}{'fps':>8}{'s/shot':>9}{'peak RSS MiB':>14}{'CPU s':>8}   fps of each run")
    for m in names:
        e = med[m]
        each = ", ".join(f"{r['fps']:.3f}" for r in runs[m])
        print(f"{m:<20}{e['fps']:>8.3f}{e['seconds']:>9.2f}{e['peak_bytes'] / 2**20:>14.0f}"
              f"{e['cpu_seconds']:>8.1f}   {each}")
    gain = med[names[1]]["seconds"] / med[names[0]]["seconds"] - 1
    print(f"{a.compare}: shot time {med[names[0]]['seconds']:.2f} s ({names[0]}) vs "
          f"{med[names[1]]['seconds']:.2f} s ({names[1]}): {names[0]} "
          f"{'faster' if gain > 0 else 'slower'} by {abs(gain) * 100:.1f} %")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"shot": label, "frames": len(frames), "radius": a.radius,
                       "window": a.window, "device": device, "repeat": a.repeat,
                       "compare": a.compare, "modes": names, "runs": runs, "median": med,
                       "speedup": gain}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
