#!/usr/bin/env python3
"""Quality harness: quieten and its peers on the same frames, the same metrics, one script.

    python scripts/quality.py --json build/quality.json --crops docs/img --update-docs

Shots: goddard seq0-2 (static, aligned samples, ground truth), cycles fast_object and
dynamic_light (frames 3..12, two-group relMSE and flicker with the true motion), and a synthetic
pan (quieten.synthetic, exact clean reference and motion). Methods, each on the same frames:

  noisy        the input frame
  mean         plain temporal mean of the window along the renderer's motion (stage 2 gather
               without identifier rejection, then an unweighted mean of the valid samples)
  stage3       quieten stages 1-3 only: Settings(spatial=False) through quieten.shot.run.denoise
  stage4       stage 4 on the aligned window without the blend: the gathered samples (stage 2,
               with rejection), their plain statistics, stage 4 with mu='mean' (the author's
               method: 'alone' means without stage 3's blend, not without the window; for stage 4
               on one frame, --points 0,SEARCH runs radius 0, where stage 4 reads the frame's
               own spatial noise variance)
  quieten      the full pipeline with default Settings (denoise())
  preset:NAME  the full pipeline with quieten.presets NAME
  point:...    the full pipeline at each --points (radius, search), other knobs the defaults
  oidn         Intel Open Image Denoise 2.5 per frame, HDR, quality high, with albedo + normal
               where the shot has them (optional: skipped when pyoidn is missing)
  oidn-mean5   Goddard only: OIDN (high, HDR) on the plain mean of the 5 frames around each
               frame (the aligned samples r=2 sees), the peer of a static shot
  cpp          the author's C++ output (Goddard only, stored PPM, n=5)

--sweep adds a grid of (radius, window, read) on the Cycles shots (what the presets are chosen
from). Seconds per frame are wall time on this machine: denoise() per frame including EXR
read/write and program loading (from the binary cache); stage-level methods
time their device calls; OIDN per frame as a job would run it (the frame's EXR read, OIDN, the
frame written with the beauty replaced: run_oidn).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import (CPP_SECONDS_512, DATA, ROOT, Gathered, Shot, corpus_shots, cycles_shot,
                     device_label, parse_points, point_label, read_rgb, score, shot_by_key,
                     shot_settings, update_docs)  # scripts/ is on sys.path

CROP = 96                   # side of the square crops in the PNGs


# ----------------------------------------------------------------------------- methods
def run_pipeline(shot: Shot, device, workdir: Path, tag: str, settings_fn):
    """denoise() over the shot's frames; (frame -> image, seconds per frame)."""
    from quieten.frames import FramePattern
    from quieten.shot.run import denoise
    out = str(workdir / tag / "o.####.exr")
    s = settings_fn(shot_settings(shot, out))
    # no warm-up frame: programs come from PoCL's/pyopencl's binary cache; a user pays that too
    t0 = time.perf_counter()
    res = denoise(s, device=device)
    sec = (time.perf_counter() - t0) / len(res.written)
    pat = FramePattern(out)
    return {t: read_rgb(pat.path(t), shot.layer) for t in shot.frames}, sec


def run_mean(shot: Shot, device):
    g = Gathered(shot, device, ident=False)
    out, secs = {}, []
    for t in shot.frames:
        x, v, sec = g.window(t)
        t0 = time.perf_counter()
        w = v[:, None].astype(np.float64)
        out[t] = (x * w).sum(0) / np.maximum(w.sum(0), 1)
        secs.append(sec + time.perf_counter() - t0)
    return out, statistics.median(secs)


def run_stage4_alone(shot: Shot, device):
    from quieten.settings import Settings
    from quieten.stages.spatial_filter import SpatialFilter
    from quieten.stages.temporal_blend import TemporalBlend
    d = Settings()
    g = Gathered(shot, device, ident=True)
    blend = TemporalBlend(device)              # the normal rules, as the defaults
    sf = SpatialFilter(device, K=d.window, alpha=d.alpha, beta=d.beta, blur_mode=d.blur_mode,
                       mu="mean")
    out, secs = {}, []
    for i, t in enumerate(shot.frames):
        x, v, sec = g.window(t)
        t0 = time.perf_counter()
        _, stats = blend.run(x, v)          # only its statistics are used (mu='mean')
        out[t] = sf.run(x, v, stats).astype(np.float64)
        if i:                               # the first frame builds the programs
            secs.append(sec + time.perf_counter() - t0)
    return out, statistics.median(secs)


