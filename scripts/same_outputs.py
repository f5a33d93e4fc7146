#!/usr/bin/env python3
"""Outputs byte-identical across a change: record the pixel hashes of a set of runs, compare later.

    python scripts/same_outputs.py record FILE   # before the change (e.g. on main)
    python scripts/same_outputs.py compare FILE  # after: exit 1 naming every run that moved

The runs cover every option that changes the path: a Cycles-layout synthetic shot with every
layer (albedo, normals, Pref, vectors, ids, light passes), panning, a light switch, through the
defaults, the paper's rules and filter, light AOVs and their distances, radius 0, bilinear reads,
demodulation, the stage-3 centre, no stage 4, and a banded run under a memory cap. The hashes
are of each output frame's pixels (every channel), so a header's timestamp does not count. They
depend on the device and the ISA PoCL builds for: compare on the machine that recorded.
"""
import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

import quieten
from quieten import exr, synthetic

RUNS = {
    "defaults": {},
    "radius 1": {"radius": 1},
    "radius 0": {"radius": 0},
    "rules goddard": {"rules": "goddard"},
    "spatial goddard": {"spatial_filter": "goddard"},
    "no spatial": {"spatial": False},
    "bilinear": {"read": "bilinear"},
    "demodulate": {"demodulate": "ViewLayer.Denoising Albedo"},
    "light aov": {"light_aovs": ["ViewLayer.Diffuse Direct", "ViewLayer.Glossy Direct"]},
    "light aov max": {"light_aovs": ["ViewLayer.Diffuse Direct", "ViewLayer.Glossy Direct"], "aov_distance": "max"},
    "mu blend": {"mu": "blend"},
    "texture 0": {"texture": 0.0},
    "banded": {"max_device_memory": "4M"},
}


def _shot(folder: Path) -> str:
    shot = synthetic.make_shot(96, 64, 7, camera="pan", light="switch", seed=3)
    shot.write(folder, "s.####.exr", layout="cycles", guides=True, light_aovs=True,
               reference=False, truth=False)
    return str(folder / "s.####.exr")


def _hash(path: Path) -> str:
    h = hashlib.sha256()
    for part in exr.read_exr(path).parts:
        for name in sorted(part.channels):
            h.update(name.encode())
            h.update(np.ascontiguousarray(part.pixels(name)).tobytes())
    return h.hexdigest()


def run_all(only=None) -> dict:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        src = _shot(Path(tmp) / "in")
        for name, knobs in RUNS.items():
            if only and name not in only:
                continue
            dst = Path(tmp) / name.replace(" ", "_") / "o.####.exr"
            quieten.denoise(src, str(dst), **knobs)
            out[name] = {p.name: _hash(p) for p in sorted(dst.parent.glob("*.exr"))}
            print(f"{name}: {len(out[name])} frames", file=sys.stderr, flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["record", "compare"])
    ap.add_argument("file", type=Path)
    ap.add_argument("--only", action="append", choices=sorted(RUNS), help="one run (repeatable)")
    a = ap.parse_args(argv)
    got = run_all(a.only)
    if a.mode == "record":
        a.file.write_text(json.dumps(got, indent=1))
        print(f"recorded {len(got)} runs in {a.file}")
        return 0
    want = json.loads(a.file.read_text())
    moved = [n for n in got if got[n] != want.get(n)]
    for n in moved:
        frames = [f for f in got[n] if got[n][f] != want.get(n, {}).get(f)]
        print(f"MOVED {n}: frames {frames}")
    print(f"{len(got) - len(moved)}/{len(got)} runs byte-identical")
    return 1 if moved else 0


if __name__ == "__main__":
    sys.exit(main())
