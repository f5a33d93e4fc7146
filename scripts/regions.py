#!/usr/bin/env python3
"""Where stage 4 loses, per region: relMSE of quieten's variants and OIDN over each object's
pixels and over textured / flat pixels, with how much of the reference's texture each keeps.

    QUIETEN_CORPUS=/work/corpus python scripts/regions.py --shots refraction thin_fence \\
        light_change fast_object --json build/regions.json

Regions of frame t: each object of the noisy frame's Object Index pass (names from the render's
``anim.json`` or ``scene.json`` where found), ``textured`` (the noisy frame's Denoising Albedo
luminance differs from a 4-neighbour's by more than TEXTURED) and ``flat`` (the rest). Per region
and method: two-group relMSE (scripts/harness.py's score, restricted to the region) and
``kept``, the share of the reference's high-pass (x minus its 3x3 box mean) that the result
reproduces (<hp(x), hp(ref)> / <hp(ref), hp(ref)>, each pixel weighted by 1 / (ref^2 + eps) as
relMSE is): below 1 is texture blurred away, and ``extra``, the result's high-pass energy not
explained by the reference's, relative to the reference's (noise left); ``seen_through`` (the
Transmission Color pass's luminance above SEEN_THROUGH: glass, where the vectors describe the
surface and not what is seen through it) where the frame has that pass. Methods: ``defaults``
(with --confidence-aov: the same colour), ``stage3`` (--no-spatial), ``finish``
(--finish oidn), ``r0`` (--radius 0, the single-frame fallback), ``demod`` (--demodulate with the
shot's albedo pass, where it has one), ``oidn`` (per frame, high, albedo + normal) and every
``--variant NAME:field=value,...`` (Settings fields, e.g. ``r3:radius=3``); ``--methods`` picks a
subset of the built-in ones. Whole-frame FLIP and flicker come from scripts/harness.py's score.
Three oracles (bounds, not methods): each method's result put on the seen-through pixels of the
defaults' (or finish's) frame; on the pixels where stage 2b accepted fewer than FALLBACK
effective samples (the defaults' confidence: the single-frame fallback's share of the shot); and
``finish`` with OIDN per frame mixed in by that confidence, after the finish or into the blend
it finishes (finish_swaps). A ``--variant`` named like a built-in method replaces it (e.g.
``defaults:zero_motion=trust,confidence_aov=true`` on a shot whose vectors are zero).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import CORPUS, DATA, shot_by_key, score  # scripts/ is on sys.path
from hard_shots import RAW   # where the corpus's renders (and their anim.json) are
from quality import run_oidn, run_pipeline

TEXTURED = 0.04             # albedo luminance step to a 4-neighbour that makes a pixel textured
SEEN_THROUGH = 0.1          # Transmission Color luminance above which a pixel is seen through glass
TRANSMISSION = "ViewLayer.Transmission Color"
# the defaults also write stage 2b's confidence (an extra channel: the colour is the same)
BASE_METHODS = {"defaults": {"confidence_aov": True}, "stage3": {"spatial": False},
                "finish": {"finish": "oidn"}, "r0": {"radius": 0}}
FALLBACK = 3.0              # stage 3's MIN_COUNT: fewer effective samples -> the fallback
ALBEDO_METHODS = ("demod",)  # the built-in methods that need the shot's albedo pass


def base_methods(shot, picked: list[str] | None) -> dict[str, dict]:
    """The built-in methods (name -> Settings fields) for this shot, in table order."""
    out = dict(BASE_METHODS)
    if shot.albedo:
        out["demod"] = {"demodulate": shot.albedo}
    return {k: v for k, v in out.items() if picked is None or k in picked}


def parse_variant(text: str) -> tuple[str, dict]:
    """'NAME:field=value,field=value' -> (NAME, {field: value}) typed by Settings' defaults."""
    from quieten.settings import Settings
    name, _, rest = text.partition(":")
    fields = {f.name: f for f in dataclasses.fields(Settings)}
    out = {}
    for item in filter(None, rest.split(",")):
        key, _, val = item.partition("=")
        if key not in fields:
            raise argparse.ArgumentTypeError(f"{text!r}: {key!r} is not a Settings field")
        default = getattr(Settings(), key)
        if isinstance(default, bool):
            out[key] = val.lower() in ("1", "true", "on")
        elif isinstance(default, (int, float)):
            out[key] = type(default)(val)
        else:   # "none" is a knob's choice where it has one (--finish none), else unset
            knob = fields[key].metadata.get("knob")
            out[key] = None if val == "none" and "none" not in (knob and knob.choices or ()) \
                else val
    if not name:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME:field=value,...")
    return name, out


