#!/usr/bin/env python3
"""Match quieten's stage 4 against the author's C++ outputs on the Goddard Cornell-box data.

For each sequence and n in (5, 10): decode cornell.0000.. to 8-bit and back to linear in float64
(the C++ works on the 8-bit PPMs), run stages 3 and 4 in reference mode (plain mean, K=7,
alpha=0.005, beta=5, aggressive) in the float64 reference and in the kernel, encode
round(255 x^(1/2.2)) and print the max / mean difference to reference_cpp_n{n}.ppm in 8-bit
levels, plus PSNR against ground_truth. --normal adds normal mode (explicit mask, mu=blend);
--blend-study measures the stage 3 width rules against ground truth.

    python scripts/goddard_match.py [--data DIR] [--seqs 0 1 2] [--n 5 10] [--crop N]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from harness import DATA, encode8, goddard_samples, read_ppm, read_rgb  # scripts/ is on sys.path


def psnr8(a8: np.ndarray, b8: np.ndarray) -> float:
    mse = np.mean((a8.astype(np.float64) - b8.astype(np.float64)) ** 2)
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


REF_SETTINGS = dict(K=7, alpha=0.005, beta=5.0, blur_mode="aggressive", mu="mean",
                    rules="goddard")


def run_reference(samples: np.ndarray, **settings) -> np.ndarray:
    from quieten.reference.spatial_filter import spatial_filter
    from quieten.reference.temporal_blend import temporal_blend
    s = dict(REF_SETTINGS, **settings)
    valid = np.ones((samples.shape[0],) + samples.shape[2:], np.uint8)
    blend, stats = temporal_blend(samples, valid, rules=s["rules"])
    return spatial_filter(samples, valid, stats, blend, **s)


def run_kernel(device, samples: np.ndarray, **settings) -> np.ndarray:
    from quieten.stages.spatial_filter import SpatialFilter
    from quieten.stages.temporal_blend import TemporalBlend
    s = dict(REF_SETTINGS, **settings)
    valid = np.ones((samples.shape[0],) + samples.shape[2:], np.uint8)
    x = samples.astype(np.float32)
    blend, stats = TemporalBlend(device, rules=s.pop("rules")).run(x, valid)
    rules = REF_SETTINGS["rules"] if "rules" not in settings else settings["rules"]
    return SpatialFilter(device, rules=rules, **s).run(x, valid, stats, blend)


def blend_study(seqs, data: Path, n: int = 5, mistrack: float = 0.0):
    """PSNR (8-bit, vs ground truth) of stage 3's blend for each width rule and scale.

    ``mistrack`` > 0 imitates stage 2 failures: in that fraction of pixels one sample (the last
    slot) comes from 24 px to the right (another surface), as a missed identifier rejection.
    """
    from quieten.reference.temporal_blend import temporal_blend
    print(f"stage 3 blend, n={n}, mistracked fraction {mistrack}: PSNR dB vs ground truth")
    rules = [("mean", None, None)] + [(w, w, sc) for w in ("mad", "mad_std", "std")
                                      for sc in (0.5, 1.0, 1.5, 2.0, 3.0)]
    for seq in seqs:
        d = data / f"seq{seq}"
        x = goddard_samples(d, n)
        if mistrack > 0:
            pick = np.random.default_rng(seq).random(x.shape[2:]) < mistrack
            x[-1] = np.where(pick[None], np.roll(x[-1], -24, axis=-1), x[-1])
        gt8 = encode8(read_rgb(d / "ground_truth.exr"))
        valid = np.ones((n,) + x.shape[2:], np.uint8)
        row = []
        for label, w, sc in rules:
            if w is None:
                b = x.mean(axis=0)
            else:
                b, _ = temporal_blend(x, valid, width=w, width_scale=sc)
            row.append(f"{label}{'' if sc is None else f'*{sc}'}={psnr8(encode8(b), gt8):.2f}")
        print(f"seq{seq}: " + "  ".join(row))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=DATA / "goddard")
    ap.add_argument("--seqs", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--n", type=int, nargs="+", default=[5, 10])
    ap.add_argument("--crop", type=int, default=0, help="only the top-left NxN (0 = full frame)")
    ap.add_argument("--no-reference", action="store_true", help="skip the slow float64 reference")
    ap.add_argument("--no-kernel", action="store_true")
    ap.add_argument("--normal", action="store_true", help="also PSNR of normal mode (mu=blend)")
    ap.add_argument("--blend-study", action="store_true")
    ap.add_argument("--json", type=Path, default=None,
                    help="write each (seq, n) row's level differences here")
    a = ap.parse_args(argv)
    if not a.data.is_dir():
        print(f"no Goddard data at {a.data}", file=sys.stderr)
        return 2
    if a.blend_study:
        blend_study(a.seqs, a.data)
        blend_study(a.seqs, a.data, mistrack=0.1)
        return 0
    device = None
    if not a.no_kernel:
        from quieten.device import Device
        device = Device()
        print(f"device: {device.info.describe()}")
    c = a.crop or None
    rows = []
    for seq in a.seqs:
        d = a.data / f"seq{seq}"
        gt8 = encode8(read_rgb(d / "ground_truth.exr"))[:, :c, :c]
        for n in a.n:
            x = goddard_samples(d, n)[:, :, :c, :c]
            cpp8 = read_ppm(d / f"reference_cpp_n{n}.ppm")[:, :c, :c]
            # A crop has its own clamped edge; compare only pixels at least R=3 inside it.
            inner = (slice(None), slice(0, (c - 3) if c else None), slice(0, (c - 3) if c else None))
            line = [f"seq{seq} n={n:2d}: C++ PSNR {psnr8(cpp8, gt8):.2f}"]
            row = {"seq": seq, "n": n, "elements": int(cpp8[inner].size)}
            rows.append(row)
            if not a.no_reference:
                t0 = time.perf_counter()
                r8 = encode8(run_reference(x))
                diff = np.abs(r8 - cpp8)[inner]
                row["reference_max"], row["reference_differ"] = int(diff.max()), int(np.count_nonzero(diff))
                line.append(f"float64 ref: max {diff.max()} mean {diff.mean():.5f} levels, "
                            f"PSNR {psnr8(r8, gt8):.2f} ({time.perf_counter() - t0:.1f}s)")
            if device is not None:
                t0 = time.perf_counter()
                k8 = encode8(run_kernel(device, x))
                diff = np.abs(k8 - cpp8)[inner]
                row["kernel_max"], row["kernel_differ"] = int(diff.max()), int(np.count_nonzero(diff))
                line.append(f"kernel: max {diff.max()} mean {diff.mean():.5f} levels "
                            f"({np.count_nonzero(diff)} px-ch differ), PSNR {psnr8(k8, gt8):.2f} "
                            f"({time.perf_counter() - t0:.1f}s)")
                if a.normal:
                    for mu in ("mean", "blend"):
                        nm8 = encode8(run_kernel(device, x, rules="normal", mu=mu))
                        line.append(f"normal mu={mu}: PSNR {psnr8(nm8, gt8):.2f}")
            print("; ".join(line), flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
