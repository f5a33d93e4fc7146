#!/usr/bin/env python3
"""The speed-accuracy frontier: error (relMSE, flicker) against seconds per megapixel on the
shots in ../shared (the Cornell sequences and the Cycles shots), every peer and every quieten
point (full pipeline, presets, sweep), from the JSON that scripts/quality.py wrote.

    python scripts/frontier.py build/quality.json --png docs/img/frontier.png

Prints which peers quieten dominates (some quieten point has lower-or-equal error AND
lower-or-equal seconds per megapixel, one of them strictly) and which it does not, per metric
and on both metrics at once (one point lower on relMSE, on flicker and on time).
The noisy input costs 0 denoiser seconds: it is plotted at the left edge and can only be
beaten, never dominated, on time.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from harness import ROOT, update_docs  # scripts/ is on sys.path when run as a script

SHOTS = ("goddard_seq0", "goddard_seq1", "goddard_seq2", "fast_object", "dynamic_light")
METRICS = (("relmse", "relMSE (two-group)"), ("flicker", "flicker (two-group, true motion)"))


def is_quieten(m: str) -> bool:
    return m.startswith("quieten") or m.startswith("preset:") or m.startswith("sweep:")


def points(report: dict, shot: str) -> dict:
    sh = report["shots"][shot]
    h, w = sh["size"]
    mp = h * w / 1e6
    pts = {m: {"spmp": r["seconds"] / mp, "relmse": r["metrics"]["relmse"],
               "flicker": r["metrics"]["flicker"]} for m, r in sh["methods"].items()
           if r["metrics"].get("flicker") is not None}   # the C++'s stored frames: no flicker
    for tag, r in report.get("sweep", {}).get(shot, {}).items():
        pts[f"sweep:{tag}"] = {"spmp": r["seconds"] / mp, "relmse": r["relmse"],
                               "flicker": r["flicker"]}
    return pts


def dominance(pts: dict, metric: str) -> dict:
    """peer -> the quieten point that dominates it, or None. Sweep points are plotted but not
    used here: they ran on other frames (--sweep-frames) in another process."""
    out = {}
    for p, v in pts.items():
        if is_quieten(p):
            continue
        best = None
        for q, u in pts.items():
            if not is_quieten(q) or q.startswith("sweep:"):
                continue
            if u[metric] <= v[metric] and u["spmp"] <= v["spmp"] and \
                    (u[metric] < v[metric] or u["spmp"] < v["spmp"]):
                if best is None or u[metric] < pts[best][metric]:
                    best = q
        out[p] = best
    return out


def figure(report: dict):
    """The frontier figure: labels placed clear of each other and of the markers, log axes
    labelled with plain numbers (quieten.plots)."""
    from quieten import plots
    plt = plots.pyplot()
    shots = [s for s in SHOTS if s in report["shots"]]
    fig, axes = plt.subplots(len(METRICS), len(shots), figsize=(4.8 * len(shots), 7.2),
                             dpi=90, squeeze=False, layout="constrained")
    for j, shot in enumerate(shots):
        pts = points(report, shot)
        floor = min(v["spmp"] for v in pts.values() if v["spmp"] > 0) / 4
        for i, (metric, label) in enumerate(METRICS):
            ax = axes[i][j]
            sweep = [(v["spmp"], v[metric]) for m, v in pts.items() if m.startswith("sweep:")]
            if sweep:
                ax.scatter(*zip(*sweep), s=10, c="0.75")   # grey: the preset sweep (other frames)
            named = [(m, v) for m, v in pts.items() if not m.startswith("sweep:")]
            xs = [max(v["spmp"], floor) for _, v in named]
            ys = [v[metric] for _, v in named]
            for (m, v), x, y in zip(named, xs, ys):
                q = is_quieten(m)
                ax.scatter([x], [y], s=36 if q else 28, marker="o" if q else "s",
                           c="tab:red" if q else "tab:blue", zorder=3)
            # room for the labels at the edges, then the log ticks for the final limits
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.margins(x=0.18, y=0.15)
            ax.autoscale_view()
            plots.readable_log_axis(ax, "x", fontsize=7)
            plots.readable_log_axis(ax, "y", fontsize=7)
            ax.set_xlabel("seconds per megapixel (this machine)", fontsize=7)
            ax.set_ylabel(label, fontsize=7)
            ax.set_title(shot, fontsize=8)
            ax.grid(True, which="both", lw=0.3, alpha=0.5)
    sweep_note = (f", grey = sweep (frames {report['sweep_frames']})"
                  if report.get("sweep") else "")
    fig.suptitle(f"error vs cost: red = quieten (defaults, presets), blue = peers{sweep_note}; "
                 f"{report.get('device', '')}", fontsize=7)
    # the final layout first, then frozen: labels are placed in display space
    fig.canvas.draw()
    fig.set_layout_engine("none")
    for j, shot in enumerate(shots):
        pts = points(report, shot)
        floor = min(v["spmp"] for v in pts.values() if v["spmp"] > 0) / 4
        for i, (metric, _) in enumerate(METRICS):
            ax = axes[i][j]
            named = [(m, v) for m, v in pts.items() if not m.startswith("sweep:")]
            plots.place_labels(ax, [max(v["spmp"], floor) for _, v in named],
                               [v[metric] for _, v in named],
                               [m.replace("preset:", "") + (" (0 s)" if v["spmp"] == 0 else "")
                                for m, v in named], fontsize=6.5,
                               avoid=[(v["spmp"], v[metric]) for m, v in pts.items()
                                      if m.startswith("sweep:")])
    return fig


def plot(report: dict, png: Path) -> None:
    fig = figure(report)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=90)
    import matplotlib.pyplot as plt
    plt.close(fig)


def dominance_both(pts: dict) -> dict:
    """peer -> the quieten points (not sweep points) strictly lower on relMSE, on flicker and on
    seconds per megapixel at once."""
    out = {}
    for p, v in pts.items():
        if is_quieten(p):
            continue
        out[p] = [q for q, u in pts.items() if is_quieten(q) and not q.startswith("sweep:")
                  and u["relmse"] < v["relmse"] and u["flicker"] < v["flicker"]
                  and u["spmp"] < v["spmp"]]
    return out


def summary(report: dict) -> str:
    lines = []
    for shot in SHOTS:
        if shot not in report["shots"]:
            continue
        pts = points(report, shot)
        both = dominance_both(pts)
        if "oidn" in both:
            who = ", ".join(both["oidn"]) or "no quieten point"
            lines.append(f"- **{shot}, relMSE, flicker and time at once, against OIDN**: {who}.")
        for metric, label in METRICS:
            dom = dominance(pts, metric)
            yes = [f"{p} (by {q})" for p, q in dom.items() if q]
            no = [p for p, q in dom.items() if not q]
            lines.append(f"- **{shot}, {metric}**: quieten dominates "
                         f"{', '.join(yes) if yes else 'no peer'}; does not dominate "
                         f"{', '.join(no) if no else '-'}.")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("json", type=Path)
    ap.add_argument("--png", type=Path, default=ROOT / "docs" / "img" / "frontier.png")
    ap.add_argument("--sweep-json", type=Path, help="take the sweep from this quality.py JSON")
    ap.add_argument("--update-docs", action="store_true",
                    help="replace the frontier section of docs/benchmarks.md")
    a = ap.parse_args(argv)
    report = json.loads(a.json.read_text())
    if a.sweep_json:
        sw = json.loads(a.sweep_json.read_text())
        report["sweep"], report["sweep_frames"] = sw.get("sweep", {}), sw.get("sweep_frames")
    plot(report, a.png)
    from quieten import plots
    clash = plots.overlapping_texts(figure(report))
    if clash:   # the picture must read at a glance: overlapping labels are a failure
        print(f"overlapping text in the figure: {clash}", file=sys.stderr)
        return 1
    md = summary(report)
    print(md)
    if a.update_docs:
        rel = a.png.resolve().relative_to(ROOT / "docs") if a.png.resolve().is_relative_to(ROOT / "docs") else a.png
        cmd = f"python scripts/frontier.py {a.json}" + (f" --sweep-json {a.sweep_json}" if a.sweep_json else "") + " --png docs/img/frontier.png --update-docs"
        update_docs(f"Command: `{cmd}` (after scripts/quality.py).\n\n![frontier]({rel})\n\n" + md,
                    "frontier", "Speed-accuracy frontier")
    return 0


if __name__ == "__main__":
    sys.exit(main())
