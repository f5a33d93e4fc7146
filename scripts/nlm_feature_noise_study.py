"""Would a noise-corrected feature distance help stage 4? A float64 study on the Cycles shots.

    python scripts/nlm_feature_noise_study.py --shots fast_object dynamic_light

On what the pipeline hands stage 4 (scripts/nlm_sweep.capture), the NLM of
quieten.reference.nlm_filter at the default knobs, written out here with one change: each guide
channel's squared difference (g_q - g_p)^2 becomes max(0, (g_q - g_p)^2 - m (nv_p + min(nv_p,
nv_q))), nv = the guide's spatial noise variance (half the smaller of the 3x3 box means of the
squared horizontal and vertical neighbour differences, as stage 2b's noise_var), so that the
guides' own noise (dynamic_light's normals) stops rejecting neighbours. m = 0 is the shipped
filter (it reproduces the kernel's figures). Not built: see docs/benchmarks.md "Stage 4: NLM".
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
from quieten.reference import nlm_filter as R  # noqa: E402


def guide_noise(g: np.ndarray) -> np.ndarray:
    """(NG, H, W) spatial noise variance of each guide channel (module doc)."""
    dx = np.zeros_like(g)
    dy = np.zeros_like(g)
    dx[:, :, :-1] = (g[:, :, 1:] - g[:, :, :-1]) ** 2
    dy[:, :-1, :] = (g[:, 1:, :] - g[:, :-1, :]) ** 2
    return 0.5 * np.minimum(R._box_mean3(dx), R._box_mean3(dy))


def nlm(b, cnt, var, g, gs, nv, search=3, patch=1, k=1.0, fk=1.2, firefly=2.0, mode=1):
    """quieten.reference.nlm_filter's steps with the noise-corrected feature distance (m = mode)."""
    u, vs = R.prepare(b, cnt, var, firefly)
    C, H, W = u.shape
    ys, xs = np.arange(H), np.arange(W)
    Z = np.zeros((H, W))
    V = np.zeros((C, H, W))
    n = 2 * patch + 1
    for dy in range(-search, search + 1):
        for dx in range(-search, search + 1):
            yq, xq = np.clip(ys + dy, 0, H - 1), np.clip(xs + dx, 0, W - 1)
            inside = ((ys + dy >= 0) & (ys + dy < H))[:, None] & \
                     ((xs + dx >= 0) & (xs + dx < W))[None, :]
            at = (slice(None), yq[:, None], xq[None, :])
            if dy == 0 and dx == 0:
                w = np.ones((H, W))
            else:
                D = R.pixel_distance(u, u[at], vs, vs[at], k).mean(0)
                D = np.where(np.isfinite(D), D, np.inf)
                pd = np.pad(D, patch, mode="edge")
                P = sum(pd[ty:ty + H, tx:tx + W] for ty in range(n) for tx in range(n)) / n ** 2
                d2 = (g[at] - g) ** 2
                if mode:
                    d2 = np.maximum(d2 - mode * (nv + np.minimum(nv, nv[at])), 0.0)
                df = np.sum(d2 * (gs[:, None, None] ** 2), 0) / fk ** 2
                w = np.where(inside, np.exp(-np.maximum(np.maximum(P, 0.0), df)), 0.0)
            Z += w
            V += w[None] * u[at]
    return V / Z[None]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+", default=["fast_object", "dynamic_light"])
    a = ap.parse_args(argv)
    from quieten.device import Device
    d = Device()
    with tempfile.TemporaryDirectory() as tmp:
        for key in a.shots:
            shot = harness.shot_by_key(key, Path(tmp))
            cap = nlm_sweep.capture(shot, d, Path(tmp))
            for mode, fk in ((0, 1.2), (1, 1.2), (1, 1.0), (2, 1.2)):
                out = {t: nlm(b.astype(np.float64), st[0].astype(np.float64),
                              st[2].astype(np.float64), g.astype(np.float64),
                              gs.astype(np.float64), guide_noise(g.astype(np.float64)), fk=fk,
                              mode=mode)
                       for t, (b, st, g, gs) in cap.items()}
                sc = harness.score(shot, out, with_flip=False)
                print(f"{key} m={mode} feature_k={fk}: relmse {sc['relmse']:.5f} "
                      f"flicker {sc['flicker']:.5f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
