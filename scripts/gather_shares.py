#!/usr/bin/env python3
"""What the float64 stage-2 reference gathers on a Cycles shot: per window slot, the share of
the centre frame's pixels whose traced sample is valid, with and without the identifier test,
and per ``--hidden`` value (chains that cross frames where their point is hidden).

    QUIETEN_CORPUS=/work/corpus python scripts/gather_shares.py --shots thin_fence refraction \\
        fast_object --frames 6 --radius 2 --hidden 0 1 2

The shot's own Combined, Vector (cycles convention, exactly-zero vectors unknown as the
pipeline's auto takes them) and Pref, nearest reads, the pipeline's identifier threshold
(Settings' id_threshold + 0.5 footprint). ``bias``: over the accepted samples of the slot, the
mean of (ref_s - ref_t)^2 / (ref_t^2 + 0.01) on the clean references' luminance (ref_s read
where the sample was read, ref_t at the centre pixel): how much a sample's true colour differs
from the pixel's (a hidden point's occluder read in its place shows up here); ``new`` the bias
of the samples a --hidden value adds over --hidden 0 alone. A slot whose frame has no reference
prints '-'.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from harness import shot_by_key  # scripts/ is on sys.path

from quieten import motion as M
from quieten.exr import read_exr
from quieten.reference.temporal_gather import temporal_gather
from quieten.settings import Settings

NEAREST_RELATIVE = 0.5   # GatherOptions' ident_relative for nearest reads (the default read)


def frame_inputs(shot, t: int):
    """(colour (3,H,W), Motion, Pref (CI,H,W)) of frame t, or None where the frame is absent."""
    path = Path(shot.input.replace("####", f"{t:04d}"))
    if not path.is_file():
        return None
    im = read_exr(path)
    colour = im.get_pass(shot.layer)[:3].astype(np.float32)
    vec = M.to_internal("cycles", im.get_pass(shot.base["motion"]), zero_vectors="invalid")
    return colour, vec, im.get_pass(shot.base["ident"]).astype(np.float32)


def window(shot, t: int, r: int):
    """The reference gather's arguments for centre frame t, radius r (absent frames: zeros)."""
    frames = [frame_inputs(shot, t + k) for k in range(-r, r + 1)]
    first = next(f for f in frames if f is not None)

    def stack(get):
        return np.stack([get(f) if f is not None else np.zeros_like(get(first)) for f in frames])

    return (stack(lambda f: f[0]), np.array([f is not None for f in frames]),
            stack(lambda f: f[1].forward), stack(lambda f: f[1].forward_valid),
            stack(lambda f: f[1].backward), stack(lambda f: f[1].backward_valid),
            stack(lambda f: f[2]))


def luminance(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, np.float64)[:3].mean(0)


def clean_samples(shot, t: int, r: int, args, **kw) -> np.ndarray | None:
    """The clean references gathered along the same chains (S, H, W), NaN where a frame has none."""
    refs = [shot.reference(t + k) if (t + k) in shot.ref_a else None for k in range(-r, r + 1)]
    first = next((x for x in refs if x is not None), None)
    if first is None:
        return None
    vals = np.stack([luminance(x)[None] if x is not None else np.full((1,) + first.shape[1:], np.nan)
                     for x in refs])
    return temporal_gather(vals, *args[1:], **kw)[0][:, 0]


def shares(shot, t: int, r: int, hidden: list[int], threshold: float) -> list[dict]:
    """One row per (identifier, hidden) setting: valid share and bias per slot."""
    args = window(shot, t, r)
    centre = luminance(shot.reference(t)) if t in shot.ref_a else None
    rows, base_valid = [], None
    settings = [("none", 0)] + [("Pref", h) for h in hidden]
    for name, h in settings:
        kw = dict(ident_mode="distance", ident_threshold=threshold,
                  ident_relative=NEAREST_RELATIVE, hidden=h)
        a = list(args)
        if name == "none":
            a[6] = None
        valid = temporal_gather(*a, **kw)[1].astype(bool)
        row = {"ident": name, "hidden": h, "valid": valid.mean(axis=(1, 2)).tolist()}
        if centre is not None:
            clean = clean_samples(shot, t, r, a, **kw)
            err = (clean - centre[None]) ** 2 / (centre[None] ** 2 + 0.01)
            row["bias"] = [float(np.nanmean(e[v])) if v.any() and np.isfinite(e[v]).any() else None
                           for e, v in zip(err, valid)]
            if name == "Pref" and base_valid is not None:
                new = valid & ~base_valid
                row["new"] = [float(np.nanmean(e[n])) if n.any() and np.isfinite(e[n]).any() else None
                              for e, n in zip(err, new)]
        if name == "Pref" and h == 0:
            base_valid = valid
        rows.append(row)
    return rows


def fmt(xs, digits=2) -> str:
    return " ".join("-" if x is None else f"{x:.{digits}f}" if digits else f"{x:.1e}" for x in xs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+", default=["thin_fence", "refraction", "fast_object"])
    ap.add_argument("--frames", nargs="+", type=int, default=[6])
    ap.add_argument("--radius", type=int, default=2)
    ap.add_argument("--hidden", nargs="+", type=int, default=[0, 1, 2])
    a = ap.parse_args(argv)
    threshold = Settings().id_threshold
    with tempfile.TemporaryDirectory() as tmp:
        for key in a.shots:
            shot = shot_by_key(key, Path(tmp))
            for t in a.frames:
                for row in shares(shot, t, a.radius, a.hidden, threshold):
                    line = (f"{key} frame {t} r={a.radius} ident={row['ident']:4s} "
                            f"hidden={row['hidden']}: valid {fmt(row['valid'])}")
                    if "bias" in row:
                        line += f" | bias {fmt(row['bias'], 0)}"
                    if "new" in row:
                        line += f" | new {fmt(row['new'], 0)}"
                    print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
