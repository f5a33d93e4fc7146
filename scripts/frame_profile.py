#!/usr/bin/env python3
"""Where a frame's CPU time goes in ``quieten denoise``, by thread and by library (issue 31).

Two child processes run under ``perf record``: one denoises the first N frames REPS times, the
other the first frame REPS times (each after an untimed 1-frame run that builds the programs);
a library's marginal CPU ms per frame is (its samples' time in the first less in the second) /
(REPS (N - 1)). Threads are told apart by what they run: the main thread (its pid), PoCL's
workers (kernels, each a ``<kernel>.so``), OpenEXR's pool (the bindings' library) and the rest
(the reader and writer threads). Sampling starts after the warm run (perf's control fifo), so
imports and program builds are left out. Each child also reports its page faults and CPU
seconds over the timed runs. Needs ``perf`` (linux-tools, 5.10 or later for ``--control``) with
access to the process's samples.

    python scripts/frame_profile.py --input ../shared/data/goddard/seq0/cornell.####.exr
    python scripts/frame_profile.py --input IN.####.exr --frames 8 --reps 3 -- --radius 1
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

KERNEL_PREFIXES = ("nlm", "accept", "temporal", "backward", "spatial", "sanity", "transfer")
OPENEXR = "OpenEXR"


def child(pattern: str, span: str, reps: int, extra: list[str]) -> None:
    """Denoise ``span`` ``reps`` times after a warm run; print page faults and CPU seconds."""
    import logging
    logging.getLogger("quieten").setLevel(logging.WARNING)
    from quieten import cli
    from quieten.args import denoise_settings
    from quieten.device import Device
    from quieten.progress import Progress
    from quieten.shot.run import denoise
    device, out = Device(None), tempfile.mkdtemp(prefix="quieten-profile-")
    first = span.split("-")[0]

    def run(frames: str, tag: str) -> None:
        ns = cli.parse(["denoise", pattern, "-o", f"{out}/{tag}/o.####.exr", "--frames",
                        frames, *extra])
        denoise(denoise_settings(ns), device=device,
                progress=Progress(1, stream=open(os.devnull, "w"), tty=False))
    run(first, "warm")
    _perf_control("enable")   # the samples start here: imports, builds and the warm run left out
    r0 = resource.getrusage(resource.RUSAGE_SELF)
    for i in range(reps):
        run(span, str(i))
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    _perf_control("disable")
    print(json.dumps({"faults": r1.ru_minflt - r0.ru_minflt,
                      "cpu": r1.ru_utime + r1.ru_stime - r0.ru_utime - r0.ru_stime}))


def _perf_control(command: str) -> None:
    """Tell the perf record around this child to enable or disable its sampling (its control
    fifos, named in $QUIETEN_PERF_CTL and $QUIETEN_PERF_ACK; a no-op without them)."""
    ctl, ack = os.environ.get("QUIETEN_PERF_CTL"), os.environ.get("QUIETEN_PERF_ACK")
    if not (ctl and ack):
        return
    with open(ctl, "w") as fh:
        fh.write(command + "\n")
    with open(ack) as fh:
        fh.readline()


def role(pid: str, tid: str, by_library: collections.Counter) -> str:
    """The thread's role from what it ran (module docstring)."""
    total = sum(by_library.values()) or 1
    kernels = sum(v for k, v in by_library.items() if k.startswith(KERNEL_PREFIXES))
    if pid == tid:
        return "main thread"
    if kernels > 0.3 * total:
        return "PoCL workers"
    if sum(v for k, v in by_library.items() if k.startswith(OPENEXR)) > 0.3 * total:
        return "OpenEXR pool"
    return "reader, writer, other"


