"""`quieten demo`: a synthetic shot denoised end to end, with the error before and after."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from quieten import exr, metrics, plots, synthetic
from quieten.errors import BadInputError
from quieten.frames import FramePattern
from quieten.report import build_report
from quieten.shot.run import denoise
from quieten.settings import Settings

log = logging.getLogger(__name__)


def run_demo(folder: str | Path = "quieten-demo", device: str | None = None,
             width: int = 160, height: int = 96, frames: int = 8) -> dict:
    folder = Path(folder).resolve()
    shot = synthetic.make_shot(width, height, frames, camera="pan", spp=8, seed=1)
    paths = shot.write(folder / "input", "demo.####.exr", layout="simple")
    out = folder / "denoised" / "demo.####.exr"
    settings = Settings(input=str(paths["noisy"]), output=str(out), ident="Pref",
                        motion="motion", motion_convention="forward", device=device,
                        confidence_aov=True, record_timing=True)  # the report shows both
    result = denoise(settings)
    ref_pat, noisy_pat, out_pat = (FramePattern(paths["reference"]), FramePattern(paths["noisy"]),
                                   FramePattern(out))
    before, after = [], []
    for f in result.written:
        ref = exr.read_exr(ref_pat.path(f)).get_pass("")[:3]
        before.append(metrics.relmse(exr.read_exr(noisy_pat.path(f)).get_pass("")[:3], ref))
        after.append(metrics.relmse(exr.read_exr(out_pat.path(f)).get_pass("")[:3], ref))
    summary = {"input": str(paths["noisy"]), "output": str(out), "reference": str(paths["reference"]),
               "frames": len(result.written), "relmse_before": float(np.mean(before)),
               "relmse_after": float(np.mean(after)), "seconds": result.seconds}
    summary["report"] = _report(paths, out, folder / "report.html")
    print(f"input:     {summary['input']} ({summary['frames']} frames, {width}x{height})")
    print(f"output:    {summary['output']}")
    print(f"reference: {summary['reference']}")
    print(f"relMSE against the clean reference: {summary['relmse_before']:.5f} noisy -> "
          f"{summary['relmse_after']:.5f} denoised "
          f"({summary['relmse_before'] / max(summary['relmse_after'], 1e-12):.1f}x lower), "
          f"{summary['seconds']:.1f} s")
    if summary["report"]:
        print(f"report:    {summary['report']}")
    return summary


def _report(paths, out, page):
    """The review page of the demo shot (quieten report), or None without matplotlib."""
    try:
        plots.pyplot()
    except BadInputError:
        log.warning("no review page: %s", plots.MISSING)
        return None
    return str(build_report(paths["noisy"], out, page, reference=paths["reference"]).path)
