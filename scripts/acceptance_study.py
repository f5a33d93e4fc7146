"""Acceptance (stage 2b) measurements: the Cycles shots and the synthetic light switch.

    python scripts/acceptance_study.py cycles SHOT OUT_PATTERN   # relMSE / flicker, frames 3-12
    python scripts/acceptance_study.py switch [--accept on|off] [--blur-mode M] [--no-spatial]
    python scripts/acceptance_study.py kappa SHOT [K ...] [-- DENOISE FLAGS]  # stage 2b's KAPPA
    python scripts/acceptance_study.py variance SHOT      # nearest vs bilinear: stage 3's variance

cycles: evaluates a `quieten denoise` output (OUT_PATTERN, e.g. /tmp/o/o.####.exr) against the
shot's two reference groups (two-group relMSE, flicker as ../shared/data/cycles/README.md defines).
kappa: reruns `quieten denoise` (defaults plus the flags after --) on SHOT with stage 2b's
tolerance multiplier KAPPA (default 3) replaced by each K, and scores it as `cycles` does.
variance: runs stages 1-3 of SHOT with nearest and with bilinear reads and prints, over the
pixels with >= 3 accepted samples, the median of stage 3's sample variance over the centre's
spatial noise variance (the variance that stage 4 reads), and the accepted-sample counts.
switch: writes quieten.synthetic.make_shot(96, 64, 12, camera='pan', light='switch') with the
Cycles layout, denoises it, and prints the relMSE per frame against the clean frames, the switch
frame's error over the median of the frames at least r away from the switch (the "no ghosts"
ratio, must be <= 2).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from quieten import exr, metrics
from quieten.frames import FramePattern

CYC = Path("/work/shared/data/cycles")
if not CYC.is_dir():
    CYC = Path(__file__).resolve().parents[2] / "shared" / "data" / "cycles"


def _rgb(pattern, f, layer="ViewLayer.Combined"):
    return exr.read_exr(FramePattern(str(pattern)).path(f)).get_pass(layer)[:3]


def cycles(shot: str, out: str, frames=range(3, 13)):
    D = CYC / shot
    # two groups as the shots' README defines: a|b, or a+b|c+d for four parts
    parts = sorted(p.name for p in (D / "reference").iterdir() if p.is_dir())
    half = len(parts) // 2
    group = lambda ps, f: np.mean([_rgb(D / "reference" / p / f"{shot}.####.exr", f)
                                   for p in ps], axis=0)
    A = [group(parts[:half], f) for f in frames]
    B = [group(parts[half:], f) for f in frames]
    tr = [exr.read_exr(FramePattern(str(D / "truth" / f"{shot}.####.exr")).path(f)) for f in frames]
    bw = [t.get_pass("backward") for t in tr]
    bv = [(t.get_pass("backward.valid")[0] > 0.5).astype(np.uint8) for t in tr]
    rows = {}
    for name, pat in (("noisy", D / "noisy_016spp" / f"{shot}.####.exr"), ("out", out)):
        X = [_rgb(pat, f) for f in frames]
        rel = float(np.mean([metrics.relmse_unbiased(x, a, b) for x, a, b in zip(X, A, B)]))
        fl = float(metrics.flicker(X, A, bw, bv, reference_b=B))
        rows[name] = (rel, fl)
        print(f"{shot} {name}: relMSE {rel:.5f} flicker {fl:.5f}")
    return rows


def switch(extra: list[str], radius=2, seed=3):
    from quieten.cli import main
    from quieten.synthetic import make_shot
    n, light_frame = 12, 6
    shot = make_shot(96, 64, n, camera="pan", light="switch", light_frame=light_frame, seed=seed)
    with tempfile.TemporaryDirectory() as tmp:
        paths = shot.write(tmp, layout="cycles")
        out = Path(tmp) / "out" / "o.####.exr"
        args = ["denoise", str(paths["noisy"]), "-o", str(out), "--pass", "ViewLayer.Combined",
                "--id", "ViewLayer.Pref", "--motion", "ViewLayer.Vector",
                "--motion-convention", "cycles", "--radius", str(radius)] + extra
        rc = main(args)
        if rc:
            sys.exit(rc)
        errs, noisy = [], []
        for i in range(n):
            f = shot.first_frame + i
            x = _rgb(out, f)
            ref = shot.clean[i].astype(np.float64)
            errs.append(float(metrics.relmse(x, ref)))
            noisy.append(float(metrics.relmse(shot.noisy[i], ref)))
    sw = light_frame  # index of the first frame with the new light (light_scale(t), t from 0)
    steady = [e for i, e in enumerate(errs) if abs(i - sw) > radius and radius <= i < n - radius]
    base = float(np.median(steady))
    for i, (e, z) in enumerate(zip(errs, noisy)):
        tag = " <- switch" if i == sw else ""
        print(f"frame {shot.first_frame + i:2d}: relMSE {e:.5f} (noisy {z:.5f}){tag}")
    worst = max(errs[sw - 1], errs[sw])
    print(f"switch frames {worst:.5f} / steady median {base:.5f} = {worst / base:.2f} (<= 2: no ghost)")
    return worst / base


def _denoise(shot: str, out: str, extra: list[str]) -> None:
    from quieten.cli import main
    args = ["denoise", str(CYC / shot / "noisy_016spp" / f"{shot}.####.exr"), "-o", out,
            "--frames", "3-12", "--pass", "ViewLayer.Combined", "--id", "ViewLayer.Pref",
            "--motion", "ViewLayer.Vector", "--motion-convention", "cycles"] + extra
    rc = main(args)
    if rc:
        sys.exit(rc)


def kappa(shot: str, values: list[float], extra: list[str]):
    import functools
    from quieten.stages import sample_weights, shot as shot_stages
    rows = {}
    for k in values:
        shot_stages.SampleWeights = functools.partial(sample_weights.SampleWeights, kappa=k)
        with tempfile.TemporaryDirectory() as tmp:
            out = str(Path(tmp) / "o.####.exr")
            _denoise(shot, out, extra)
            print(f"KAPPA {k:g}:")
            rows[k] = cycles(shot, out)["out"]
    shot_stages.SampleWeights = sample_weights.SampleWeights
    print(f"{shot} {' '.join(extra)}: " + ", ".join(f"KAPPA {k:g} {r:.5f} / {f:.5f}"
                                                  for k, (r, f) in rows.items()))
    return rows


def variance(shot: str, frames=range(3, 13)):
    from quieten.device import Device
    from quieten.pipeline import FrameRing, load_frame, make_plan
    from quieten.settings import Settings
    from quieten.stages.shot import StageSet
    device = Device()
    pat = str(CYC / shot / "noisy_016spp" / f"{shot}.####.exr")
    res = {}
    for read in ("nearest", "bilinear"):
        s = Settings(input=pat, output="/tmp/unused.####.exr", passes=["ViewLayer.Combined"],
                     ident="ViewLayer.Pref", motion="ViewLayer.Vector",
                     motion_convention="cycles", spatial=False, read=read).validate()
        fp = FramePattern(pat)
        plan = make_plan(s, exr.read_exr(fp.path(frames[0])), fp.path(frames[0]))
        stages = StageSet(device, plan, {k: 0 for k in ("backward_vectors", "temporal_gather",
                                                       "temporal_blend", "spatial_filter")})
        ring, have = FrameRing(device, plan), set(fp.existing_frames())
        p = plan.passes[0]
        wk = stages.work[p.name]
        var, nv, cnt = [], [], []
        for f in frames:
            needed = [g for g in range(f - plan.radius, f + plan.radius + 1) if g in have]
            ring.evict_before(needed[0])
            for g in needed:
                if g not in ring.slot_of:
                    slot = ring.insert(load_frame(plan, s, fp, g))
                    if plan.derive_backward:
                        stages.backward_vectors(ring, slot, ring.slot_of.get(g - 1))
            blend = stages.denoise_pass(ring, p, ring.slots(f, p.settings.radius, 1))
            C, H, W = blend.shape
            st = device.read(wk.stats, (5, C, H, W))
            var.append(st[2])
            nv.append(device.read(wk.noise_var, (C, H, W)))
            cnt.append(st[0])
        var, nv, cnt = np.stack(var), np.stack(nv), np.stack(cnt)
        res[read] = (var, nv, cnt)
    keep = (res["nearest"][2] >= 3) & (res["bilinear"][2] >= 3) & (res["nearest"][1] > 0)
    for read, (var, nv, cnt) in res.items():
        ratio = np.median(var[keep] / nv[keep])
        print(f"{shot} {read}: median stage-3 variance / spatial noise variance {ratio:.3f}, "
              f"mean accepted samples {cnt.mean():.2f}")
    r = np.median(res["bilinear"][0][keep] / np.maximum(res["nearest"][0][keep], 1e-30))
    print(f"{shot}: median variance bilinear / nearest, same pixels: {r:.3f}")
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=("cycles", "switch", "kappa", "variance"))
    ap.add_argument("rest", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    if a.what == "cycles":
        cycles(a.rest[0], a.rest[1])
    elif a.what == "kappa":
        rest = a.rest[1:]
        extra = rest[rest.index("--") + 1:] if "--" in rest else []
        ks = [float(v) for v in (rest[:rest.index("--")] if "--" in rest else rest)] or [2, 3, 4]
        kappa(a.rest[0], ks, extra)
    elif a.what == "variance":
        variance(a.rest[0])
    else:
        switch(a.rest)