def run_oidn(shot: Shot, workdir: Path):
    """OIDN per frame as a farm job runs it, timed like denoise(): the frame's EXR read, its
    layers denoised, the frame written with the beauty replaced and every other channel kept
    (quieten.exr, as the pipeline reads and writes)."""
    from quieten import exr
    from quieten.frames import FramePattern
    from quieten.oidn import denoise_oidn
    pat = FramePattern(shot.input)
    workdir.mkdir(parents=True, exist_ok=True)
    exr.use_cpus()   # the EXR threads denoise() uses, so that both pay the same I/O
    out, secs = {}, []
    for t in shot.frames:
        t0 = time.perf_counter()
        img = exr.read_exr(pat.path(t))
        layer = shot.layer if shot.layer is not None else ""
        c = img.get_pass(layer)
        a = n = None
        if shot.albedo:
            a = np.clip(img.get_pass(shot.albedo)[:3], 0, 1)
            n = np.clip(img.get_pass(shot.normal)[:3], -1, 1)
        y = denoise_oidn(c[:3], a, n, hdr=True, quality="high")
        full = np.array(c, np.float32)
        full[:3] = y
        img.set_pass(layer, full)
        exr.write_exr_atomic(img, workdir / f"oidn.{t:04d}.exr")
        secs.append(time.perf_counter() - t0)
        out[t] = y.astype(np.float64)
    return out, statistics.median(secs[1:] or secs)


def run_oidn_mean(shot: Shot, radius: int = 2):
    """OIDN (high, HDR, colour only) on the plain mean of the 2 radius + 1 frames around each
    scored frame: the peer of a static shot whose frames are aligned samples (Goddard's Cornell
    sequences, where that mean is what a temporal denoiser starts from)."""
    from quieten.frames import FramePattern
    from quieten.oidn import denoise_oidn
    pat = FramePattern(shot.input)
    out, secs = {}, []
    for t in shot.frames:
        t0 = time.perf_counter()
        window = [read_rgb(pat.path(g), shot.layer) for g in range(t - radius, t + radius + 1)
                  if pat.path(g).is_file()]
        mean = np.mean(window, 0).astype(np.float32)
        out[t] = denoise_oidn(mean, None, None, hdr=True, quality="high").astype(np.float64)
        secs.append(time.perf_counter() - t0)
    return out, statistics.median(secs)


def run_noisy(shot: Shot):
    from quieten.frames import FramePattern
    pat = FramePattern(shot.input)
    return {t: read_rgb(pat.path(t), shot.layer) for t in shot.frames}, 0.0


# ----------------------------------------------------------------------------- crops
def tone8(x):
    from quieten.metrics import tonemap
    return (tonemap(x).transpose(1, 2, 0) * 255 + 0.5).astype(np.uint8)


