"""Peak resident memory of `quieten denoise` against the memory bound it logs (issue 28).

Makes a Cycles-like shot with numpy (RGBA half beauty, Vector XYZW and Pref RGB float32, a slow
pan), then runs `quieten denoise --radius R` in a subprocess per case (uncapped, and each
`--max-memory` given) and reports each run's peak RSS (ru_maxrss of that child, os.wait4), the
bound the log states and whether the outputs are byte-identical to the uncapped run's.

    .venv/bin/python scripts/memory_peak.py --width 3840 --height 2160 --frames 5 --cap 3G
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import OpenEXR

from quieten import motion

# the figure the log states (quieten.shot.ring.MemoryBudget.describe)
BOUND_RE = re.compile(r"memory bound: peak ([\d.]+) MiB")


def write_shot(folder: Path, width: int, height: int, frames: int, seed: int = 1) -> Path:
    """frames s.0001.exr...: a smooth textured image panning 1 px/frame right, with noise."""
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    fwd = np.zeros((2, height, width), np.float32)
    fwd[0] = 1.0  # every pixel lands 1 px to the right in the next frame
    vec = motion.from_internal("cycles", fwd, -fwd)
    L = "ViewLayer."
    for t in range(frames):
        u = xs - t
        clean = np.stack([0.5 + 0.4 * np.sin(u / 37.0), 0.5 + 0.4 * np.cos(ys / 23.0),
                          0.5 + 0.2 * np.sin((u + ys) / 51.0)])
        noisy = (clean * rng.gamma(4.0, 0.25, clean.shape)).astype(np.float16)
        pref = np.stack([u / width, ys / height, np.zeros_like(u)]).astype(np.float32)
        one = np.ones((height, width), np.float16)
        parts = [(L + "Combined", {L + "Combined." + c: noisy[k] for k, c in enumerate("RGB")}
                  | {L + "Combined.A": one}),
                 (L + "Vector", {L + "Vector." + c: vec[k] for k, c in enumerate("XYZW")}),
                 (L + "Pref", {L + "Pref." + c: pref[k] for k, c in enumerate("RGB")})]
        head = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                "BlenderMultiChannel": "Blender V2.55.1 and newer"}
        OpenEXR.File([OpenEXR.Part(dict(head), {k: np.ascontiguousarray(v) for k, v in ch.items()}, n)
                      for n, ch in parts]).write(str(folder / f"s.{t + 1:04d}.exr"))
    return folder / "s.####.exr"


def peak_run(args: list[str]) -> tuple[int, int, str]:
    """(exit status, peak RSS bytes of that child, its stderr)."""
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen([sys.executable, "-m", "quieten", *args], stdout=subprocess.DEVNULL,
                            stderr=err)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    err.seek(0)
    return proc.returncode, usage.ru_maxrss * 1024, err.read().decode("utf-8", "replace")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=3840)
    ap.add_argument("--height", type=int, default=2160)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--radius", type=int, default=2)
    ap.add_argument("--cap", action="append", default=[], help="a --max-memory case (repeatable)")
    ap.add_argument("--dir", help="work folder (default: a temporary one)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(dir=a.dir) as tmp:
        tmp = Path(tmp)
        shot = write_shot(tmp, a.width, a.height, a.frames)
        print(f"shot {a.width}x{a.height}, {a.frames} frames, radius {a.radius}")
        outs = {}
        for cap in [None] + a.cap:
            name = "uncapped" if cap is None else f"cap{cap}"
            out = tmp / name / "o.####.exr"
            cmd = ["denoise", str(shot), "-o", str(out), "--radius", str(a.radius)]
            cmd += ["--max-memory", cap] if cap else []
            rc, peak, err = peak_run(cmd)
            m = BOUND_RE.search(err)
            bound = float(m.group(1)) * 2 ** 20 if m else None
            outs[name] = [p.read_bytes() for p in sorted(out.parent.glob("o.*.exr"))]
            same = "" if cap is None else (
                ", output byte-identical to uncapped" if outs[name] == outs["uncapped"]
                else ", OUTPUT DIFFERS from uncapped")
            logged = f"logged bound {bound / 2 ** 30:.2f} GiB ({peak / bound:.3f}x)" \
                if bound else "no bound logged"
            print(f"{name}: exit {rc}, peak RSS {peak / 2 ** 30:.2f} GiB, {logged}{same}")
            if rc != 0:
                print(err[-2000:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
