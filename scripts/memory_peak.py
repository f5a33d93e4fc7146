"""Peak resident memory of `quieten denoise` against the memory bound it logs (issue 28).

Makes a Cycles-like shot (quieten.synthetic.write_pan_shot: RGBA half beauty, Vector XYZW and
Pref RGB float32, a slow pan), then runs `quieten denoise --radius R` in a subprocess per case
(uncapped, and each `--max-memory` given) and reports each run's peak RSS (ru_maxrss of that
child, os.wait4), the bound the log states (quieten.shot.ring.logged_bound) and whether the
outputs are byte-identical to the uncapped run's. ``--smallest-cap`` adds the smallest cap the
run accepts: the need a far too small cap is refused with, over the planner's headroom (the
case issue 31 found the bound under the peak at).

    .venv/bin/python scripts/memory_peak.py --width 3840 --height 2160 --frames 5 --cap 3G
    .venv/bin/python scripts/memory_peak.py --width 960 --height 540 --smallest-cap
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from quieten.shot.ring import CAP_HEADROOM, logged_bound
from quieten.synthetic import write_pan_shot


def peak_run(args: list[str]) -> tuple[int, int, str]:
    """(exit status, peak RSS bytes of that child, its stderr)."""
    err = tempfile.TemporaryFile()
    proc = subprocess.Popen([sys.executable, "-m", "quieten", *args], stdout=subprocess.DEVNULL,
                            stderr=err)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    err.seek(0)
    return proc.returncode, usage.ru_maxrss * 1024, err.read().decode("utf-8", "replace")


def smallest_cap(shot: Path, out: Path, radius: int) -> str:
    """The smallest --max-memory the run accepts (whole MiB, as an argument): a cap of 1M is
    refused with the need of the smallest band, which the planner fits under CAP_HEADROOM."""
    rc, _, err = peak_run(["denoise", str(shot), "-o", str(out), "--radius", str(radius),
                           "--max-memory", "1M"])
    need = logged_bound(err)
    if rc != 2 or need is None:
        raise SystemExit(f"a 1M cap was not refused with its need (exit {rc}):\n{err[-2000:]}")
    return f"{int(need / CAP_HEADROOM / 2 ** 20) + 1}M"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--width", type=int, default=3840)
    ap.add_argument("--height", type=int, default=2160)
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--radius", type=int, default=2)
    ap.add_argument("--cap", action="append", default=[], help="a --max-memory case (repeatable)")
    ap.add_argument("--smallest-cap", action="store_true",
                    help="add the smallest --max-memory the run accepts as a case")
    ap.add_argument("--dir", help="work folder (default: a temporary one)")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(dir=a.dir) as tmp:
        tmp = Path(tmp)
        shot = write_pan_shot(tmp, a.width, a.height, a.frames)
        print(f"shot {a.width}x{a.height}, {a.frames} frames, radius {a.radius}")
        outs = {}
        caps = a.cap + ([smallest_cap(shot, tmp / "refused" / "o.####.exr", a.radius)]
                        if a.smallest_cap else [])
        for cap in [None] + caps:
            name = "uncapped" if cap is None else f"cap{cap}"
            out = tmp / name / "o.####.exr"
            cmd = ["denoise", str(shot), "-o", str(out), "--radius", str(a.radius)]
            cmd += ["--max-memory", cap] if cap else []
            rc, peak, err = peak_run(cmd)
            bound = logged_bound(err)
            outs[name] = [p.read_bytes() for p in sorted(out.parent.glob("o.*.exr"))]
            same = "" if cap is None or rc != 0 else (
                ", output byte-identical to uncapped" if outs[name] == outs["uncapped"]
                else ", OUTPUT DIFFERS from uncapped")
            logged = (f"logged bound {bound / 2 ** 20:.1f} MiB (peak / bound {peak / bound:.3f})"
                      if bound else "no bound logged")
            print(f"{name}: exit {rc}, peak RSS {peak / 2 ** 20:.1f} MiB, {logged}{same}")
            if rc != 0:
                print(err[-2000:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
