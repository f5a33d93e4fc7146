#!/usr/bin/env python3
"""Stage 2b's spatial noise variance and stage 3's few-sample variance against the truth.

    QUIETEN_CORPUS=/work/corpus python scripts/variance_truth.py --shots light_change thin_fence

For each Cycles shot (two independent reference groups a and b of SPP_GROUP samples each) and
frame: the window as the pipeline gathers it (scripts/harness.py Gathered), the float64 reference
acceptance on it (quieten.reference.acceptance), and per pixel the number n of accepted samples
(weight >= 1/2). Over the pixels with each n: the mean of the accepted samples' sample variance
(ddof 1), of stage 2b's noise_var, and of the true variance of one 16-spp sample,
(a - b)^2 / 2 * SPP_GROUP / 16 (a - b has twice one group's variance). Means over pixels and
RGB; a ratio above 1 is an overestimate. docs/hard_shots.md ("The smooth variance rule ...").
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import Gathered, shot_by_key  # noqa: E402


def rows_of(key: str, frames: list[int] | None, device) -> dict[int, list[float]]:
    """n -> [pixels, sum of sample var, sum of noise_var, sum of true var] over the frames."""
    from quieten.reference.acceptance import acceptance
    shot = shot_by_key(key, Path("/tmp/variance_truth"))
    spp = json.loads((Path(shot.input).parent.parent / "baselines.json").read_text())
    group, noisy = spp["reference_spp_per_part"], spp["noisy_spp"]
    g = Gathered(shot, device)
    rows: dict[int, list[float]] = {}
    for f in frames or shot.frames:
        s, v, _ = g.window(f)
        s = np.asarray(s, np.float64)[:, :3]
        w, _, nv, _ = acceptance(s, np.asarray(v))
        acc = w >= 0.5
        n = acc.sum(0)
        with np.errstate(invalid="ignore", divide="ignore"):
            sv = np.nanvar(np.where(acc[:, None], s, np.nan), 0, ddof=1)
        true = (shot.ref_a[f][:3] - shot.ref_b[f][:3]) ** 2 / 2 * group / noisy
        for k in range(2, s.shape[0] + 1):
            m = n == k
            if m.any():
                r = rows.setdefault(k, [0, 0.0, 0.0, 0.0])
                r[0] += int(m.sum())
                r[1] += float(sv[:, m].mean(0).sum())
                r[2] += float(nv[:3][:, m].mean(0).sum())
                r[3] += float(true[:, m].mean(0).sum())
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shots", nargs="+", required=True, help="Cycles shot names (data or corpus)")
    ap.add_argument("--frames", type=int, nargs="*", help="frames (default: the shot's scored)")
    a = ap.parse_args(argv)
    from quieten.device import Device
    dev = Device()
    print("| shot | n | pixels | sample var / true | noise_var / true | true var |")
    print("|---|---|---|---|---|---|")
    for key in a.shots:
        for k, (c, svs, nvs, ts) in sorted(rows_of(key, a.frames, dev).items()):
            print(f"| {key} | {k} | {c} | {svs / ts:.2f} | {nvs / ts:.2f} | {ts / c:.3g} |",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
