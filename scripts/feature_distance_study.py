"""Study (float64, numpy): stage 4's feature distance in other forms, on the Cycles shots.

    python scripts/feature_distance_study.py fast_object,dynamic_light \
        '[{"guide":"centre","kind":"rel","search":3,"fk":0.85,"tau":0.5,"var":"none"}]'

Stages 1-3 run once per shot (scripts/nlm_sweep.capture); the albedo and normal layers are also
gathered along the same paths (harness.Gathered with them as passes), giving each guide's
temporal mean and sample variance per pixel. Each grid point then filters with a float64 NLM
(the colour part is quieten.reference.nlm_filter's) whose feature distance is one of:
  kind "window":    sum_c (scale_c d_c)^2 / fk^2 (the window's bandwidth alone: the shipped
                    filter before issue 15's second session)
  kind "rousselle": per feature, mean_c (d_c^2 - (v_p + min(v_p, v_q))) / (fk^2 max(tau, v_p,
                    grad_p^2)) (Rousselle, Manzi, Zwicker 2013), max over the features
  kind "rousselle_nograd": the same without the gradient
  kind "rel":       mean_c d_c^2 / (fk^2 max(tau / scale_c^2, grad_p^2)), max over features
                    ("sumfeat": 1 sums them): the floor relative to the window's bandwidth;
                    with var "none" this is what kernels/nlm_filter.cl ships
with guide = "centre" (the centre frame's) or "tmean" (the temporal mean), var = "temporal"
(its gathered samples' variance), "spatial" (half the smaller of the 3x3-box mean squared
horizontal / vertical differences) or "none" (0). Prints relMSE / flicker per point (two-group,
frames 3-12) and writes build/feature_distance_<first shot>.json.
"""
import sys, tempfile, json
from pathlib import Path
import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness, nlm_sweep  # noqa: E402
from quieten.device import Device
from quieten.reference import nlm_filter as R

A, N, C = "ViewLayer.Denoising Albedo", "ViewLayer.Denoising Normal", "ViewLayer.Combined"
dev = Device()

def nlm(b, st, feats, search, fk, tau, kind, pt, patch=1, k=1.0, firefly=2.0):
    u, vs = R.prepare(b, st[0], st[2], firefly)
    Cc, H, W = u.shape
    ys, xs = np.arange(H), np.arange(W)
    Z = np.zeros((H, W)); V = np.zeros((Cc, H, W))
    for dy in range(-search, search + 1):
        for dx in range(-search, search + 1):
            yq, xq = np.clip(ys + dy, 0, H - 1), np.clip(xs + dx, 0, W - 1)
            inside = ((ys + dy >= 0) & (ys + dy < H))[:, None] & ((xs + dx >= 0) & (xs + dx < W))[None, :]
            Q = (yq[:, None], xq[None, :])
            if dy == 0 and dx == 0:
                w = np.ones((H, W))
            else:
                D = R.pixel_distance(u, u[:, Q[0], Q[1]], vs, vs[:, Q[0], Q[1]], k).mean(0)
                D = np.where(np.isfinite(D), D, np.inf)
                pd = np.pad(D, patch, mode="edge")
                P = sum(pd[ty:ty + H, tx:tx + W] for ty in range(2*patch+1) for tx in range(2*patch+1)) / (2*patch+1)**2
                e = np.maximum(P, 0)
                dsum = 0
                for (g, v, grad, scale) in feats:
                    gq, vq = g[:, Q[0], Q[1]], v[:, Q[0], Q[1]]
                    d2 = (gq - g) ** 2
                    if kind == "rousselle":
                        num = d2 - (v + np.minimum(v, vq))
                        den = fk * fk * np.maximum(np.maximum(tau, v), grad)
                        df = (num / den).mean(0)
                    elif kind == "rel":
                        den = fk * fk * np.maximum(tau / scale[:, None, None] ** 2, grad)
                        df = (d2 / den).mean(0)
                    elif kind == "relsum":
                        den = fk * fk * np.maximum(tau / scale[:, None, None] ** 2, grad)
                        df = (d2 / den).sum(0)
                    elif kind == "rousselle_nograd":
                        num = d2 - (v + np.minimum(v, vq))
                        den = fk * fk * np.maximum(tau, v)
                        df = (num / den).mean(0)
                    else:  # window bandwidth (today)
                        df = (d2 * scale[:, None, None] ** 2).sum(0) / fk ** 2
                    df = np.where(np.isfinite(df), df, 0)
                    e = np.maximum(e, df) if not pt.get("sumfeat") else e
                    dsum = dsum + df if pt.get("sumfeat") else 0
                if pt.get("sumfeat"):
                    e = np.maximum(e, dsum)
                w = np.where(inside, np.exp(-e), 0.0)
            Z += w; V += w[None] * u[:, Q[0], Q[1]]
    out = V / Z[None]
    return np.where(np.isfinite(u), out, u)

