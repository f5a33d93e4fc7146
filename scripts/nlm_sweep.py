"""Stage 4 (NLM) parameter sweep: stages 1-3 once per shot, then stage 4 at every grid point.

    python scripts/nlm_sweep.py --shots fast_object dynamic_light goddard0 goddard1 goddard2 \\
        --grid "search=2;patch=1;nlm_k=0.3,0.45,0.6" --json build/nlm_sweep.json

The pipeline (quieten.shot.run.denoise with the shot's settings, --spatial nlm) runs once per
shot; what it hands stage 4 for each scored frame (stage 3's blend and stats, the centre frame's
guides and their bandwidths) is captured, and stage 4 (quieten.stages.nlm_filter.NLMFilter, the
same kernel) is rerun on it for each grid point: the pixels are those the pipeline would write
with those knobs (no --demodulate, no --finish). Scores: scripts/harness.score (two-group relMSE
and flicker on the Cycles shots, PSNR on the Goddard ones). --oidn-after also scores each point
followed by OIDN (quieten.finish's guides: albedo, normal), --peers adds OIDN alone, stage 3
alone (the blend) and, on the Goddard shots, scikit-image's denoise_nl_means on the plain
5-sample mean at its best h of a small grid (scored against the ground truth: its best case).
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402

KNOBS = ("search", "patch", "nlm_k", "feature_k", "feature_floor", "firefly", "guides")


def parse_grid(text: str) -> list[dict]:
    """'search=1,2;nlm_k=0.3,0.45' -> every combination as a dict."""
    axes = []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        k, v = part.split("=")
        if k not in KNOBS:
            raise SystemExit(f"unknown knob {k!r} (one of {', '.join(KNOBS)})")
        conv = int if k in ("search", "patch") else (lambda s: s) if k == "guides" else float
        axes.append([(k, conv(x)) for x in v.split(",")])
    return [dict(c) for c in itertools.product(*axes)] if axes else [{}]


def capture(shot, device, workdir: Path, overrides: dict | None = None):
    """Run the pipeline once; per scored frame what stage 4 received, and stage 3's blend."""
    from quieten.shot.run import denoise
    import pyopencl as cl

    from quieten.stages import nlm_filter
    got = []
    orig = nlm_filter.NLMFilter.enqueue

    def spy(self, stats, blend, out, shape, guides=None, guide_scale=None, guide_slot=0,
            guide_features=None, wait_for=None, aov_map=()):
        C, H, W = shape
        d = self.device
        st = d.read(stats, (5, C, H, W))
        b = d.read(blend, (C, H, W))
        g = None
        if guides is not None and guide_scale is not None:
            NG = int(np.size(guide_scale))
            g = np.empty((NG, H, W), np.float32)
            cl.enqueue_copy(d.queue, g, guides, src_offset=guide_slot * NG * H * W * 4)
        got.append((b, st, g, None if g is None else np.array(guide_scale, np.float32),
                    guide_features))
        return orig(self, stats, blend, out, shape, guides, guide_scale, guide_slot,
                    guide_features, wait_for, aov_map)

    s = harness.shot_settings(shot, str(workdir / "cap.####.exr"), spatial_filter="nlm",
                              **(overrides or {}))
    nlm_filter.NLMFilter.enqueue = spy
    try:
        denoise(s, device=device)
    finally:
        nlm_filter.NLMFilter.enqueue = orig
    if len(got) != len(shot.frames):
        raise SystemExit(f"{shot.name}: captured {len(got)} frames, expected {len(shot.frames)}")
    return dict(zip(shot.frames, got))


def run_point(device, cap: dict, point: dict, oidn_after: bool, shot) -> tuple[dict, dict | None]:
    from quieten.stages.nlm_filter import NLMFilter
    p = dict(point)
    use_guides = p.pop("guides", "on") != "off"
    if "nlm_k" in p:
        p["k"] = p.pop("nlm_k")
    f = NLMFilter(device, **p)
    out, fin = {}, {}
    for t, (b, st, g, gs, gf) in cap.items():
        y = f.run(b, st, guides=g if use_guides else None, guide_scale=gs if use_guides else None,
                  guide_features=gf if use_guides else None)
        out[t] = y.astype(np.float64)
        if oidn_after and g is not None:
            fin[t] = _finish(y, g)
    return out, (fin if fin else None)