def object_names(shot_dir: Path) -> dict[int, str]:
    """pass_index -> object name from the shot's scene.json or its render's anim.json (RAW)."""
    for p in (shot_dir / "scene.json", RAW / shot_dir.name / "anim.json"):
        if p.is_file():
            d = json.loads(p.read_text())
            idx = d.get("object_pass_index") or d.get("pass_index") or {}
            return {int(v): k for k, v in idx.items()}
    return {}


def regions(shot, t: int, names: dict[int, str]) -> dict[str, np.ndarray]:
    """Region name -> (H, W) bool mask of frame t."""
    from quieten import exr
    from quieten.frames import FramePattern
    img = exr.read_exr(FramePattern(shot.input).path(t))
    out = {"all": None}
    if "ViewLayer.Object Index" in img.layers():
        ids = np.rint(img.get_pass("ViewLayer.Object Index")[0]).astype(int)
        for i in np.unique(ids):
            if (ids == i).sum() >= 100:          # a region of a few pixels says nothing
                out[names.get(int(i), f"id {i}")] = ids == i
    if shot.albedo and shot.albedo in img.layers():
        a = img.get_pass(shot.albedo)[:3].astype(np.float64)
        lum = 0.2126 * a[0] + 0.7152 * a[1] + 0.0722 * a[2]
        p = np.pad(lum, 1, mode="edge")
        step = np.max([np.abs(p[1:-1, 1:-1] - p[:-2, 1:-1]), np.abs(p[1:-1, 1:-1] - p[2:, 1:-1]),
                       np.abs(p[1:-1, 1:-1] - p[1:-1, :-2]), np.abs(p[1:-1, 1:-1] - p[1:-1, 2:])], 0)
        out["textured"], out["flat"] = step > TEXTURED, step <= TEXTURED
    if TRANSMISSION in img.layers():   # where the vectors describe the glass, not what it shows
        tc = img.get_pass(TRANSMISSION)[:3].astype(np.float64)
        seen = 0.2126 * tc[0] + 0.7152 * tc[1] + 0.0722 * tc[2] > SEEN_THROUGH
        if seen.sum() >= 100:                    # Cycles writes the pass on shots without glass
            out["seen_through"] = seen
    return out


def highpass(x: np.ndarray) -> np.ndarray:
    """x minus its 3x3 box mean (edge-replicated), per channel."""
    p = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="edge")
    h, w = x.shape[1:]
    box = sum(p[:, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)) / 9
    return x - box


def region_scores(shot, images: dict, masks: dict) -> dict:
    """Per region: two-group relMSE, texture kept and extra high-pass (module docstring)."""
    from quieten import metrics as M
    res = {}
    names = list(dict.fromkeys(n for t in shot.frames for n in masks[t]))  # in any frame
    for name in names:
        rel, dot, ref2, extra = [], 0.0, 0.0, 0.0
        for t in shot.frames:
            m = masks[t].get(name)
            if name != "all" and m is None:
                continue
            rel.append(M.relmse_unbiased(images[t], shot.ref_a[t], shot.ref_b[t], mask=m))
            hx = highpass(images[t])
            ha, hb = highpass(shot.ref_a[t]), highpass(shot.ref_b[t])
            sel = (slice(None),) if m is None else (slice(None), m)
            # relative, as relMSE: in linear units a few highlights would outweigh every texture
            r = 0.5 * (shot.ref_a[t] + shot.ref_b[t])
            w = (1.0 / (r * r + M.EPS))[sel]
            # the two groups' product: the reference's own noise does not count as texture
            dot += float((w * hx[sel] * 0.5 * (ha[sel] + hb[sel])).sum())
            ref2 += float((w * ha[sel] * hb[sel]).sum())
            extra += float((w * hx[sel] ** 2).sum())
        if not rel:
            continue
        k = dot / ref2 if ref2 > 0 else float("nan")
        res[name] = {"relmse": float(np.nanmean(rel)), "kept": k,
                     "extra": (extra - 2 * k * dot + k * k * ref2) / ref2 if ref2 > 0 else float("nan")}
    return res