def grad2(g):
    gx = np.zeros_like(g); gy = np.zeros_like(g)
    gx[:, :, 1:-1] = (g[:, :, 2:] - g[:, :, :-2]) / 2
    gy[:, 1:-1] = (g[:, 2:] - g[:, :-2]) / 2
    return gx ** 2 + gy ** 2

res = {}
names = sys.argv[1].split(",")
grid = json.loads(sys.argv[2])
for name in names:
    shot = harness.cycles_shot(name)
    with tempfile.TemporaryDirectory() as tmp:
        cap = nlm_sweep.capture(shot, dev, Path(tmp))
    G = harness.Gathered(shot, dev, passes=[C, A, N])
    stats = {}
    for f in shot.frames:
        G.window(f)
        per = []
        for nm in (A, N):
            smp, mask = G.win.samples(nm)
            m = mask[:, None].astype(np.float64)
            n = m.sum(0)
            mean = np.where(m > 0, smp, 0).sum(0) / np.maximum(n, 1)
            var = np.where(m > 0, (smp - mean) ** 2, 0).sum(0) / np.maximum(n - 1, 1)
            per.append((smp[smp.shape[0] // 2].astype(np.float64), mean, var, n))
        stats[f] = per
    for pt in grid:
        imgs = {}
        for t, (b, st, g, gs, _gf) in cap.items():
            feats = []
            for i, (cen, mean, var, n) in enumerate(stats[t]):
                sc = gs[3 * i:3 * i + 3].astype(np.float64)
                if pt["guide"] == "centre":
                    gg, vv = cen, var
                else:
                    gg, vv = mean, var / np.maximum(n, 1)
                src = pt.get("var", "temporal")
                if src == "none":
                    vv = np.zeros_like(gg)
                elif src == "spatial":
                    dh = np.zeros_like(gg); dv = np.zeros_like(gg)
                    dh[:, :, :-1] = (gg[:, :, 1:] - gg[:, :, :-1]) ** 2
                    dv[:, :-1] = (gg[:, 1:] - gg[:, :-1]) ** 2
                    vv = 0.5 * np.minimum(R._box_mean3(dh), R._box_mean3(dv))
                vv = R._box_mean3(vv) if pt.get("smooth") else vv
                feats.append((gg, vv, grad2(gg) if pt["kind"] in ("rousselle", "rel", "relsum") else 0, sc))
            imgs[t] = nlm(b.astype(np.float64), st.astype(np.float64), feats, pt["search"], pt["fk"], pt["tau"], pt["kind"], pt, patch=pt.get("patch", 1))
        s = harness.score(shot, imgs, with_flip=False)
        print(name, pt, f"{s['relmse']:.5f} {s['flicker']:.5f}", flush=True)
        res.setdefault(name, []).append((pt, s["relmse"], s["flicker"]))
out = Path("build") / f"feature_distance_{names[0]}.json"
out.parent.mkdir(exist_ok=True)
out.write_text(json.dumps(res, indent=1))
