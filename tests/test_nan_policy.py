"""NaN policy end to end: a non-finite input pixel is an invalid sample, never spread to its
neighbours in space or time, and counted in the log per frame (issue 6; stages 2-3 by issue 8)."""
import logging
import re

import numpy as np
import pytest

from quieten import exr, synthetic
from quieten.frames import FramePattern
from quieten.shot.run import denoise
from quieten.settings import Settings

BAD = {(3, 6, 9): np.nan, (3, 11, 20): np.inf}  # (frame, y, x): value, channel 0 of the beauty


@pytest.fixture(scope="module")
def runs(tmp_path_factory, device):
    tmp = tmp_path_factory.mktemp("nan_policy")
    shot = synthetic.make_shot(56, 36, 5, camera="pan", spp=8, seed=4)
    paths = shot.write(tmp / "clean", "w.####.exr", reference=False, truth=False)
    shot.write(tmp / "dirty", "w.####.exr", reference=False, truth=False)
    pat = FramePattern(tmp / "dirty" / "w.####.exr")
    for (f, y, x), value in BAD.items():
        img = exr.read_exr(pat.path(f))
        rgb = img.get_pass("")
        rgb[0, y, x] = value
        img.set_pass("", rgb)
        exr.write_exr_atomic(img, pat.path(f))
    out = {}
    logs = {}
    for name in ("clean", "dirty"):
        handler = _Collect()
        logging.getLogger("quieten").addHandler(handler)
        try:
            denoise(Settings(input=str(tmp / name / "w.####.exr"),
                             output=str(tmp / f"out_{name}" / "o.####.exr"), ident="Pref",
                             motion="motion", radius=1), device=device)
        finally:
            logging.getLogger("quieten").removeHandler(handler)
        logs[name] = handler.lines
        o = FramePattern(tmp / f"out_{name}" / "o.####.exr")
        out[name] = {f: exr.read_exr(o.path(f)).get_pass("") for f in range(1, 6)}
    assert paths
    return out, logs


class _Collect(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.lines = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def test_nan_and_inf_pixels_do_not_spread(runs):
    out, _ = runs
    for f in range(1, 6):
        assert np.isfinite(out["dirty"][f]).all(), f"frame {f}: non-finite output"
    # away from the bad pixels (more than stage 4's reach at the defaults, search + patch + 1,
    # stage 2b's box and one frame's motion), the dirty shot's output is the clean shot's, bit
    # for bit
    from quieten.method import BOX
    from quieten.settings import Settings
    from quieten.stages.nlm_filter import halo
    reach = halo(Settings().search, Settings().patch) + BOX + 2
    far = np.ones(out["dirty"][2].shape[1:], bool)
    for (_, y, x) in BAD:
        far[max(y - reach, 0):y + reach + 1, max(x - reach - 1, 0):x + reach + 2] = False
    assert far.sum() > 50
    for f in (2, 3, 4):
        np.testing.assert_array_equal(out["dirty"][f][:, far], out["clean"][f][:, far])
    # near them, neighbours stay close to the clean shot's; the bad pixel itself (repaired from
    # valid samples) stays within the clean output's range around it
    for (fb, y, x) in BAD:
        box = (slice(None), slice(max(y - 2, 0), y + 3), slice(max(x - 2, 0), x + 3))
        for f in (2, 3, 4):
            d, c = out["dirty"][f][box], out["clean"][f][box]
            own = (min(y, 2), min(x, 2))
            if f == fb:
                lo, hi = c[0].min(), c[0].max()
                assert lo - 0.05 <= d[0][own] <= hi + 0.05, (f, y, x, d[0][own], lo, hi)
            ok = np.abs(d - c) <= 0.5 * np.abs(c) + 0.05
            if f == fb:
                ok[0][own] = True
            assert ok.all(), (f, y, x, d[~ok], c[~ok])


def test_nonfinite_pixels_counted_in_the_log_per_frame(runs):
    _, logs = runs
    hits = [l for l in logs["dirty"] if re.search(r"non-?finite", l, re.I)]
    assert any(re.search(r"\b3\b", l) and re.search(r"\b2\b", l) for l in hits), hits
    assert not [l for l in logs["clean"] if re.search(r"non-?finite", l, re.I) and
                not re.search(r"\b0\b", l)]