def pick_crop(shot: Shot, noisy: dict) -> tuple[int, int]:
    """The CROP x CROP window where the noisy centre frame's error is largest (where methods differ)."""
    t = shot.frames[len(shot.frames) // 2]
    ref = shot.reference(t)
    err = ((noisy[t] - ref) ** 2 / (ref ** 2 + 0.01)).mean(0)
    h, w = err.shape
    c = min(CROP, h, w)
    ii = np.cumsum(np.cumsum(np.pad(err, ((1, 0), (1, 0))), 0), 1)
    box = ii[c:, c:] - ii[:-c, c:] - ii[c:, :-c] + ii[:-c, :-c]
    y, x = np.unravel_index(np.argmax(box), box.shape)
    return int(y), int(x)


def save_crops(shot: Shot, results: dict, outdir: Path, order: list) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = shot.frames[len(shot.frames) // 2] if shot.kind != "goddard" else shot.frames[0]
    y, x = pick_crop(shot, results["noisy"]["images"])
    c = min(CROP, *shot.size)
    panels = [(m, results[m]["images"][t]) for m in order if m in results
              and t in results[m]["images"]] + [("reference", shot.reference(t))]
    fig, axes = plt.subplots(1, len(panels), figsize=(1.45 * len(panels), 1.75), dpi=100)
    for ax, (label, img) in zip(np.atleast_1d(axes), panels):
        ax.imshow(tone8(img[:, y:y + c, x:x + c]), interpolation="nearest")
        ax.set_title(label, fontsize=7)
        ax.axis("off")
    fig.tight_layout(pad=0.2, rect=(0, 0.07, 1, 1))
    fig.text(0.5, 0.01, f"{shot.name} frame {t}, crop x={x} y={y} ({c}x{c})", fontsize=7,
             ha="center", va="bottom")   # below the panels: a suptitle overlapped their titles
    outdir.mkdir(parents=True, exist_ok=True)
    path = outdir / f"crops_{shot.name}.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


# ----------------------------------------------------------------------------- render time
def render_time_saved(results_fast: dict, results_4: dict, results_64: dict, scene: dict) -> dict:
    """Which raw sample count quieten's 16 spp result matches (log-log interpolation)."""
    spp = {4: results_4, 16: results_fast["noisy"]["metrics"], 64: results_64}
    cpu = {n: scene["renders"][f"noisy_{n:03d}spp"]["mean_cpu_seconds_per_frame"] for n in spp}
    wall = {n: scene["renders"][f"noisy_{n:03d}spp"]["mean_wall_seconds_per_frame"] for n in spp}
    out = {"render_cpu_s": cpu, "render_wall_s": wall,
           "noisy": {n: {"relmse": spp[n]["relmse"], "flicker": spp[n]["flicker"]} for n in spp}}
    ns = sorted(spp)
    for method in [m for m in results_fast if m.startswith(("quieten", "preset:", "oidn", "stage"))]:
        row = {}
        for key in ("relmse", "flicker"):
            e = results_fast[method]["metrics"][key]
            xs, ys = np.log([float(n) for n in ns]), np.log([spp[n][key] for n in ns])
            # error falls with spp: interpolate (extrapolate at the ends) log error vs log spp
            slope = np.polyfit(xs, ys, 1)[0]
            if e >= spp[ns[0]][key]:
                eq = ns[0] * math.exp((math.log(e) - ys[0]) / slope)
            elif e <= spp[ns[-1]][key]:
                eq = ns[-1] * math.exp((math.log(e) - ys[-1]) / slope)
            else:
                eq = float(np.exp(np.interp(-math.log(e), -ys, xs)))
            lc = np.log([cpu[n] for n in ns])
            eq_cpu = float(np.exp(np.interp(math.log(eq), xs, lc, left=None, right=None)))
            if eq > ns[-1]:   # beyond 64 spp: render time grows linearly in spp
                eq_cpu = cpu[ns[-1]] * eq / ns[-1]
            row[key] = {"equivalent_spp": eq, "equivalent_render_cpu_s": eq_cpu,
                        "extrapolated": not ns[0] <= eq <= ns[-1]}
        row["denoise_s_per_frame"] = results_fast[method]["seconds"]
        out[method] = row
    return out


# ----------------------------------------------------------------------------- tables
LABEL = {"noisy": "noisy input", "mean": "plain temporal mean (window, along motion)",
         "stage3": "quieten stage 3 alone (spatial off)",
         "stage4": "the paper's stage 4 alone (aligned window, no blend)",
         "quieten": "**quieten full pipeline (defaults)**", "oidn": "OIDN 2.5 high, per frame",
         "oidn-mean5": "OIDN 2.5 high on the mean of the 5 frames around each",
         "quieten+oidn": "quieten + OIDN finish (--finish oidn)",
         "cpp": "author's C++ (n=5, stored)"}


def _f(v, fmt):
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def table(name: str, res: dict, device: str) -> str:
    lines = ["| method | relMSE | PSNR dB | SSIM | FLIP | flicker | s/frame | device |",
             "|---|---|---|---|---|---|---|---|"]
    for m, r in res.items():
        k = r["metrics"]
        label = LABEL.get(m, m.replace("preset:", "quieten preset ").replace("point:", "quieten "))
        dev = r.get("device", device)
        lines.append(f"| {label} | {_f(k['relmse'], '.5f')} | {_f(k['psnr'], '.2f')} | "
                     f"{_f(k['ssim'], '.4f')} | {_f(k['flip'], '.4f')} | {_f(k['flicker'], '.5f')} | "
                     f"{_f(r['seconds'], '.3f')} | {dev} |")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- main
# (radius, K, read): the cost axis (2r+1) K^2 from 27 to 245, and the read mode at two points
SWEEP = [(1, 3, "nearest"), (1, 5, "nearest"), (2, 3, "nearest"), (2, 5, "nearest"),
         (2, 7, "nearest"), (3, 5, "nearest"), (3, 7, "nearest"), (2, 5, "bilinear"),
         (2, 7, "bilinear"), (3, 3, "nearest"), (2, 3, "bilinear"), (1, 3, "bilinear"),
         (4, 3, "nearest"), (2, 1, "nearest")]


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+",
                    default=["goddard0", "goddard1", "goddard2", "fast_object", "dynamic_light",
                             "synthetic"],
                    help="shot keys; 'corpus' adds every complete shot of the hard-shot corpus "
                         "(scripts/hard_shots.py, $QUIETEN_CORPUS)")
    ap.add_argument("--json", type=Path, default=ROOT / "build" / "quality.json")
    ap.add_argument("--crops", type=Path, default=None, help="write PNG crops to this folder")
    ap.add_argument("--update-docs", action="store_true",
                    help="replace the quality section of docs/benchmarks.md with the tables")
    ap.add_argument("--no-flip", action="store_true")
    ap.add_argument("--no-oidn", action="store_true")
    ap.add_argument("--no-presets", action="store_true")
    ap.add_argument("--sweep", action="store_true", help="(radius, window, read) grid, Cycles shots")
    ap.add_argument("--sweep-only", action="store_true", help="the sweep without the methods")
    ap.add_argument("--sweep-grid", default=None,
                    help="points 'r,K,read;r,K,read' (default: SWEEP)")
    ap.add_argument("--sweep-frames", default="6-9",
                    help="frames of the sweep (a subset of 3..12 keeps it affordable)")
    ap.add_argument("--preset-shots", nargs="+",
                    default=["goddard_seq0", "goddard_seq1", "goddard_seq2", "fast_object",
                             "dynamic_light", "synthetic_pan"],
                    help="shots (by name) that also run each preset (default: all)")
    ap.add_argument("--points", type=parse_points, default=[],
                    help="more (radius, search) points of the full pipeline on every shot, "
                         "'r,search;r,search' (the defaults otherwise)")
    ap.add_argument("--markdown-only", action="store_true",
                    help="print (and with --update-docs write) the tables of an existing --json")
    return ap


@dataclasses.dataclass
class Run:
    """What every shot of one run shares: the options, the device, the work folder and the
    report and crops gathered so far."""
    opts: argparse.Namespace
    device: object
    dev_name: str
    work: Path
    report: dict
    crops: dict = dataclasses.field(default_factory=dict)


def add_method(run: Run, shot: Shot, res: dict, m: str, imgs, sec: float, dev=None) -> None:
    """Score one method's images into ``res`` and print its line."""
    res[m] = {"images": imgs, "seconds": sec, "device": run.dev_name if dev is None else dev,
              "metrics": score(shot, imgs, not run.opts.no_flip)}
    k = res[m]["metrics"]
    print(f"  {m:18s} relMSE {k['relmse']:.5f} PSNR {k['psnr']:.2f} SSIM {k['ssim']:.4f} "
          f"FLIP {_f(k['flip'], '.4f')} flicker {_f(k['flicker'], '.5f')} {sec:.3f} s/frame",
          flush=True)


def run_methods(run: Run, shot: Shot) -> dict:
    """Every method of the docstring on ``shot``: {method: images, seconds, device, metrics}."""
    from quieten import oidn
    from quieten.presets import PRESET_NAMES, apply_preset
    from quieten.settings import Settings
    a, device, wd, res = run.opts, run.device, run.work / shot.name, {}
    add_method(run, shot, res, "noisy", *run_noisy(shot), dev="-")
    add_method(run, shot, res, "mean", *run_mean(shot, device))
    add_method(run, shot, res, "stage3", *run_pipeline(
        shot, device, wd, "stage3", lambda s: dataclasses.replace(s, spatial=False)))
    add_method(run, shot, res, "stage4", *run_stage4_alone(shot, device))
    add_method(run, shot, res, "quieten", *run_pipeline(shot, device, wd, "full", lambda s: s))
    if "finish" in {f.name for f in dataclasses.fields(Settings)} and oidn.available():
        # issue 7's --finish oidn: OIDN on quieten's result
        add_method(run, shot, res, "quieten+oidn", *run_pipeline(
            shot, device, wd, "finish", lambda s: dataclasses.replace(s, finish="oidn")))
    if not a.no_presets and shot.name in a.preset_shots:
        for p in PRESET_NAMES:
            add_method(run, shot, res, f"preset:{p}", *run_pipeline(
                shot, device, wd, p, lambda s, p=p: apply_preset(s, p, explicit=set(shot.base))))
    for r, k in a.points:   # other (radius, search) points of the trade, on every shot
        add_method(run, shot, res, f"point:{point_label(r, k)}", *run_pipeline(
            shot, device, wd, f"r{r}s{k}",
            lambda s, r=r, k=k: dataclasses.replace(s, radius=r, search=k)))
    if not a.no_oidn and oidn.available():   # Goddard has no guides: colour only
        add_method(run, shot, res, "oidn", *run_oidn(shot, wd / "oidn"), dev="CPU (OIDN, 2 cores)")
        if shot.kind == "goddard":   # aligned samples: OIDN on their 5-frame mean too
            add_method(run, shot, res, "oidn-mean5", *run_oidn_mean(shot),
                       dev="CPU (OIDN, 2 cores)")
    if shot.cpp:
        res["cpp"] = {"images": shot.cpp, "seconds": CPP_SECONDS_512,
                      "device": "C++ 1 thread (cpp_speed.py)",
                      "metrics": score(shot, shot.cpp, not a.no_flip)}
    return res


def record_methods(run: Run, shot: Shot, res: dict) -> None:
    """The shot's crops (--crops), its table row and, for fast_object, the render time saved."""
    if run.opts.crops:
        run.crops[shot.name] = save_crops(shot, res, run.opts.crops,
                                          ["noisy", "mean", "stage3", "stage4", "oidn", "cpp",
                                           "quieten", "quieten+oidn"])
    run.report["shots"][shot.name] = {
        "size": list(shot.size), "frames": shot.frames,
        "methods": {m: {k: v for k, v in r.items() if k != "images"} for m, r in res.items()}}
    if shot.name == "fast_object":
        scene = json.loads((DATA / "cycles" / "fast_object" / "scene.json").read_text())
        other = {}
        for spp in (4, 64):
            s2 = cycles_shot("fast_object", spp)
            s2.ref_a, s2.ref_b = shot.ref_a, shot.ref_b
            other[spp] = score(s2, run_noisy(s2)[0], not run.opts.no_flip)
            print(f"  noisy {spp} spp: {other[spp]}", flush=True)
        run.report["render_time"] = render_time_saved(res, other[4], other[64], scene)


def run_sweep(run: Run, shot: Shot) -> None:
    """The (radius, window, read) grid on --sweep-frames of a Cycles shot, into the report."""
    a = run.opts
    f0, f1 = (int(v) for v in a.sweep_frames.split("-"))
    full_frames, shot.frames = shot.frames, list(range(f0, f1 + 1))
    rows = {}
    grid = SWEEP if not a.sweep_grid else [
        (int(p.split(",")[0]), int(p.split(",")[1]), p.split(",")[2])
        for p in a.sweep_grid.split(";")]
    for r, k, read in grid:
        tag = f"r{r}_K{k}_{read}"
        imgs, sec = run_pipeline(shot, run.device, run.work / shot.name, tag,
                                 lambda s: dataclasses.replace(s, radius=r, window=k, read=read))
        m = score(shot, imgs, with_flip=False)
        rows[tag] = {"radius": r, "window": k, "read": read, "seconds": sec,
                     "relmse": m["relmse"], "flicker": m["flicker"], "psnr": m["psnr"]}
        print(f"  sweep {tag:20s} relMSE {m['relmse']:.5f} flicker {m['flicker']:.5f} "
              f"{sec:.3f} s/frame", flush=True)
    run.report["sweep"].setdefault(shot.name, {}).update(rows)
    run.report["sweep_frames"] = a.sweep_frames
    shot.frames = full_frames


def main(argv=None) -> int:
    a = _parser().parse_args(argv)
    if a.markdown_only:
        md = markdown(json.loads(a.json.read_text()))
        print(md)
        if a.update_docs:
            update_docs(md, "quality", "Quality per shot")
        return 0

    from quieten.device import Device
    device = Device()
    dev_name = device_label(device)
    load0 = os.getloadavg()
    print(f"device: {dev_name}; load average {load0}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="quieten-quality-"))
    report = {"device": dev_name, "device_full": device.info.describe(), "loadavg_start": load0,
              "command": " ".join(sys.argv), "shots": {}, "sweep": {}}
    run = Run(a, device, dev_name, work, report)
    keys = [k for key in a.shots for k in (corpus_shots() if key == "corpus" else [key])]
    for key in keys:
        shot = shot_by_key(key, work)
        print(f"== {shot.name}: frames {shot.frames[0]}..{shot.frames[-1]}", flush=True)
        if not a.sweep_only:
            record_methods(run, shot, run_methods(run, shot))
        if a.sweep and shot.kind == "cycles":
            run_sweep(run, shot)
        save(report, run.crops, a.json)          # after every shot: a long run leaves its tables
    save(report, run.crops, a.json)
    md = markdown(report)
    print(md)
    if a.update_docs:
        update_docs(md, "quality", "Quality per shot")
    return 0


def save(report: dict, crops: dict, path: Path) -> None:
    report["loadavg_end"] = os.getloadavg()
    report["crops"] = crops
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, default=float))