def _finish(y, g):
    """--finish oidn as the pipeline applies it (quieten.finish; guides: albedo, then normal)."""
    from quieten.finish import finish
    return finish("oidn", y, g[:3], g[3:6]).astype(np.float64)


def skimage_peer(shot) -> tuple[dict, dict]:
    """denoise_nl_means (fast mode) on the plain 5-sample mean of each scored frame, at the
    best (by PSNR against the ground truth) of a grid of h, patch size and search distance."""
    from skimage.restoration import denoise_nl_means
    d = Path(shot.input).parent
    means = {t: harness.goddard_samples(d, t + 3)[t - 2:t + 3].mean(0) for t in shot.frames}
    best = None
    for h in (0.005, 0.01, 0.02, 0.04, 0.06, 0.08):
        for ps, pd in ((3, 5), (5, 6), (7, 8), (7, 11)):
            imgs = {t: np.moveaxis(denoise_nl_means(np.moveaxis(m, 0, -1), h=h, patch_size=ps,
                                                    patch_distance=pd, fast_mode=True,
                                                    channel_axis=-1), -1, 0)
                    for t, m in means.items()}
            sc = harness.score(shot, imgs, with_flip=False)
            if best is None or sc["psnr"] > best[0]["psnr"]:
                best = (sc, {"h": h, "patch_size": ps, "patch_distance": pd})
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+", default=["fast_object", "dynamic_light"])
    ap.add_argument("--grid", default="")
    ap.add_argument("--json")
    ap.add_argument("--oidn-after", action="store_true")
    ap.add_argument("--peers", action="store_true")
    ap.add_argument("--radius", type=int, help="stages 1-3 with this temporal radius")
    a = ap.parse_args(argv)
    from quieten.device import Device
    device = Device()
    grid = parse_grid(a.grid)
    report = {"device": harness.device_label(device), "grid": a.grid, "radius": a.radius,
              "shots": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for key in a.shots:
            shot = harness.shot_by_key(key, Path(tmp))
            t0 = time.perf_counter()
            cap = capture(shot, device, Path(tmp),
                          None if a.radius is None else {"radius": a.radius})
            rows = []
            if a.peers:
                blend = {t: v[0].astype(np.float64) for t, v in cap.items()}
                rows.append({"method": "stage3", **harness.score(shot, blend, with_flip=False)})
                if shot.kind == "cycles":
                    from quieten import oidn
                    if oidn.available():   # --no-spatial --finish oidn
                        rows.append({"method": "stage3+oidn", **harness.score(
                            shot, {t: _finish(v[0], v[2]) for t, v in cap.items()},
                            with_flip=False)})
                        rows.append({"method": "oidn", **harness.score(
                                shot, harness_oidn(shot), with_flip=False)})
                if shot.kind == "goddard":
                    sc, prm = skimage_peer(shot)
                    rows.append({"method": "skimage_nlm_best", "params": prm, **sc})
            for point in grid:
                out, fin = run_point(device, cap, point, a.oidn_after, shot)
                row = {"method": "nlm", "params": point, **harness.score(shot, out, with_flip=False)}
                if fin:
                    row["then_oidn"] = harness.score(shot, fin, with_flip=False)
                rows.append(row)
                print(key, point, f"relmse {row['relmse']:.5f} psnr {row['psnr']:.2f} "
                      f"flicker {row['flicker'] if row['flicker'] is None else round(row['flicker'], 5)}"
                      + (f" | +oidn relmse {row['then_oidn']['relmse']:.5f} flicker "
                         f"{row['then_oidn']['flicker']:.5f}" if fin else ""), flush=True)
            for r in rows:
                if r["method"] != "nlm":
                    print(key, r["method"], r.get("params", ""), f"relmse {r['relmse']:.5f} "
                          f"psnr {r['psnr']:.2f} flicker {r['flicker']}", flush=True)
            report["shots"][key] = {"rows": rows, "seconds": time.perf_counter() - t0}
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


def harness_oidn(shot):
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import quality
    with tempfile.TemporaryDirectory() as d:
        return quality.run_oidn(shot, Path(d))[0]


if __name__ == "__main__":
    raise SystemExit(main())