def seen_through_swaps(shot, images: dict, masks: dict) -> dict:
    """What the seen-through pixels cost: the whole frame's two-group relMSE when each method's
    result outside them is kept and another method's is put inside ({outside: {inside: relMSE}});
    an oracle bound for treating glass differently, not a method."""
    from quieten import metrics as M
    out = {}
    for outer in ("defaults", "finish"):
        if outer not in images:
            continue
        out[outer] = {}
        for inner, imgs in images.items():
            rel = [M.relmse_unbiased(np.where(masks[t]["seen_through"][None], imgs[t],
                                              images[outer][t]), shot.ref_a[t], shot.ref_b[t])
                   for t in shot.frames]
            out[outer][inner] = float(np.mean(rel))
    return out


def confidence(shot, out_dir: Path) -> dict:
    """Frame -> (H, W) effective number of accepted samples from a run with confidence_aov;
    None where a frame has no such channel (a run without stage 2b)."""
    from quieten import exr
    from quieten.frames import FramePattern
    pat, out = FramePattern(str(out_dir / "o.####.exr")), {}
    for t in shot.frames:
        img = exr.read_exr(pat.path(t))
        part, _ = img.locate(shot.layer)
        names = [c for c in part.channel_types if c.endswith("quieten_confidence")]
        if not names:
            return None
        out[t] = img.get_channels(names[:1], part.index)[0]
    return out


def fallback_swaps(shot, images: dict, conf: dict) -> dict:
    """What the pixels with fewer than FALLBACK effective samples (stage 2b's confidence, about
    those stage 3 hands to the single-frame fallback) cost: the share of pixels, the share of
    the defaults' error on them, and the whole frame's two-group relMSE with another method's
    result there ({"pixels", "error", "swap": {inside: relMSE}}); an oracle bound, not a method."""
    from quieten import metrics as M
    low = {t: conf[t] < FALLBACK for t in shot.frames}
    err = []
    for t in shot.frames:
        a, b = shot.ref_a[t], shot.ref_b[t]
        r = 0.5 * (a + b)
        e = ((images["defaults"][t] - a) * (images["defaults"][t] - b) / (r * r + M.EPS)).mean(0)
        err.append(float(e[low[t]].sum() / e.sum()) if e.sum() > 0 else float("nan"))
    swap = {inner: float(np.mean([M.relmse_unbiased(np.where(low[t][None], imgs[t],
                                                             images["defaults"][t]),
                                                    shot.ref_a[t], shot.ref_b[t])
                                  for t in shot.frames]))
            for inner, imgs in images.items()}
    return {"pixels": float(np.mean([low[t].mean() for t in shot.frames])),
            "error": float(np.nanmean(err)), "swap": swap}


def frame_guides(shot, t: int):
    """The noisy frame's albedo and normal as OIDN takes them (quality.run_oidn's clipping)."""
    from quieten import exr
    from quieten.frames import FramePattern
    img = exr.read_exr(FramePattern(shot.input).path(t))
    return (np.clip(img.get_pass(shot.albedo)[:3], 0, 1),
            np.clip(img.get_pass(shot.normal)[:3], -1, 1))


def finish_weight(conf: np.ndarray, rule: str) -> np.ndarray:
    """The finish's share per pixel (the rest: OIDN on the raw frame) under an oracle rule."""
    if rule == "low":                      # OIDN's own value where the fallback takes the pixel
        return (conf >= FALLBACK).astype(np.float64)
    if rule == "c/3":
        return np.minimum(1.0, conf / FALLBACK)
    return np.clip((conf - 1.0) / (FALLBACK - 1.0), 0.0, 1.0)   # "(c-1)/2": c = 1 is one sample