def markdown(report: dict) -> str:
    out = [f"Device: {report['device_full']}. Load average at start {tuple(round(v, 2) for v in report['loadavg_start'])}, "
           f"at end {tuple(round(v, 2) for v in report['loadavg_end'])} (2 shared cores).", ""]
    for name, sh in report["shots"].items():
        h, w = sh["size"]
        out += [f"#### {name} ({w}x{h}, frames {sh['frames'][0]}..{sh['frames'][-1]})", "",
                table(name, sh["methods"], report["device"]), ""]
        if name in report.get("crops", {}):
            out += [f"![{name} crops]({Path(report['crops'][name]).relative_to('docs')})", ""]
    rt = report.get("render_time")
    if rt:
        out += ["#### Render time saved (fast_object)", "",
                "Raw renders: " + ", ".join(
                    f"{n} spp relMSE {rt['noisy'][n]['relmse']:.5f} / flicker "
                    f"{rt['noisy'][n]['flicker']:.5f} / {rt['render_cpu_s'][n]:.2f} CPU-s "
                    f"({rt['render_wall_s'][n]:.2f} s wall)" for n in rt["noisy"]), "",
                "| method on 16 spp | matches raw spp (relMSE) | render CPU-s of that | matches raw spp (flicker) | render CPU-s of that | denoise s/frame |",
                "|---|---|---|---|---|---|"]
        for m, row in rt.items():
            if m in ("render_cpu_s", "render_wall_s", "noisy"):
                continue
            e, f = row["relmse"], row["flicker"]
            star = lambda d: " (extrapolated)" if d["extrapolated"] else ""
            out.append(f"| {m} | {e['equivalent_spp']:.0f}{star(e)} | {e['equivalent_render_cpu_s']:.1f} | "
                       f"{f['equivalent_spp']:.0f}{star(f)} | {f['equivalent_render_cpu_s']:.1f} | "
                       f"{row['denoise_s_per_frame']:.2f} |")
        out.append("")
    for name, rows in report.get("sweep", {}).items():
        out += [f"#### Sweep on {name} (full pipeline, frames {report.get('sweep_frames', '?')}; "
                "relMSE two-group, flicker; s/frame)", "",
                "| radius | K | read | relMSE | flicker | PSNR | s/frame |", "|---|---|---|---|---|---|---|"]
        for r in rows.values():
            out.append(f"| {r['radius']} | {r['window']} | {r['read']} | {r['relmse']:.5f} | "
                       f"{r['flicker']:.5f} | {r['psnr']:.2f} | {r['seconds']:.3f} |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
