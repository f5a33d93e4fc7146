"""File-size cost of --compression on DWA inputs (issue 13): what lossless-when-needed costs.

Takes frames of a real render (../shared/data/cycles/<shot>/noisy_016spp, Blender's multi-part
layout), re-encodes every part as DWAA (or --codec dwab) as a DWA-compressed render would be,
then denoises them with quieten under each --compression policy and prints the mean output
size per frame against the DWA input's. Untouched channels are also compared bit for bit with
the decoded input, to show what each policy keeps.

    python scripts/compression_cost.py [--shot fast_object] [--frames 3] [--codec dwaa]
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from quieten import exr

from harness import DATA  # noqa: E402 (scripts/ is on sys.path when run as a script)

DATA = DATA / "cycles"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shot", default="fast_object")
    ap.add_argument("--frames", type=int, default=3)
    ap.add_argument("--codec", choices=("dwaa", "dwab"), default="dwaa")
    ap.add_argument("--policies", default="lossless-when-needed,keep,piz,zstd")
    a = ap.parse_args()
    src = DATA / a.shot / "noisy_016spp"
    if not src.is_dir():
        print(f"no shot at {src}", file=sys.stderr)
        return 2
    codec = exr.COMPRESSIONS[a.codec]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "in").mkdir()
        for f in range(1, a.frames + 1):
            img = exr.read_exr(src / f"{a.shot}.{f:04d}.exr")
            for part in img.parts:
                part.header["compression"] = codec
            exr.write_exr_atomic(img, tmp / "in" / f"s.{f:04d}.exr")
        sizes = {"input": np.mean([(tmp / "in" / f"s.{f:04d}.exr").stat().st_size
                                   for f in range(1, a.frames + 1)])}
        exact = {}
        for policy in a.policies.split(","):
            out = tmp / policy
            subprocess.run([sys.executable, "-m", "quieten", "denoise", str(tmp / "in" / "s.####.exr"),
                            "-o", str(out / "s.####.exr"), "--compression", policy, "--radius", "1"],
                           check=True, capture_output=True)
            sizes[policy] = np.mean([(out / f"s.{f:04d}.exr").stat().st_size
                                     for f in range(1, a.frames + 1)])
            src_img = exr.read_exr(tmp / "in" / "s.0002.exr")
            dst_img = exr.read_exr(out / "s.0002.exr")
            same = total = 0
            for ps, pd in zip(src_img.parts, dst_img.parts):
                for n in ps.channel_types:
                    if ps.name == "ViewLayer.Combined" and n[-1] in "RGB":
                        continue  # denoised
                    total += 1
                    same += np.array_equal(ps.pixels(n).view(np.uint8), pd.pixels(n).view(np.uint8))
            exact[policy] = f"{same}/{total}"
    print(f"{a.shot}, {a.frames} frames, every part {a.codec.upper()}; mean size per frame:")
    print("| output | KiB | x input | untouched channels bit-exact |")
    print("|---|---|---|---|")
    print(f"| input ({a.codec.upper()}) | {sizes['input'] / 1024:.0f} | 1.00 | - |")
    for policy in a.policies.split(","):
        print(f"| --compression {policy} | {sizes[policy] / 1024:.0f} | "
              f"{sizes[policy] / sizes['input']:.2f} | {exact[policy]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
