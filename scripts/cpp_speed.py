#!/usr/bin/env python3
"""The author's C++ (goddardl/temporalDenoise) built and timed on this machine: the per-pixel
rate that scripts/speed.py's "x the C++" and scripts/quality.py's C++ row use
(harness.CPP_SECONDS_512).

    python scripts/cpp_speed.py --source ~/src/temporalDenoise --rounds 3
    python scripts/cpp_speed.py --source DIR --flags=-O2 --flags="-O3 -march=native" --json build/cpp.json

DIR is a checkout of https://github.com/goddardl/temporalDenoise (commit a25cead: src/,
include/, images/). Each flag set is compiled with g++ as the project's README does (its own
line has no -O: the "-O0" build), then `denoise -n 5 -i SEQ` (5 samples, 512x512, the defaults
K=7, alpha 0.005, beta 5, aggressive) runs in DIR, the builds alternating round by round so that
a slow minute falls on all of them. Wall seconds include its PPM reads and its per-pixel
progress line, as a user running it sees. Each output (a 24-bit BMP, truncated 8-bit values) is
compared with the stored reference_cpp_n5.ppm of ../shared/data/goddard/seqN (the same program:
at most one level apart, from truncation against rounding).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import DATA, read_ppm  # noqa: E402


def read_bmp(path: Path) -> np.ndarray:
    """A 24-bit uncompressed BMP as an (H, W, 3) RGB uint8 array, top row first."""
    raw = Path(path).read_bytes()
    if raw[:2] != b"BM":
        raise ValueError(f"{path}: not a BMP file")
    offset = int.from_bytes(raw[10:14], "little")
    width = int.from_bytes(raw[18:22], "little", signed=True)
    height = int.from_bytes(raw[22:26], "little", signed=True)
    bits = int.from_bytes(raw[28:30], "little")
    if bits != 24:
        raise ValueError(f"{path}: {bits}-bit BMP, expected 24")
    stride = (width * 3 + 3) // 4 * 4
    rows = np.frombuffer(raw, np.uint8, count=stride * abs(height), offset=offset)
    img = rows.reshape(abs(height), stride)[:, :width * 3].reshape(abs(height), width, 3)
    img = img[:, :, ::-1]                          # BGR -> RGB
    return img[::-1] if height > 0 else img        # positive height: bottom row first


def build(source: Path, flags: str, out: Path) -> Path:
    """g++ FLAGS -o OUT -I include/ src/*.cpp (the project's README line plus FLAGS)."""
    cpp = sorted(str(p) for p in (source / "src").glob("*.cpp"))
    if not cpp:
        raise SystemExit(f"{source}: no src/*.cpp (a checkout of goddardl/temporalDenoise?)")
    cmd = ["g++", *shlex.split(flags), "-o", str(out), "-I", str(source / "include"), *cpp]
    subprocess.run(cmd, check=True)
    return out


def run_once(binary: Path, source: Path, seq: int, out: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([str(binary), "-n", "5", "-i", str(seq), "-o", str(out)], cwd=source,
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--source", type=Path, required=True,
                    help="a checkout of goddardl/temporalDenoise")
    ap.add_argument("--flags", action="append",
                    help="a g++ flag set, one build each; repeat it, written --flags=-O2 "
                         "(default: -O0, -O2 and '-O3 -march=native')")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--sequence", type=int, default=0, help="the author's demo sequence")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    args.flags = args.flags or ["-O0", "-O2", "-O3 -march=native"]
    source = args.source.resolve()
    ref_path = args.data / "goddard" / f"seq{args.sequence}" / "reference_cpp_n5.ppm"
    reference = np.moveaxis(read_ppm(ref_path), 0, -1) if ref_path.exists() else None   # (H, W, 3)

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        binaries = {f: build(source, f, tmp / f"denoise{i}") for i, f in enumerate(args.flags)}
        times = {f: [] for f in args.flags}
        diffs = {}
        for _ in range(args.rounds):
            for f, binary in binaries.items():
                out = tmp / f"out{args.flags.index(f)}.bmp"
                times[f].append(run_once(binary, source, args.sequence, out))
                if reference is not None:
                    d = np.abs(read_bmp(out).astype(int) - reference.astype(int))
                    diffs[f] = (int(d.max()), float(d.mean()))

    rows = []
    print(f"author's C++, n=5, 512x512, sequence {args.sequence}; medians of {args.rounds} "
          f"interleaved rounds; load {tuple(round(v, 2) for v in os.getloadavg())}")
    print(f"{'g++ flags':20s} {'median s':>9s} {'kpx/s':>7s}  runs; vs stored reference")
    for f in args.flags:
        med = statistics.median(times[f])
        ref = (f"max |diff| {diffs[f][0]} levels, mean {diffs[f][1]:.3f}" if f in diffs
               else "no reference found")
        print(f"{f:20s} {med:9.2f} {512 * 512 / med / 1e3:7.1f}  "
              f"{', '.join(f'{t:.2f}' for t in times[f])}; {ref}")
        rows.append({"flags": f, "median_s": med, "runs_s": times[f],
                     "px_per_s": 512 * 512 / med,
                     "reference_max_diff": diffs.get(f, (None,))[0]})
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"sequence": args.sequence, "rounds": args.rounds,
                                         "builds": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
