#!/usr/bin/env python3
"""Oracle (issue 27, stage 2b): temporal samples level-matched to the centre and weighed
again, fed to stages 3-4 in-process. A bound, not a method (docs/hard_shots.md, "Temporal
samples under a changing light"; the one built is --light-match gain, ``window_all:7:1``).

    QUIETEN_CORPUS=/work/corpus python scripts/light_match_oracle.py \
        --shots light_change dynamic_light refraction --variants gain gain_rgb window_all:7:1

Each scored frame runs the defaults through scripts/harness.py's window (the pipeline's plan,
ring and stage objects): stages 2-4 once (the baseline: stage 2b's device weights), then stage 2
again to read back the gathered samples, its masks and identifier scores (stage 3 overwrites
the masks). In float64 (quieten.reference.acceptance's rules) each non-centre sample is
matched to the centre's level over a box of radius BOX (the variant's ``MODE:BOX:K``; pixels
where both are usable; Y the channels' mean):
- ``gain``: every channel times g = mean(Y_r) / mean(Y_s); ``gain_rgb``: channel c times
  mean(c_r) / mean(c_s); ``offset``: o = mean(Y_r) - mean(Y_s) added to every channel. Only
  samples whose light weight is below ACCEPT are matched, each pixel p with its own level, and
  tested again on stage 2b's 7x7 box with p's level (light, consistency against the median of
  the pixel's matched values, structure at K, registration, seen-through).
- ``window``, ``window_any``, ``window_all`` (WINDOW_MODES): the per-channel gains make a
  matched window (each pixel its own gains), weighed by stage 2b's unchanged rules.
A matched sample replaces the sample where its weight is higher than the device's. The new
samples and weights go to the device's stages 3-4 (the pass's own stage objects, as
StageSet.denoise_pass calls them). ``--clean-level``: matched to the reference's box means (a
bound without the centre's noise). Scores: scripts/harness.py's two-group relMSE and flicker,
as x OIDN high per frame (albedo + normal), and the mean non-centre weight.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import Gathered, score, shot_by_key  # scripts/ is on sys.path
from quality import run_oidn

ACCEPT = 0.5    # stage 3's threshold: a weight below it is a rejected sample
# the matched window's rules (image_matched): only light-rejected samples, structure at K;
# any sample, structure at K; any sample, every test at K (stage 2b's kernel with kappa K)
WINDOW_MODES = {"window": {}, "window_any": {"any_sample": True},
                "window_all": {"any_sample": True, "all_k": True}}
# Settings a shot needs: the corpus's motion_blur has a zero Vector pass, which the defaults
# refuse (exit 2; docs/hard_shots.md); trusted here, as the notes measured it
SHOT_FIELDS = {"motion_blur": {"zero_motion": "trust"}}


def read_window(g: Gathered, f: int) -> dict:
    """Frame f's default output and what stage 2b saw and gave, read back from the device."""
    from quieten.reference.temporal_gather import ident_footprint
    g.load(f)
    p = g.plan.passes[0]
    out, _ = g.win.denoise(f)
    st, ring, dev = g.win.stages, g.win.ring, g.device
    wk = st.work[p.name]
    H, W = g.plan.height, g.plan.width
    slots = ring.slots(f, p.settings.radius, 1)
    got = {"default": out[p.name], "weights": dev.read(wk.weights, (wk.S, H, W)),
           "centre": dev.read(wk.centre, (wk.C, H, W)), "slots": slots}
    # stage 3 wrote the accepted masks over the gather's: gather again for its own
    wk.gather.enqueue(ring.values[p.name], dev.to_device(slots), ring.forward,
                      ring.forward_valid, ring.backward, ring.backward_valid,
                      ring.ident if g.plan.reject else None, wk.samples, wk.valid,
                      S=wk.S, C=wk.C, H=H, W=W, CI=g.plan.id_channels if g.plan.reject else 0,
                      score=wk.score)
    got["samples"] = dev.read(wk.samples, (wk.S, wk.C, H, W))
    got["valid"] = dev.read(wk.valid, (wk.S, H, W), np.uint8)
    centre_slot = int(slots[(wk.S - 1) // 2])
    got["score"] = got["foot"] = got["seen"] = None
    if wk.score is not None:
        got["score"] = dev.read(wk.score, (wk.S, H, W))
        v = ring.view("ident", centre_slot)
        got["foot"] = ident_footprint(dev.read(v.buffer, v.shape, offset=v.offset)
                                      .astype(np.float64))
    if getattr(ring, "seen", None) is not None:
        v = ring.view("seen", centre_slot)
        got["seen"] = dev.read(v.buffer, v.shape, offset=v.offset).astype(np.float64)
    return got


def stages_3_4(g: Gathered, got: dict, samples: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Stages 3-4 of the pass on the given samples and weights (StageSet.denoise_pass's calls)."""
    p = g.plan.passes[0]
    st, ring, dev = g.win.stages, g.win.ring, g.device
    wk = st.work[p.name]
    H, W = g.plan.height, g.plan.width
    dev.write(wk.samples, np.ascontiguousarray(samples, np.float32))
    dev.write(wk.valid, np.ascontiguousarray(got["valid"], np.uint8))
    dev.write(wk.weights, np.ascontiguousarray(weights, np.float32))
    wk.blend.enqueue(wk.samples, wk.valid, wk.blend_buf, wk.stats, (wk.S, wk.C, H, W),
                     weights=wk.weights, centre=wk.centre, noise_var=wk.noise_var,
                     aov_map=wk.aov_map, aov_stats=wk.aov_stats)
    wk.guide_slot = int(got["slots"][(wk.S - 1) // 2])
    wk.spatial.enqueue(wk.stats, wk.blend_buf, wk.out, (wk.C, H, W),
                       guides=getattr(ring, "guides", None),
                       guide_scale=getattr(ring, "guide_scale", None), guide_slot=wk.guide_slot,
                       guide_features=[f.channels for f in g.plan.guides], aov_map=wk.aov_map)
    return dev.read(wk.out, (wk.C, H, W))


def matched_stats(vs, Yr, both, a, o, box: int):
    """Over stage 2b's box around each pixel p (pixels where both are usable): n, the mean m and
    the variance var of d(q) = sum_c a_c(p) vs_c(q) + o(p) - Yr(q), the matched sample's
    luminance difference to the centre with p's own level (a (C, H, W), o (H, W))."""
    from quieten.reference.acceptance import _boxsum
    C = vs.shape[0]
    x = np.where(both[None], vs, 0.0)
    y = np.where(both, Yr, 0.0)
    n = _boxsum(both.astype(np.float64), box)
    sc = [_boxsum(x[c], box) for c in range(C)]
    lin = sum(a[c] * sc[c] for c in range(C)) - _boxsum(y, box)
    quad = _boxsum(y * y, box)
    for c in range(C):
        quad = quad - 2 * a[c] * _boxsum(x[c] * y, box)
        for k in range(C):
            quad = quad + a[c] * a[k] * _boxsum(x[c] * x[k], box)
    with np.errstate(invalid="ignore", divide="ignore"):
        m = lin / n + o
        var = np.maximum(quad - lin * lin / n, 0.0) / (n - 1)
    return n, m, var


def box_mean_wide(a: np.ndarray, both: np.ndarray, R: int) -> np.ndarray:
    """Mean of a over the usable pixels of the (2R+1)^2 box (zero outside), by a summed-area
    table: a wide level box (float64 on render data; no HDR extremes here); R < 0: the frame."""
    x = np.where(both, a, 0.0)
    if R < 0:
        return np.full(a.shape, x.sum() / max(both.sum(), 1))
    def box(z):
        c = np.pad(z, ((1, 0), (1, 0))).cumsum(0).cumsum(1)
        H, W = z.shape
        y0, y1 = np.clip(np.arange(H) - R, 0, H), np.clip(np.arange(H) + R + 1, 0, H)
        x0, x1 = np.clip(np.arange(W) - R, 0, W), np.clip(np.arange(W) + R + 1, 0, W)
        return c[y1][:, x1] - c[y0][:, x1] - c[y1][:, x0] + c[y0][:, x0]
    with np.errstate(invalid="ignore", divide="ignore"):
        return box(x) / box(both.astype(np.float64))


def level_factors(v, ok, r, s, mode: str, level_box: int, target=None):
    """The matched sample's per-channel gain a (C, H, W, divided by C: its luminance weights)
    and offset o (H, W) for slot s; NaN where there is no level to match (module doc)."""
    C = v.shape[1]
    both = ok[s] & ok[r]
    ref = v[r] if target is None else target
    with np.errstate(invalid="ignore", divide="ignore"):
        if mode == "gain_rgb":
            g = np.stack([box_mean_wide(ref[c], both, level_box) /
                          box_mean_wide(v[s, c], both, level_box) for c in range(C)])
            g = np.where(np.isfinite(g) & (g > 0), g, np.nan)
            return g / C, np.zeros(v.shape[2:])
        ms = box_mean_wide(v[s].mean(0), both, level_box)
        mr = box_mean_wide(ref.mean(0), both, level_box)
        if mode == "gain":
            g = np.where(ms > 0, mr / ms, np.nan)
            return np.repeat(g[None] / C, C, 0), np.zeros(v.shape[2:])
        return np.full(v.shape[1:], 1.0 / C), mr - ms


def level_matched(got: dict, mode: str, level_box: int, target=None, struct_k: float = 0.0):
    """(samples, weights) with each light-rejected sample replaced by its level-matched one
    where that one's weight (all tests again) is higher (module doc). ``target`` (C, H, W): the
    image whose box means the samples are matched to (default the centre; the reference gives
    a bound without the centre's noise). ``struct_k`` > 0: the matched sample's structure test
    at that tolerance instead of KAPPA (a stricter one)."""
    from quieten.method import BOX, KAPPA
    from quieten.reference import acceptance as ra
    from quieten.reference.temporal_blend import nanmedian
    v = np.asarray(got["samples"], np.float64)
    w_dev = np.asarray(got["weights"], np.float64)
    S, C, H, W = v.shape
    r = (S - 1) // 2
    ok = ra.usable(v, got["valid"])
    centre, centre_ok = ra.repair_centre(v, ok)
    Y = np.where(ok[:, None], v, 0.0).mean(1)
    w_light = ra.acceptance(v, got["valid"], use_cons=False, use_struct=False,
                            use_reg=False)[0]
    nvY = ra.noise_variance(Y[r][None], ok[r], BOX)[0]
    k2 = KAPPA * KAPPA
    matched = w_light < ACCEPT
    matched[r] = False
    mv, stats, Ym = v.copy(), {}, Y.copy()
    for s in range(S):
        if s == r:
            continue
        a, o = level_factors(v, ok, r, s, mode, level_box, target)
        mv[s] = C * a * v[s] + o[None]
        stats[s] = matched_stats(v[s], Y[r], ok[s] & ok[r], a, o, BOX)
        Ym[s] = np.where(matched[s], mv[s].mean(0), Y[s])
    Ym[r] = centre.mean(0)
    okc = ok.copy()
    okc[r] = centre_ok
    med = nanmedian(np.where(okc & np.isfinite(Ym), Ym, np.nan))
    out_v, out_w = v.copy(), w_dev.copy()
    for s, (n, m, var) in stats.items():
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            z2 = np.where(var > 0, n * m * m / var, np.where(m == 0, 0.0, np.inf))
            e = Ym[s] - med
            c = np.where(var > 0, e * e / (k2 * var), np.where(e == 0, 0.0, np.inf))
            q = np.where(nvY > 0, var / (2.0 * nvY), np.where(var == 0, 0.0, np.inf))
            ws = np.where(n >= 2, 1.0, 0.0) * ra.smooth_step(z2 / k2) * ra.smooth_step(c) \
                * ra.smooth_step(q / (struct_k or KAPPA))
            if got["score"] is not None:
                u = np.where(got["foot"] > 0, got["score"][s] / got["foot"], 0.0)
                ws = ws * np.exp(-0.5 * u * u)
            if got["seen"] is not None:
                ws = ws * (1.0 - got["seen"])
        ws = np.where(ok[s] & np.isfinite(ws) & np.all(np.isfinite(mv[s]), 0), ws, 0.0)
        take = matched[s] & (ws > w_dev[s])
        out_v[s] = np.where(take[None], mv[s], v[s])
        out_w[s] = np.where(take, ws, w_dev[s])
    return out_v, out_w


def image_matched(got: dict, level_box: int, struct_k: float = 0.0, all_k: bool = False,
                  any_sample: bool = False, target=None):
    """(samples, weights) as level_matched with gain_rgb, but each pixel matched with its own
    gains (a matched window is an image): stage 2b's unchanged rules (the float64 reference,
    the structure test at ``struct_k`` where > 0) weigh the matched window, and each sample the
    light test rejects takes its matched value where that weighs more than the device's.
    ``all_k``: every test of the matched window at ``struct_k`` (stage 2b's kernel run once more
    with that tolerance); ``any_sample``: any sample, not only those the light test rejects;
    ``target`` as level_matched's."""
    from quieten.method import KAPPA
    from quieten.reference import acceptance as ra
    v = np.asarray(got["samples"], np.float64)
    w_dev = np.asarray(got["weights"], np.float64)
    S, C = v.shape[:2]
    r = (S - 1) // 2
    ok = ra.usable(v, got["valid"])
    mv = v.copy()
    for s in range(S):
        if s != r:
            a, _ = level_factors(v, ok, r, s, "gain_rgb", level_box, target)
            mv[s] = C * a * v[s]
    valid = np.asarray(got["valid"]) & np.all(np.isfinite(mv), 1)
    mv = np.where(valid[:, None], mv, 0.0)
    w_light = ra.acceptance(v, got["valid"], use_cons=False, use_struct=False, use_reg=False)[0]
    k = struct_k or KAPPA
    if all_k:
        ws = ra.acceptance(mv, valid, got["score"], got["foot"], kappa=k, seen=got["seen"])[0]
    else:
        rest = ra.acceptance(mv, valid, got["score"], got["foot"], use_struct=False,
                             seen=got["seen"])[0]
        ws = rest * ra.acceptance(mv, valid, kappa=k, use_light=False, use_cons=False,
                                  use_reg=False)[0]
    take = ((w_light < ACCEPT) | any_sample) & (ws > w_dev)
    take[r] = False
    return np.where(take[:, None], mv, v), np.where(take, ws, w_dev)


def mean_weight(w: np.ndarray) -> float:
    S = w.shape[0]
    return float(np.delete(w, (S - 1) // 2, axis=0).mean())


def run_shot(key: str, variants: list[tuple[str, str, int, float]], device, work: Path,
             with_oidn: bool, frames: list[int] | None = None, clean: bool = False) -> dict:
    shot = shot_by_key(key, work)
    if frames:
        shot.frames = [t for t in shot.frames if frames[0] <= t <= frames[-1]]
    g = Gathered(shot, device, spatial=True, **SHOT_FIELDS.get(key, {}))
    images = {"defaults": {}} | {name: {} for name, *_ in variants}
    weights = {name: [] for name in images}
    for t in shot.frames:
        got = read_window(g, t)
        base = stages_3_4(g, got, got["samples"], got["weights"])
        same = float(np.nanmax(np.abs(base - got["default"])))
        images["defaults"][t] = got["default"][:3].astype(np.float64)
        weights["defaults"].append(mean_weight(got["weights"]))
        for name, mode, lbox, struct_k in variants:
            target = shot.reference(t) if clean else None   # a bound: no centre noise
            if mode in WINDOW_MODES:
                v, w = image_matched(got, lbox, struct_k, target=target, **WINDOW_MODES[mode])
            else:
                v, w = level_matched(got, mode, lbox, target=target, struct_k=struct_k)
            images[name][t] = stages_3_4(g, got, v, w)[:3].astype(np.float64)
            weights[name].append(mean_weight(w))
        print(f"  frame {t}: baseline rerun |diff| {same:.3g}, mean weight "
              + " ".join(f"{n} {weights[n][-1]:.3f}" for n in weights), flush=True)
    res = {"methods": {}}
    for name, imgs in images.items():
        sc = score(shot, imgs, with_flip=False)
        res["methods"][name] = {"relmse": sc["relmse"], "flicker": sc["flicker"],
                                "mean_weight": float(np.mean(weights[name]))}
    if with_oidn:
        oi, _ = run_oidn(shot, work / shot.name / "oidn")
        sc = score(shot, oi, with_flip=False)
        res["oidn"] = {"relmse": sc["relmse"], "flicker": sc["flicker"]}
        for m in res["methods"].values():
            m["relmse_x"] = m["relmse"] / sc["relmse"]
            m["flicker_x"] = m["flicker"] / sc["flicker"]
    return res


def parse_variant(text: str) -> tuple[str, str, int, float]:
    """'MODE[:BOX[:K]]': MODE gain | gain_rgb | offset | window | window_any | window_all, BOX the level box's radius (default
    stage 2b's; -1: the whole frame, one level per sample), K the matched sample's structure
    tolerance (default KAPPA)."""
    from quieten.method import BOX
    mode, *rest = text.split(":")
    modes = ("gain", "gain_rgb", "offset") + tuple(WINDOW_MODES)
    if mode not in modes or len(rest) > 2:
        raise argparse.ArgumentTypeError(f"{text!r}: expected {'|'.join(modes)}[:BOX[:K]]")
    box = int(rest[0]) if rest and rest[0] else BOX
    return text, mode, box, float(rest[1]) if len(rest) > 1 else 0.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+", default=["light_change", "dynamic_light", "refraction"])
    ap.add_argument("--variants", nargs="+", type=parse_variant,
                    default=[parse_variant(v) for v in ("gain", "gain_rgb", "offset")])
    ap.add_argument("--frames", type=int, nargs=2, metavar=("FIRST", "LAST"),
                    help="score only these of the shot's frames (default all)")
    ap.add_argument("--clean-level", action="store_true",
                    help="match to the reference's box means, not the centre's (a bound)")
    ap.add_argument("--no-oidn", action="store_true")
    ap.add_argument("--json", type=Path, default=Path("build") / "light_match.json")
    a = ap.parse_args(argv)
    from quieten import oidn
    from quieten.device import Device
    device = Device()
    report = {"command": " ".join(sys.argv), "date": time.strftime("%Y-%m-%d %H:%M"),
              "loadavg_start": os.getloadavg(), "shots": {}}
    work = Path(tempfile.mkdtemp(prefix="quieten-lightmatch-"))
    for key in a.shots:
        print(f"== {key}", flush=True)
        report["shots"][key] = run_shot(key, a.variants, device, work,
                                        not a.no_oidn and oidn.available(), a.frames,
                                        a.clean_level)
        for name, m in report["shots"][key]["methods"].items():
            x = (f"{m['relmse_x']:.3f}x / {m['flicker_x']:.3f}x" if "relmse_x" in m
                 else f"{m['relmse']:.5f} / {m['flicker']:.5f}")
            print(f"  {name:12s} relMSE / flicker {x}, mean weight {m['mean_weight']:.3f}",
                  flush=True)
        report["loadavg_end"] = os.getloadavg()
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