def finish_swaps(shot, images: dict, conf: dict) -> dict:
    """--finish oidn with OIDN-on-the-raw-frame where stage 2b accepted few samples: the finish
    blended with OIDN per frame by finish_weight (after: OIDN's result mixed in) or the blend
    OIDN finishes pre-filled with it (before: a second OIDN run on the mixed input); the whole
    frame's two-group relMSE and flicker ({rule: {"relmse", "flicker"}}); an oracle, not a method."""
    from quieten.oidn import denoise_oidn
    fin, raw = images["finish"], images["oidn"]
    out = {"finish": fin}
    for rule in ("low", "c/3", "(c-1)/2"):
        w = {t: finish_weight(conf[t], rule)[None] for t in shot.frames}
        out[f"after {rule}"] = {t: w[t] * fin[t] + (1 - w[t]) * raw[t] for t in shot.frames}
        if "stage3" in images and shot.albedo and shot.normal:
            pre = {t: (w[t] * images["stage3"][t] + (1 - w[t]) * raw[t]).astype(np.float32)
                   for t in shot.frames}
            out[f"before {rule}"] = {t: denoise_oidn(pre[t], *frame_guides(shot, t), hdr=True,
                                                     quality="high").astype(np.float64)
                                     for t in shot.frames}
    res = {}
    for name, imgs in out.items():
        sc = score(shot, imgs, with_flip=False)
        res[name] = {"relmse": sc["relmse"], "flicker": sc["flicker"]}
    return res


def _scored(shot, imgs: dict, masks: dict, fields: dict, sec: float) -> dict:
    whole = score(shot, imgs, with_flip=True)   # the harness's FLIP and flicker, whole frame
    return {"fields": fields, "seconds": sec, "regions": region_scores(shot, imgs, masks),
            "flicker": whole["flicker"], "flip": whole["flip"]}