def parse_samples(text: str) -> dict:
    """``perf script -F pid,tid,period,ip,dso`` output -> {(role, library): nanoseconds}."""
    threads = collections.defaultdict(collections.Counter)
    for line in text.splitlines():
        parts = line.split()
        if len(parts) < 3 or "/" not in parts[0] or not parts[1].isdigit():
            continue
        pid, tid = parts[0].split("/")[:2]
        library = parts[-1].strip("()").rsplit("/", 1)[-1] if parts[-1].startswith("(") \
            else "[unknown]"
        threads[(pid, tid)][library] += int(parts[1])
    out = collections.Counter()
    for (pid, tid), libs in threads.items():
        r = role(pid, tid, libs)
        for library, ns in libs.items():
            out[(r, library)] += ns
    return dict(out)


def profiled(pattern: str, span: str, reps: int, extra: list[str], folder: str) -> tuple:
    """(samples by role and library, the child's report) of one child under perf record."""
    data = os.path.join(folder, f"perf-{span}.data")
    ctl, ack = os.path.join(folder, f"ctl-{span}"), os.path.join(folder, f"ack-{span}")
    os.mkfifo(ctl)
    os.mkfifo(ack)
    cmd = ["perf", "record", "-q", "-F", "999", "-D", "-1", "--control", f"fifo:{ctl},{ack}",
           "-o", data, "--", sys.executable, str(Path(__file__).resolve()), "--child", span,
           "--reps", str(reps), "--input", pattern, "--", *extra]
    env = dict(os.environ, QUIETEN_PERF_CTL=ctl, QUIETEN_PERF_ACK=ack)
    rec = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if rec.returncode != 0:
        sys.exit(f"perf record failed ({rec.returncode}): {rec.stderr.strip()[-400:]}")
    report = json.loads(rec.stdout.strip().splitlines()[-1])
    script = subprocess.run(["perf", "script", "-i", data, "-F", "pid,tid,period,ip,dso", "-G"],
                            capture_output=True, text=True, check=True).stdout
    return parse_samples(script), report


def table(long: dict, short: dict, per: float) -> list[str]:
    """The marginal ms per frame by role, each with its largest libraries."""
    keys = set(long) | set(short)
    diff = {k: (long.get(k, 0) - short.get(k, 0)) / 1e6 / per for k in keys}
    roles = collections.Counter()
    for (r, _), v in diff.items():
        roles[r] += v
    lines = [f"all threads: {sum(roles.values()):.1f} ms"]
    for r, total in roles.most_common():
        libs = sorted(((v, lib) for (rr, lib), v in diff.items() if rr == r), reverse=True)
        lines.append(f"  {r}: {total:.1f} ms (" + ", ".join(
            f"{lib} {v:.1f}" for v, lib in libs[:6] + [x for x in libs[6:] if x[0] < -0.5]
            if abs(v) >= 0.05) + ")")
    return lines


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra = argv[argv.index("--") + 1:] if "--" in argv else []
    argv = argv[:argv.index("--")] if "--" in argv else argv
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--input", metavar="PATTERN", required=True, help="EXR frames")
    ap.add_argument("--frames", type=int, default=8, help="N, the frames of the long run")
    ap.add_argument("--reps", type=int, default=3, help="runs in each process")
    ap.add_argument("--child", metavar="SPAN", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        child(a.input, a.child, a.reps, extra)
        return 0
    from quieten.frames import FramePattern
    frames = FramePattern(a.input).existing_frames()[:a.frames]
    if len(frames) < 2:
        sys.exit("need at least 2 frames")
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="quieten-profile-") as folder:
        long, rl = profiled(a.input, f"{frames[0]}-{frames[-1]}", a.reps, extra, folder)
        short, rs = profiled(a.input, str(frames[0]), a.reps, extra, folder)
    per = a.reps * (len(frames) - 1)
    print(f"{a.input}, {len(frames)} frames less 1, {a.reps} runs each, "
          f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {load:.1f} -> "
          f"{os.getloadavg()[0]:.1f}; marginal CPU per frame (perf samples):")
    print("\n".join(table(long, short, per)))
    print(f"  page faults {(rl['faults'] - rs['faults']) / per:.0f} a frame, process CPU "
          f"{(rl['cpu'] - rs['cpu']) / per * 1e3:.1f} ms a frame (getrusage)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
