"""The temporal stages' own error on a Cycles shot: the reference gathered along the same paths
with the same acceptance, averaged as stage 3 would.

    python scripts/ghost_error.py --shots fast_object dynamic_light

For each scored frame the pipeline's stages 1, 2 and 2b run on the noisy input (the
pipeline's plan, ring and StageSet through scripts/harness.Gathered); a second ring holds the
reference frames (the mean of every reference part) in place of the noisy colour, with the
same motion and identifiers, so stage 2 gathers the reference along the same traced paths and
validity. The reference samples are then averaged with the noisy run's acceptance (weight >=
ACCEPT, counted as stage 3 counts): what is left of the clean image's error is the error of
which samples were taken (ghosts of samples that should have been rejected, and disocclusion
holes filled from the wrong surface), not noise. Scored in the two-group way: each
group gathered on its own ring, e^2 ~ (x_A - B)(x_B - A) + (m_c / n)(A - B)^2 per pixel and
channel over (r^2 + 0.01), r = (A + B) / 2 (the second term removes the centre sample's share of
the groups' own noise, m_c / n = the centre's weight in the mean), so the reference's own noise
neither inflates nor cancels it. Also reported: the plain mean of all valid gathered samples
(no acceptance), and the fraction of valid samples accepted.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import harness  # noqa: E402


def reference_frames(shot_name: str, frames) -> tuple[dict, dict]:
    """Group A's and group B's reference (the halves of the parts, as harness.cycles_shot)."""
    d = harness.DATA / "cycles" / shot_name
    parts = json.loads((d / "baselines.json").read_text())["reference_parts"]
    half = len(parts) // 2

    def mean(ps, t):
        return np.mean([harness.read_rgb(d / "reference" / p / f"{shot_name}.{t:04d}.exr",
                                         "ViewLayer.Combined") for p in ps], 0)
    return ({t: mean(parts[:half], t) for t in frames},
            {t: mean(parts[half:], t) for t in frames})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shots", nargs="+", default=["fast_object", "dynamic_light"])
    ap.add_argument("--json")
    a = ap.parse_args(argv)
    from quieten.device import Device
    from quieten.reference.temporal_blend import ACCEPT
    device = Device()
    report = {}
    for name in a.shots:
        shot = harness.cycles_shot(name)
        noisy = harness.Gathered(shot, device)
        r = noisy.plan.radius
        refs_a, refs_b = reference_frames(name, range(shot.frames[0] - r,
                                                      shot.frames[-1] + r + 1))
        rings = []
        for refs in (refs_a, refs_b):
            g = harness.Gathered(shot, device)

            def load_ref(plan, s, pattern, f, load=g.load_frame, refs=refs):
                fi = load(plan, s, pattern, f)
                for k, v in fi.passes.items():
                    v = v.copy()
                    v[:3] = refs[f].astype(np.float32)
                    fi.passes[k] = v
                return fi
            g.load_frame = load_ref
            rings.append(g)
        p = noisy.plan.passes[0]
        H, W = noisy.plan.height, noisy.plan.width
        est = {"accepted_mean": [], "valid_mean": []}
        frac = []
        for t in shot.frames:
            noisy.window(t)
            wk = noisy.stages.work[p.name]
            w = noisy.device.read(wk.weights, (wk.S, H, W), np.float32)
            gathered = [g.window(t)[:2] for g in rings]
            x = [xs[:, :3].astype(np.float64) for xs, _ in gathered]
            ok = (gathered[0][1] > 0) & np.all(np.isfinite(x[0]) & np.isfinite(x[1]), axis=1)
            acc = (w >= ACCEPT) & ok
            frac.append(acc.sum() / max(ok.sum(), 1))
            c = (wk.S - 1) // 2
            A, B = refs_a[t], refs_b[t]
            rr = 0.5 * (A + B)
            for key, m in (("accepted_mean", acc), ("valid_mean", ok)):
                n = m.sum(0).astype(np.float64)
                xa, xb = (np.where(n[None] > 0, np.where(m[:, None], xi, 0).sum(0)
                                   / np.maximum(n, 1)[None], xi[c]) for xi in x)
                mc = np.where(n > 0, m[c] / np.maximum(n, 1), 1.0)[None]
                e2 = (xa - B) * (xb - A) + mc * (A - B) ** 2
                est[key].append(float(np.mean(e2 / (rr * rr + 0.01))))
        rep = {k: float(np.mean(v)) for k, v in est.items()}
        rep["accepted_fraction"] = float(np.mean(frac))
        report[name] = rep
        print(name, " ".join(f"{k} {v:.5f}" for k, v in rep.items()), flush=True)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 0


def device_read(g, buf, shape, dtype):
    return g.device.read(buf, shape, dtype)


if __name__ == "__main__":
    raise SystemExit(main())
