#!/usr/bin/env python3
"""Stage 4's joint distances for light AOVs as a float64 numpy oracle (issue 33,
docs/light_aovs.md): variants that are not in the kernel, measured before building one.

    python scripts/aov_oracle.py --alone-json build/fo.json [--shot fast_object]
        [--aov-accept joint] [--own]

--alone-json: scripts/aov_quality.py's --json of the same shot (its "alone" scores are the
denominators). The co-denoised run (--light-aov with the four light passes, the defaults and
--aov-accept as given) is made once with the AOVs' own count and var written by stage 3, and
stage 4's inputs are kept per frame; stage 4 is then recomputed in float64 for each variant
(quieten.reference.nlm_filter's steps, one set of weights per pixel and tap for every channel,
so sums hold in each). Its `beauty` row is the shipped filter (it equals the device's output).
Variants, each on the patch distances of the beauty (P_b) and of each AOV (P_k, normalised by
its own noise; "7": its variance pooled over 7x7 instead of 3x3): `pmax` max(P_b, P_k) (the
minimum of the passes' weights), `veto{T}` max(P_b, P_k where P_k > T), `add{T}` P_b + sum
max(0, P_k - T); with --own also `own{k}` (pass k's distance for every pass) and `pmin`.
Prints co / alone per pass, of the sum of the four, and the beauty's (vs without AOVs).
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from quieten import metrics
from quieten.reference import nlm_filter as rn

from harness import CORPUS, CYCLES_BASE, CYCLES_FRAMES, DATA, read_rgb

L = "ViewLayer."
LIGHT = [L + n for n in ("Diffuse Direct", "Diffuse Indirect", "Glossy Direct",
                         "Glossy Indirect")]
THRESHOLDS = (0.5, 1.0, 2.0, 4.0, 16.0)


def modes(own: bool) -> list[str]:
    m = ["beauty", "pmax", "pmax7"] + [f"{k}{t}" for k in ("veto", "veto7_", "add", "add7_")
                                        for t in THRESHOLDS]
    return m + ([f"own{j}" for j in range(1, 5)] + ["pmin"] if own else [])


def _box(a, r):
    """Mean over the (2r+1)^2 box of the pixels in the image (last two axes)."""
    H, W = a.shape[-2:]
    pa, pn = np.pad(a, [(0, 0)] * (a.ndim - 2) + [(r, r), (r, r)]), np.pad(np.ones((H, W)), r)
    s, n = np.zeros(a.shape), np.zeros((H, W))
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            s, n = s + pa[..., dy:dy + H, dx:dx + W], n + pn[dy:dy + H, dx:dx + W]
    return s / n


def _patch(D, f):
    """Patch mean over (2f+1)^2, edges replicated (the filter's step 4)."""
    H, W = D.shape[-2:]
    pd = np.pad(D, [(0, 0)] * (D.ndim - 2) + [(f, f)] * 2, mode="edge")
    return sum(pd[..., ty:ty + H, tx:tx + W] for ty in range(2 * f + 1)
               for tx in range(2 * f + 1)) / (2 * f + 1) ** 2


def _distances(Ps, names):
    """Each variant's colour distance from the passes' patch distances (3x3 and 7x7 noise)."""
    P3, P7 = Ps
    Pb = P3[0]
    es = {"beauty": Pb, "pmax": P3.max(0), "pmax7": np.maximum(Pb, P7[1:].max(0))}
    for t in THRESHOLDS:
        for tag, P in (("", P3), ("7_", P7)):
            es[f"veto{tag}{t}"] = np.maximum(Pb, np.where(P[1:] > t, P[1:], 0.0).max(0))
            es[f"add{tag}{t}"] = Pb + np.maximum(P[1:] - t, 0.0).sum(0)
    es |= {f"own{j}": P3[j] for j in range(1, len(P3))} | {"pmin": P3.min(0)}
    return {m: es[m] for m in names}


def oracle(cap: dict, s, names: list[str]) -> dict:
    """Stage 4 per variant on one frame's captured inputs -> {variant: (C, H, W)}."""
    blend, cnt, var = cap["blend"], cap["stats"][0], cap["stats"][2]
    cw = 3
    amap = tuple(range(cw)) * (blend.shape[0] // cw - 1)
    u, vs = rn.prepare(blend, cnt, var, s.firefly, amap, True)
    vs7 = np.concatenate([vs[:cw], _box(rn.blend_variance(cnt, var)[cw:], 3)])
    g = cap["guides"]
    b = rn.inverse_bandwidth(g, cap["scale"], cap["feats"], s.feature_k, s.feature_floor)
    H, W = u.shape[1:]
    ys, xs = np.arange(H), np.arange(W)
    Z = {m: np.zeros((H, W)) for m in names}
    V = {m: np.zeros(u.shape) for m in names}
    for dy, dx in rn.window_offsets(s.search):
        yq, xq = np.clip(ys + dy, 0, H - 1)[:, None], np.clip(xs + dx, 0, W - 1)[None, :]
        inside = ((ys + dy >= 0) & (ys + dy < H))[:, None] & ((xs + dx >= 0) & (xs + dx < W))
        uq = u[:, yq, xq]
        ws = {m: np.ones((H, W)) for m in names}
        if (dy, dx) != (0, 0):
            Ps = []
            for vv in (vs, vs7):
                Dp = rn.pixel_distance(u, uq, vv, vv[:, yq, xq], s.nlm_k)
                Dp = Dp.reshape(-1, cw, H, W).mean(1)
                Ps.append(np.maximum(_patch(np.where(np.isfinite(Dp), Dp, np.inf), s.patch), 0))
            with np.errstate(invalid="ignore", over="ignore"):
                d = g[:, yq, xq] - g
                df = np.sum(np.where(np.isfinite(d) & (b > 0), d * d * b, 0.0), axis=0)
            for m, e in _distances(Ps, names).items():
                e = np.maximum(e, df)
                ws[m] = np.where(inside & (e < rn.E_CUT), np.exp(-np.minimum(e, rn.E_CUT)), 0.0)
        for m in names:
            Z[m] += ws[m]
            V[m] += np.where(ws[m][None] > 0, ws[m][None] * uq, 0.0)
    noisy = np.any(vs[:cw] != 0, axis=0)[None]
    return {m: np.where(np.isfinite(u) & noisy, V[m] / Z[m][None], u) for m in names}


def capture(device, settings) -> list[dict]:
    """Denoise with the AOVs' own count and var written (they only shape the oracle's
    distances), keeping what stage 4 receives for each frame, in frame order."""
    from quieten.shot.run import denoise
    from quieten.stages import stage_set
    kept, orig_init, orig_pass = [], stage_set._PassWork.__init__, stage_set.StageSet.denoise_pass

    def init(self, device, plan, p, *a, **k):
        orig_init(self, device, plan, p, *a, **k)
        self.aov_stats = bool(p.aov_map)

    def denoise_pass(self, ring, p, slots):
        out = orig_pass(self, ring, p, slots)
        wk, (H, W) = self.work[p.name], (self.plan.height, self.plan.width)
        G = np.asarray(ring.guide_scale).size
        kept.append({"stats": self.device.read(wk.stats, (5, wk.C, H, W)).astype(np.float64),
                     "blend": self.device.read(wk.blend_buf, (wk.C, H, W)).astype(np.float64),
                     "guides": self.device.read(ring.guides, (G, H, W), offset=wk.guide_slot
                                                * G * H * W * 4).astype(np.float64),
                     "scale": np.asarray(ring.guide_scale, np.float64),
                     "feats": [f.channels for f in self.plan.guides], "out": out})
        return out
    stage_set._PassWork.__init__, stage_set.StageSet.denoise_pass = init, denoise_pass
    try:
        denoise(settings, device=device)
    finally:
        stage_set._PassWork.__init__, stage_set.StageSet.denoise_pass = orig_init, orig_pass
    return kept


def score(d: Path, shot: str, frames, caps, s, names) -> dict:
    """Mean relMSE per variant: each light pass, their sum, the beauty (two-group)."""
    parts = json.loads((d / "baselines.json").read_text())["reference_parts"]
    ga, gb = parts[:len(parts) // 2], parts[len(parts) // 2:]
    sc = {m: {n: [] for n in LIGHT + ["sum", "beauty"]} for m in names}
    for t, cap in zip(frames, caps):
        fn = f"{shot}.{t:04d}.exr"
        refs = [read_rgb(d / "reference_passes" / fn, n) for n in LIGHT]
        ra, rb = (np.mean([read_rgb(d / "reference" / p / fn, L + "Combined") for p in g], 0)
                  for g in (ga, gb))
        for m, o in oracle(cap, s, names).items():
            for k, n in enumerate(LIGHT):
                sc[m][n].append(metrics.relmse(o[3 + 3 * k:6 + 3 * k], refs[k]))
            sc[m]["sum"].append(metrics.relmse(o[3:15].reshape(4, 3, *o.shape[1:]).sum(0),
                                               sum(refs)))
            sc[m]["beauty"].append(metrics.relmse_unbiased(o[:3], ra, rb))
        print(f"frame {t}", file=sys.stderr, flush=True)
    return {m: {n: float(np.mean(v)) for n, v in r.items()} for m, r in sc.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--alone-json", type=Path, required=True)
    ap.add_argument("--shot", default="fast_object")
    ap.add_argument("--aov-accept", default="joint", choices=("beauty", "joint"))
    ap.add_argument("--own", action="store_true", help="also each pass's own distance, pmin")
    a = ap.parse_args(argv)
    from quieten.device import Device
    from quieten.settings import Settings
    d = DATA / "cycles" / a.shot
    d = d if d.is_dir() else CORPUS / "cycles" / a.shot
    frames = list(range(CYCLES_FRAMES[0], CYCLES_FRAMES[1] + 1))
    s = Settings(input=str(d / "noisy_016spp" / f"{a.shot}.####.exr"),
                 output=str(Path(tempfile.mkdtemp(prefix="aov_oracle_")) / "o.####.exr"),
                 frames=f"{frames[0]}-{frames[-1]}", light_aovs=list(LIGHT),
                 aov_accept=a.aov_accept, **CYCLES_BASE)
    names = modes(a.own)
    res = score(d, a.shot, frames, capture(Device(), s), s, names)
    alone = json.loads(a.alone_json.read_text())
    al = {n: alone["per_aov"][n]["alone"] for n in LIGHT}
    al |= {"sum": alone["sum_of_four"]["alone"], "beauty": alone["beauty_two_group"]["alone"]}
    print(f"{a.shot}, --aov-accept {a.aov_accept}: co / alone (beauty: vs without AOVs)")
    print("variant  " + " ".join(f"{n.removeprefix(L)[:16]:>16s}" for n in al))
    for m, r in res.items():
        print(f"{m:8s} " + " ".join(f"{r[n] / al[n]:16.3f}" if al[n] else f"{'-':>16s}"
                                    for n in al))
    return 0


if __name__ == "__main__":
    sys.exit(main())
