#!/usr/bin/env python3
"""Light AOVs on fast_object: each light pass co-denoised with the beauty (--light-aov) against
the same pass denoised alone (its own --pass, its own statistics), frames 3-12.

    python scripts/aov_quality.py [--update-docs] [--data DIR] [--work DIR] [--shot NAME]
        [--no-spatial]

--shot NAME: fast_object (../shared/data) or a hard-shot corpus shot with light passes and
reference_passes/ (QUIETEN_CORPUS: refraction, light_change, thin_fence). --no-spatial: stages
1-3 only (stage 4 skipped in every run), which splits the co / alone ratio by stage.

Input: ../shared/data/cycles/fast_object/noisy_016spp (Combined and the four light passes
Diffuse/Glossy Direct/Indirect). References: reference_passes/ holds, per frame, the mean over
the reference parts of Combined and of the four light passes (one mean, not two groups: the
per-pass scores are plain relMSE against it, biased up by the reference's own noise, the same
amount for both runs; Combined is also scored with the two-group estimate of reference/a, b).

Reported, for each joint distance of stage 4 (--aov-distance max, mean, beauty; one set of
weights for every pass in each):
  * per light AOV: relMSE of the noisy input, co-denoised, denoised alone, and the ratio;
  * the sum of the four light passes (co-denoised, and denoised alone) against the sum of their
    references. The beauty cannot be rebuilt from these four: Combined = sum of the light
    passes TIMES their colour passes (Diffuse/Glossy Color), which were dropped from the
    shared data, plus the emission and environment passes, dropped too (README). So "the
    beauty rebuilt from co-denoised AOVs" is measured as that sum of the four;
  * the beauty (Combined) denoised with the AOVs against without them (two-group relMSE; bit
    for bit with --aov-distance beauty, whose weights are the beauty's own);
  * the cost (--cost): stage 4 alone (quieten.stages.nlm_filter.NLMFilter) per frame at
    --cost-size on the fast_object frame tiled to that size, the beauty alone and with the 4 RGB
    light AOVs under each distance, interleaved rounds in one process, medians.
Runs: one denoise per distance with the four as light AOVs, one with the five layers as passes
of their own.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from quieten.settings import AOV_ACCEPTS, AOV_DISTANCES

from harness import CORPUS, CYCLES_BASE, CYCLES_FRAMES, DATA, machine_line, read_rgb, update_docs

L = "ViewLayer."
LIGHT = [L + n for n in ("Diffuse Direct", "Diffuse Indirect", "Glossy Direct",
                         "Glossy Indirect")]
SHOT = "fast_object"


def stage4_cost(device, frame, size, dists, rounds) -> dict:
    """Median seconds of stage 4 per frame (enqueue to finish, buffers on the device), the
    beauty alone and with the four light AOVs per distance, interleaved rounds."""

    from quieten.stages.nlm_filter import NLMFilter
    W, H = (int(v) for v in size.lower().split("x"))
    layers = [read_rgb(frame, L + "Combined")] + [read_rgb(frame, n) for n in LIGHT]
    tile = lambda x: np.tile(x, (1, -(-H // x.shape[1]), -(-W // x.shape[2])))[:, :H, :W]
    full = np.concatenate([tile(x) for x in layers]).astype(np.float32)
    stats = np.zeros((5,) + full.shape, np.float32)
    stats[0] = 5.0
    stats[2] = (0.05 * np.abs(full)) ** 2 + 1e-6
    cases = {"beauty alone": (3, ())} | {k: (15, (0, 1, 2) * 4) for k in dists}
    bufs, filt = {}, {}
    for name, (C, amap) in cases.items():
        bufs[name] = (device.to_device(np.ascontiguousarray(stats[:, :C])),
                      device.to_device(np.ascontiguousarray(full[:C])), device.empty(4 * C * H * W))
        filt[name] = NLMFilter(device, vector_width=device.shape.vector_width,
                               joint=name if name in dists else "beauty")
        filt[name].enqueue(*bufs[name], (C, H, W), aov_map=amap).wait()   # build, warm
    times = {n: [] for n in cases}
    for _ in range(rounds):
        for name, (C, amap) in cases.items():
            t0 = time.perf_counter()
            filt[name].enqueue(*bufs[name], (C, H, W), aov_map=amap)
            device.queue.finish()
            times[name].append(time.perf_counter() - t0)
    return {n: float(np.median(v)) for n, v in times.items()}


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--work", type=Path, default=None, help="keep the outputs here")
    ap.add_argument("--update-docs", action="store_true",
                    help="replace the block light-aovs-quality of docs/benchmarks.md")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--distances", default=",".join(AOV_DISTANCES),
                    help="the --aov-distance choices to measure, comma separated")
    ap.add_argument("--shot", default=SHOT, help="fast_object (--data) or a corpus shot")
    ap.add_argument("--no-spatial", action="store_true", help="skip stage 4 in every run")
    ap.add_argument("--aov-accept", choices=AOV_ACCEPTS, default="beauty",
                    help="stage 2b with the light AOVs in the co-denoised runs")
    ap.add_argument("--zero-motion", choices=("auto", "trust", "invalid"), default="auto",
                    help="as denoise's (motion_blur's Vector pass is all zero: trust)")
    ap.add_argument("--accept", choices=("on", "off"), default="on",
                    help="stage 2b's acceptance in every run (off: stage 3's weights alone)")
    ap.add_argument("--cost", action="store_true", help="also time stage 4 (see above)")
    ap.add_argument("--cost-size", default="1920x1080", help="WxH of the timed frame")
    ap.add_argument("--cost-rounds", type=int, default=5)
    return ap


def _denoise_runs(device, base: dict, work: Path, dists: list[str], aov_accept="beauty"):
    """The five layers as passes of their own, then one run per distance with the four as
    light AOVs: (alone's output pattern, {distance: pattern}, seconds alone, {distance: s})."""
    from quieten.settings import Settings
    from quieten.shot.run import denoise
    alone = work / "alone" / "o.####.exr"
    t0 = time.perf_counter()
    denoise(Settings(output=str(alone), **{**base, "passes": [L + "Combined"] + LIGHT}),
            device=device)
    t_alone = time.perf_counter() - t0
    cos, t_co = {}, {}
    for dist in dists:
        cos[dist] = work / f"co_{dist}" / "o.####.exr"
        t0 = time.perf_counter()
        denoise(Settings(output=str(cos[dist]), light_aovs=list(LIGHT), aov_distance=dist,
                         aov_accept=aov_accept, **base), device=device)
        t_co[dist] = time.perf_counter() - t0
    return alone, cos, t_alone, t_co


def _scores(d: Path, frames: list[int], dists: list[str], alone: Path, cos: dict,
            shot: str = SHOT) -> dict:
    """relMSE per light AOV and of their sum against reference_passes/, the beauty's
    two-group relMSE, and whether each co-denoised beauty is alone's, bit for bit."""
    from quieten import metrics
    fn = lambda t: f"{shot}.{t:04d}.exr"
    base_json = json.loads((d / "baselines.json").read_text())
    parts = base_json["reference_parts"]
    ga, gb = parts[:len(parts) // 2], parts[len(parts) // 2:]
    keys = ["noisy", "alone"] + dists
    out_of = lambda k, t: (d / "noisy_016spp" / fn(t) if k == "noisy" else
                           (alone if k == "alone" else cos[k]).parent / fn(t).replace(shot, "o"))
    rows, sums = {}, {k: [] for k in keys}
    beauty = {k: [] for k in keys[1:]}
    same_beauty = {k: True for k in dists}
    for t in frames:
        refp = d / "reference_passes" / fn(t)
        tot_ref = 0.0
        tot = {k: 0.0 for k in keys}
        for n in LIGHT:
            ref = read_rgb(refp, n)
            got = {k: read_rgb(out_of(k, t), n) for k in keys}
            for k, v in got.items():
                rows.setdefault(n, {}).setdefault(k, []).append(metrics.relmse(v, ref))
                tot[k] = tot[k] + v
            tot_ref = tot_ref + ref
        for k in sums:
            sums[k].append(metrics.relmse(tot[k], tot_ref))
        ra = np.mean([read_rgb(d / "reference" / p / fn(t), L + "Combined") for p in ga], 0)
        rb = np.mean([read_rgb(d / "reference" / p / fn(t), L + "Combined") for p in gb], 0)
        bl = read_rgb(out_of("alone", t), L + "Combined")
        beauty["alone"].append(metrics.relmse_unbiased(bl, ra, rb))
        for k in dists:
            bc = read_rgb(out_of(k, t), L + "Combined")
            same_beauty[k] &= bool(np.array_equal(bc, bl))
            beauty[k].append(metrics.relmse_unbiased(bc, ra, rb))
    mean = lambda v: float(np.mean(v))
    return {"frames": frames, "per_aov": {n: {k: mean(v) for k, v in r.items()}
                                          for n, r in rows.items()},
            "sum_of_four": {k: mean(v) for k, v in sums.items()},
            "beauty_two_group": {k: mean(v) for k, v in beauty.items()},
            "beauty_bit_identical": same_beauty}


def _ratio(a: float, b: float, digits: int) -> str:
    """a / b, or "-" where b is 0 (a pass that is black in the reference: relMSE 0)."""
    return f"{a / b:.{digits}f}" if b else "-"


def _table(rep: dict, dists: list[str], machine: str) -> list[str]:
    """The block's lines: what was measured, the table, the beauty and the wall times."""
    frames, same_beauty = rep["frames"], rep["beauty_bit_identical"]
    t_alone, t_co = rep["seconds"]["alone"], {k: rep["seconds"][k] for k in dists}
    lines = [
        f"{rep.get('shot', SHOT)}, 16 spp, frames {frames[0]}-{frames[-1]}, the defaults (r = 2, NLM stage "
        "4, Pref, Vector, the Denoising guides). relMSE (mean over frames) against "
        "`reference_passes/` (the mean of the reference parts: plain relMSE, biased up by the "
        "reference's own noise by the same amount in every column); co / alone the ratio of "
        "co-denoised (`--light-aov`, `--aov-distance` as headed) to alone (own `--pass`). "
        + machine,
        "",
        "| light AOV | noisy | alone | " + " | ".join(f"{k}: co, co / alone" for k in dists)
        + " |", "|---|---|---|" + "---|" * len(dists)]
    allrows = list(rep["per_aov"].items()) + [("sum of the four", rep["sum_of_four"])]
    for n, r in allrows:
        lines.append(f"| {n.removeprefix(L)} | {r['noisy']:.5f} | {r['alone']:.5f} | " +
                     " | ".join(f"{r[k]:.5f}, **{_ratio(r[k], r['alone'], 2)}**"
                                for k in dists) + " |")
    b = rep["beauty_two_group"]
    lines.append("| Combined (two-group relMSE) | | " + f"{b['alone']:.5f} | " +
                 " | ".join(f"{b[k]:.5f}, **{b[k] / b['alone']:.3f}**" for k in dists) + " |")
    lines += ["",
              "Beauty: `alone` is its run without AOVs; its pixels are " +
              ", ".join(f"{'bit-identical' if same_beauty[k] else 'not identical'} with "
                        f"`{k}`" for k in dists) +
              ". The beauty cannot be rebuilt from these four passes (Combined = light passes x "
              "colour passes + emission + environment, and those were dropped from the shared "
              "data), so the rebuilt-beauty check is the sum of the four against the sum of "
              f"their references. Wall time for frames {frames[0]}-{frames[-1]} with their "
              f"handles: {t_alone:.1f} s as five passes; co-denoised " +
              ", ".join(f"{t_co[k]:.1f} s ({k})" for k in dists) + "."]
    return lines


def _cost_lines(cost: dict, a, dists: list[str]) -> list[str]:
    base_t = cost["beauty alone"]
    return ["", f"Stage 4 alone per frame at {a.cost_size} (NLMFilter, the defaults, "
            f"guides off; {a.cost_rounds} interleaved rounds, medians): beauty alone "
            f"**{base_t:.3f} s**; with 4 RGB light AOVs " +
            ", ".join(f"{k} **{cost[k]:.3f} s** ({100 * (cost[k] / base_t - 1) / 4:.1f} % "
                      "of the beauty's per AOV)" for k in dists) + "."]


def main(argv=None) -> int:
    ap = _parser()
    a = ap.parse_args(argv)
    dists = [x for x in a.distances.split(",") if x]
    if not dists or set(dists) - set(AOV_DISTANCES):
        ap.error(f"--distances: choose among {', '.join(AOV_DISTANCES)}")
    from quieten.device import Device

    d = a.data / "cycles" / a.shot
    if not d.is_dir():
        d = CORPUS / "cycles" / a.shot
    if not (d / "reference_passes").is_dir():
        print(f"{d}/reference_passes not found", file=sys.stderr)
        return 2
    work = a.work or Path(tempfile.mkdtemp(prefix="aov_quality_"))
    frames = list(range(CYCLES_FRAMES[0], CYCLES_FRAMES[1] + 1))
    inp = str(d / "noisy_016spp" / f"{a.shot}.####.exr")
    device = Device()
    base = dict(input=inp, frames=f"{frames[0]}-{frames[-1]}", **CYCLES_BASE)
    if a.no_spatial:
        base["spatial"] = False
    base["accept"] = a.accept
    base["zero_motion"] = a.zero_motion
    alone, cos, t_alone, t_co = _denoise_runs(device, base, work, dists, a.aov_accept)
    rep = _scores(d, frames, dists, alone, cos, a.shot)
    rep["seconds"] = {"alone": t_alone, **t_co}
    rep["shot"] = a.shot + (" --no-spatial" if a.no_spatial else "") + \
        (" --accept off" if a.accept == "off" else "") + \
        (f" --aov-accept {a.aov_accept}" if a.aov_accept != "beauty" else "")
    cmd = "python scripts/aov_quality.py" + (f" --shot {a.shot}" if a.shot != SHOT else "") + \
        (" --no-spatial" if a.no_spatial else "") + (" --accept off" if a.accept == "off" else "") + \
        (f" --zero-motion {a.zero_motion}" if a.zero_motion != "auto" else "") + \
        (f" --aov-accept {a.aov_accept}" if a.aov_accept != "beauty" else "") + \
        (" --cost" if a.cost else "") + \
        (" --update-docs" if a.update_docs else "")
    lines = _table(rep, dists, machine_line(device, cmd))
    if a.cost:
        rep["stage4_cost"] = stage4_cost(device, d / "noisy_016spp" / f"{a.shot}.{frames[0]:04d}.exr",
                                         a.cost_size, dists, a.cost_rounds)
        lines += _cost_lines(rep["stage4_cost"], a, dists)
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
