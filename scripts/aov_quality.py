#!/usr/bin/env python3
"""Light AOVs on fast_object: each light pass co-denoised with the beauty (--light-aov) against
the same pass denoised alone (its own --pass, its own statistics), frames 3-12.

    python scripts/aov_quality.py [--update-docs] [--data DIR] [--work DIR]

Input: ../shared/data/cycles/fast_object/noisy_016spp (Combined and the four light passes
Diffuse/Glossy Direct/Indirect). References: reference_passes/ holds, per frame, the mean over
the reference parts of Combined and of the four light passes (one mean, not two groups: the
per-pass scores are plain relMSE against it, biased up by the reference's own noise, the same
amount for both runs; Combined is also scored with the two-group estimate of reference/a, b).

Reported:
  * per light AOV: relMSE of the noisy input, co-denoised, denoised alone, and the ratio;
  * the sum of the four light passes (co-denoised, and denoised alone) against the sum of their
    references. The beauty cannot be rebuilt from these four: Combined = sum of the light
    passes TIMES their colour passes (Diffuse/Glossy Color), which were dropped from the
    shared data, plus the emission and environment passes, dropped too (README). So "the
    beauty rebuilt from co-denoised AOVs" is measured as that sum of the four;
  * the beauty (Combined) denoised with and without AOVs: it must be the same (its weights
    are its own), checked bit for bit.
Runs: one denoise with the four as light AOVs, one with the five layers as passes of their own.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import CYCLES_BASE, CYCLES_FRAMES, DATA, machine_line, read_rgb, update_docs

L = "ViewLayer."
LIGHT = [L + n for n in ("Diffuse Direct", "Diffuse Indirect", "Glossy Direct",
                         "Glossy Indirect")]
SHOT = "fast_object"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--work", type=Path, default=None, help="keep the outputs here")
    ap.add_argument("--update-docs", action="store_true",
                    help="replace the block light-aovs-quality of docs/benchmarks.md")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    from quieten import metrics
    from quieten.device import Device
    from quieten.shot.run import denoise
    from quieten.settings import Settings

    d = a.data / "cycles" / SHOT
    if not (d / "reference_passes").is_dir():
        print(f"{d}/reference_passes not found", file=sys.stderr)
        return 2
    work = a.work or Path(tempfile.mkdtemp(prefix="aov_quality_"))
    frames = list(range(CYCLES_FRAMES[0], CYCLES_FRAMES[1] + 1))
    inp = str(d / "noisy_016spp" / f"{SHOT}.####.exr")
    device = Device()
    base = dict(input=inp, frames=f"{frames[0]}-{frames[-1]}", **CYCLES_BASE)
    co, alone = work / "co" / "o.####.exr", work / "alone" / "o.####.exr"
    t0 = time.perf_counter()
    denoise(Settings(output=str(co), light_aovs=list(LIGHT), **base), device=device)
    t_co = time.perf_counter() - t0
    t0 = time.perf_counter()
    denoise(Settings(output=str(alone), **{**base, "passes": [L + "Combined"] + LIGHT}),
            device=device)
    t_alone = time.perf_counter() - t0

    fn = lambda t: f"{SHOT}.{t:04d}.exr"
    base_json = json.loads((d / "baselines.json").read_text())
    parts = base_json["reference_parts"]
    ga, gb = parts[:len(parts) // 2], parts[len(parts) // 2:]
    rows, sums = {}, {"noisy": [], "co": [], "alone": []}
    beauty = {"co": [], "alone": []}
    same_beauty = True
    for t in frames:
        refp = d / "reference_passes" / fn(t)
        tot_ref = 0.0
        tot = {"noisy": 0.0, "co": 0.0, "alone": 0.0}
        for n in LIGHT:
            ref = read_rgb(refp, n)
            got = {"noisy": read_rgb(d / "noisy_016spp" / fn(t), n),
                   "co": read_rgb(co.parent / fn(t).replace(SHOT, "o"), n),
                   "alone": read_rgb(alone.parent / fn(t).replace(SHOT, "o"), n)}
            for k, v in got.items():
                rows.setdefault(n, {}).setdefault(k, []).append(metrics.relmse(v, ref))
                tot[k] = tot[k] + v
            tot_ref = tot_ref + ref
        for k in sums:
            sums[k].append(metrics.relmse(tot[k], tot_ref))
        ra = np.mean([read_rgb(d / "reference" / p / fn(t), L + "Combined") for p in ga], 0)
        rb = np.mean([read_rgb(d / "reference" / p / fn(t), L + "Combined") for p in gb], 0)
        bc = read_rgb(co.parent / fn(t).replace(SHOT, "o"), L + "Combined")
        bl = read_rgb(alone.parent / fn(t).replace(SHOT, "o"), L + "Combined")
        same_beauty &= bool(np.array_equal(bc, bl))
        beauty["co"].append(metrics.relmse_unbiased(bc, ra, rb))
        beauty["alone"].append(metrics.relmse_unbiased(bl, ra, rb))

    mean = lambda v: float(np.mean(v))
    rep = {"frames": frames, "per_aov": {n: {k: mean(v) for k, v in r.items()}
                                         for n, r in rows.items()},
           "sum_of_four": {k: mean(v) for k, v in sums.items()},
           "beauty_two_group": {k: mean(v) for k, v in beauty.items()},
           "beauty_bit_identical": same_beauty, "seconds": {"co": t_co, "alone": t_alone}}
    cmd = "python scripts/aov_quality.py" + (" --update-docs" if a.update_docs else "")
    lines = [
        f"fast_object, 16 spp, frames {frames[0]}-{frames[-1]}, the defaults (r = 2, NLM stage "
        "4, Pref, Vector, the Denoising guides). relMSE (mean over frames) against "
        "`reference_passes/` (the mean of the reference parts: plain relMSE, biased up by the "
        "reference's own noise by the same amount in every column). " + machine_line(device, cmd),
        "",
        "| light AOV | noisy | co-denoised (`--light-aov`) | alone (own `--pass`) | co / alone |",
        "|---|---|---|---|---|"]
    for n, r in rep["per_aov"].items():
        lines.append(f"| {n.removeprefix(L)} | {r['noisy']:.5f} | {r['co']:.5f} | "
                     f"{r['alone']:.5f} | {r['co'] / r['alone']:.2f} |")
    s = rep["sum_of_four"]
    lines.append(f"| sum of the four | {s['noisy']:.5f} | {s['co']:.5f} | {s['alone']:.5f} | "
                 f"{s['co'] / s['alone']:.2f} |")
    b = rep["beauty_two_group"]
    lines += ["",
              f"Beauty (Combined, two-group relMSE of reference/a, b): {b['co']:.5f} with the "
              f"AOVs co-denoised, {b['alone']:.5f} without; the beauty's pixels are "
              f"{'bit-identical' if same_beauty else 'NOT identical'} in the two runs (its "
              "weights are its own). The beauty cannot be rebuilt from these four passes "
              "(Combined = light passes x colour passes + emission + environment, and those "
              "were dropped from the shared data), so the rebuilt-beauty check is the sum of "
              f"the four against the sum of their references (row above). Wall time for "
              f"frames {frames[0]}-{frames[-1]} with their handles: {t_co:.1f} s co-denoised "
              f"(5 layers, weights once), {t_alone:.1f} s as five passes."]
    md = "\n".join(lines)
    print(md)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(rep, indent=1))
    if a.update_docs:
        update_docs(md, "light-aovs-quality", "Light AOVs: quality")
    return 0


if __name__ == "__main__":
    sys.exit(main())