def run_shot(key: str, variants: dict, work: Path, device, with_oidn: bool,
             picked: list[str] | None = None) -> dict:
    from quieten import oidn
    shot = shot_by_key(key, work)
    shot_dir = Path(shot.input).parents[1]
    masks = {t: regions(shot, t, object_names(shot_dir)) for t in shot.frames}
    mid = masks[shot.frames[len(shot.frames) // 2]]
    out = {"frames": shot.frames, "pixels": {n: int(m.sum()) if m is not None else None
                                            for n, m in mid.items()},
           "methods": {}}
    images = {}
    for name, fields in (base_methods(shot, picked) | variants).items():
        t0 = time.perf_counter()
        images[name], sec = run_pipeline(shot, device, work / shot.name, name,
                                         lambda s, f=fields: dataclasses.replace(s, **f))
        out["methods"][name] = _scored(shot, images[name], masks, fields, sec)
        print(f"  {name:14s} " + " ".join(f"{n} {v['relmse']:.5f}"
              for n, v in out["methods"][name]["regions"].items())
              + f" ({time.perf_counter() - t0:.0f} s)", flush=True)
    if with_oidn and oidn.available():
        images["oidn"], sec = run_oidn(shot, work / shot.name / "oidn")
        out["methods"]["oidn"] = _scored(shot, images["oidn"], masks, {}, sec)
        print("  oidn           " + " ".join(f"{n} {v['relmse']:.5f}" for n, v in
                                              out["methods"]["oidn"]["regions"].items()), flush=True)
    if all("seen_through" in m for m in masks.values()):
        out["seen_through_swaps"] = seen_through_swaps(shot, images, masks)
    conf = confidence(shot, work / shot.name / "defaults") if "defaults" in images else None
    if conf is not None:
        out["fallback_swaps"] = fallback_swaps(shot, images, conf)
        if "finish" in images and "oidn" in images:
            out["finish_swaps"] = finish_swaps(shot, images, conf)
    return out


def markdown(report: dict) -> str:
    """Per shot: relMSE per region as a multiple of OIDN's (OIDN's own row absolute), kept/extra."""
    lines = []
    for shot, sh in report["shots"].items():
        regs = list(next(iter(sh["methods"].values()))["regions"])
        oidn = sh["methods"].get("oidn")
        lines += [f"#### {shot} (frames {sh['frames'][0]}..{sh['frames'][-1]}; relMSE "
                  + ("as x OIDN's" if oidn else "") + "; texture kept / extra high-pass)", "",
                  "| method | " + " | ".join(f"{r} ({sh['pixels'].get(r) or 'all'} px)" for r in regs)
                  + " | FLIP | flicker |",
                  "|---" * (len(regs) + 3) + "|"]
        for m, r in sh["methods"].items():
            cells = []
            for reg in regs:
                v = r["regions"].get(reg)
                if v is None:
                    cells.append("-")
                    continue
                if oidn and m != "oidn" and reg in oidn["regions"]:
                    rel = f"{v['relmse'] / oidn['regions'][reg]['relmse']:.2f}x"
                else:
                    rel = f"{v['relmse']:.5f}"
                cells.append(f"{rel} ({v['kept']:.2f}/{v['extra']:.2f})")
            fl = r["flicker"]
            if oidn and m != "oidn" and fl is not None:
                flc = f"{fl / oidn['flicker']:.2f}x"
            else:
                flc = "n/a" if fl is None else f"{fl:.5f}"
            fp = r.get("flip")   # absolute: FLIP is a perceptual score, not an error energy
            lines.append(f"| {m} | " + " | ".join(cells)
                         + f" | {'n/a' if fp is None else format(fp, '.4f')} | {flc} |")
        lines.append("")
        oidn_all = oidn["regions"]["all"]["relmse"] if oidn else None
        val = lambda v: f"{v / oidn_all:.2f}x" if oidn_all else f"{v:.5f}"
        for outer, row in sh.get("seen_through_swaps", {}).items():
            lines += [f"Oracle, whole frame: {outer} outside the seen-through pixels, another "
                      "method inside: " + ", ".join(f"{inner} {val(v)}" for inner, v in row.items()),
                      ""]
        fb = sh.get("fallback_swaps")
        if fb:
            lines += [f"Oracle, whole frame: defaults where >= {FALLBACK:g} effective samples were "
                      f"accepted, another method on the rest ({fb['pixels']:.0%} of the pixels, "
                      f"{fb['error']:.0%} of the defaults' error): "
                      + ", ".join(f"{inner} {val(v)}" for inner, v in fb["swap"].items()), ""]
        fs = sh.get("finish_swaps")
        if fs and oidn:
            lines += ["Oracle, whole frame: --finish oidn with OIDN per frame where few samples "
                      "were accepted (relMSE / flicker): "
                      + ", ".join(f"{k} {v['relmse'] / oidn_all:.2f}x / "
                                  f"{v['flicker'] / oidn['flicker']:.2f}x" for k, v in fs.items()),
                      ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+",
                    default=["refraction", "thin_fence", "light_change", "fast_object"])
    ap.add_argument("--variant", action="append", type=parse_variant, default=[],
                    help="NAME:field=value,... (Settings fields); repeat")
    ap.add_argument("--methods", nargs="+", default=None,
                    help="built-in methods to run (default all: "
                         + " ".join(list(BASE_METHODS) + list(ALBEDO_METHODS)) + ")")
    ap.add_argument("--no-oidn", action="store_true")
    ap.add_argument("--json", type=Path, default=Path("build") / "regions.json")
    ap.add_argument("--markdown-only", action="store_true", help="the tables of an existing --json")
    a = ap.parse_args(argv)
    if a.markdown_only:
        print(markdown(json.loads(a.json.read_text())))
        return 0
    from quieten.device import Device
    device = Device()
    report = {"command": " ".join(sys.argv), "date": time.strftime("%Y-%m-%d"),
              "loadavg_start": os.getloadavg(), "data": str(DATA), "corpus": str(CORPUS),
              "shots": {}}
    work = Path(tempfile.mkdtemp(prefix="quieten-regions-"))
    for key in a.shots:
        print(f"== {key}", flush=True)
        report["shots"][key] = run_shot(key, dict(a.variant), work, device, not a.no_oidn,
                                       a.methods)
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(report, indent=1))
    report["loadavg_end"] = os.getloadavg()
    a.json.write_text(json.dumps(report, indent=1))
    print(markdown(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
