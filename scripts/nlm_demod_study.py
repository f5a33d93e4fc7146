"""Would a per-pixel choice between filtering the colour and filtering it demodulated by albedo
help stage 4? A float64 study on the Cycles shots (quieten.reference.nlm_filter at the default
knobs, on what the pipeline hands stage 4: scripts/nlm_sweep.capture).

    python scripts/nlm_demod_study.py --shots fast_object dynamic_light

Per frame: F_c = the filter on the blend u; F_d = a * the filter on u / a with variance
var / a^2 (a = the frame's albedo guide, at least 0.02, per channel). SURE of each, per pixel
summed over the channels: (F - u)^2 - v + 2 v / Z (v the smoothed variance of the blend, Z the
sum of the tap weights: dF_p / du_p = w_pp / Z with the weights' own dependence on u left out),
box-averaged over radius 1 or 2; the pixel takes the version of smaller SURE. "oracle" takes the
one closer to the reference (not available in practice: the most the choice could give).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402
import nlm_sweep  # noqa: E402


def _box(a, r):
    from numpy.lib.stride_tricks import sliding_window_view
    p = np.pad(a, [(0, 0)] * (a.ndim - 2) + [(r, r), (r, r)], mode="edge")
    return sliding_window_view(p, (2 * r + 1, 2 * r + 1), axis=(-2, -1)).mean(axis=(-2, -1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+", default=["fast_object", "dynamic_light"])
    a = ap.parse_args(argv)
    from quieten.device import Device
    from quieten.reference.nlm_filter import _box_mean3, blend_variance, nlm_filter
    device = Device()
    with tempfile.TemporaryDirectory() as tmp:
        for key in a.shots:
            shot = harness.shot_by_key(key, Path(tmp))
            cap = nlm_sweep.capture(shot, device, Path(tmp))
            res = {k: {} for k in ("colour", "demodulated", "sure_box1", "sure_box2", "oracle")}
            for t, (b, st, g, gs) in cap.items():
                b = b.astype(np.float64)
                cnt, var = st[0].astype(np.float64), st[2].astype(np.float64)
                alb = np.maximum(g[:3].astype(np.float64), 0.02)
                Fc, wc = nlm_filter(b, cnt, var, guides=g, guide_scale=gs, return_weights=True)
                Fd, wd = nlm_filter(b / alb, cnt, var / (alb * alb), guides=g, guide_scale=gs,
                                    return_weights=True)
                Fd = Fd * alb
                v = _box_mean3(blend_variance(cnt, var))
                Sc = ((Fc - b) ** 2 - v + 2 * v / wc.sum(0)).sum(0)
                Sd = ((Fd - b) ** 2 - v + 2 * v / wd.sum(0)).sum(0)
                res["colour"][t], res["demodulated"][t] = Fc, Fd
                for r in (1, 2):
                    pick = _box(Sd[None], r)[0] < _box(Sc[None], r)[0]
                    res[f"sure_box{r}"][t] = np.where(pick[None], Fd, Fc)
                ref = shot.reference(t)
                closer = ((Fd - ref) ** 2).sum(0) < ((Fc - ref) ** 2).sum(0)
                res["oracle"][t] = np.where(closer[None], Fd, Fc)
            for k, imgs in res.items():
                sc = harness.score(shot, imgs, with_flip=False)
                print(f"{key} {k}: relmse {sc['relmse']:.5f} flicker {sc['flicker']:.5f}",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
