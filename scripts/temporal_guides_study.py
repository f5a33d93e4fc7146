"""Study: stage 4's guides from their temporal means instead of the centre frame's.

    python scripts/temporal_guides_study.py fast_object dynamic_light

The albedo and normal layers are gathered along the same paths as the colour (harness.Gathered
with them as passes) and averaged over the samples the colour's acceptance kept ("beautymask")
or their own ("ownmask"); the NLM kernel (the shipped one, at its knobs but feature_k) then
filters each captured frame with those guides in place of the centre frame's, same
bandwidths. Two-group relMSE / flicker, frames 3-12; writes build/temporal_guides.json.
"""
import sys, tempfile, json
from pathlib import Path
import numpy as np
sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness, nlm_sweep  # noqa: E402
from quieten.device import Device
from quieten.stages.nlm_filter import NLMFilter

A, N, C = "ViewLayer.Denoising Albedo", "ViewLayer.Denoising Normal", "ViewLayer.Combined"
dev = Device()
res = {}
for name in sys.argv[1:]:
    shot = harness.cycles_shot(name)
    with tempfile.TemporaryDirectory() as tmp:
        cap = nlm_sweep.capture(shot, dev, Path(tmp))
    G = harness.Gathered(shot, dev, passes=[C, A, N])
    tg = {}
    for f in shot.frames:
        G.window(f)
        sc, vc = G.win.samples(C)
        sa, va = G.win.samples(A)
        sn, vn = G.win.samples(N)
        out = []
        for smp, mask in ((sa, vc), (sn, vc), (sa, va), (sn, vn)):
            m = mask[:, None].astype(np.float64)
            x = np.where(m > 0, smp, 0.0)
            n = m.sum(0)
            mean = x.sum(0) / np.maximum(n, 1)
            var = (np.where(m > 0, (smp - mean) ** 2, 0).sum(0)) / np.maximum(n, 1)
            out.append((mean, var, n))
        tg[f] = out
    b0, st0, g0, gs0, _ = cap[shot.frames[0]]
    print(name, "NG", g0.shape, "scale", gs0, flush=True)
    rows = {}
    for label, sel in (("centre", None), ("tmean_beautymask", (0, 1)), ("tmean_ownmask", (2, 3))):
        for fk in (0.7, 0.85, 1.0):
            f_ = NLMFilter(dev, feature_k=fk)
            imgs = {}
            for t, (b, st, g, gs, gf) in cap.items():
                if sel is None:
                    gg = g
                else:
                    gg = g.copy()
                    gg[0:3] = tg[t][sel[0]][0]
                    gg[3:6] = tg[t][sel[1]][0]
                    gg = gg.astype(np.float32)
                imgs[t] = f_.run(b, st, guides=gg, guide_scale=gs, guide_features=gf).astype(np.float64)
            s = harness.score(shot, imgs, with_flip=False)
            rows[f"{label} fk={fk}"] = (s["relmse"], s["flicker"])
            print(name, label, fk, f"{s['relmse']:.5f} {s['flicker']:.5f}", flush=True)
    res[name] = rows
Path("build").mkdir(exist_ok=True)
Path("build/temporal_guides.json").write_text(json.dumps(res, indent=1))
