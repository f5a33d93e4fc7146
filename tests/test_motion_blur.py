"""A Cycles render with motion blur on: Blender writes the Vector pass as zeros (verified on a
render of scripts/hard_shots.py's motion_blur shot: all four channels 0 at every pixel), so its
motion is not recorded. quieten refuses such a frame (exit 2, the file and what to do named)
rather than denoising it as if it had been traced; --zero-motion trust (nothing moves),
--radius 0 (each frame from itself) and --zero-motion camera (motion estimated from the cameras
fitted to the Position pass: tests/test_camera_motion.py) are the explicit ways on
(docs/robustness.md)."""
import subprocess
import sys

import numpy as np
import pytest

from quieten import exr, synthetic
from quieten.frames import FramePattern


@pytest.fixture(scope="module")
def blurred(tmp_path_factory):
    d = tmp_path_factory.mktemp("blur")
    shot = synthetic.make_shot(24, 16, 3, camera="pan", spp=8, seed=7)
    pattern = shot.write(d, "s.####.exr", layout="cycles", reference=False, truth=False,
                         guides=True)["noisy"]
    for f in FramePattern(pattern).existing_frames():
        path = FramePattern(pattern).path(f)
        img = exr.read_exr(path)
        img.set_pass("ViewLayer.Vector", np.zeros_like(img.get_pass("ViewLayer.Vector")))
        exr.write_exr_atomic(img, path)
    return pattern


def _denoise(pattern, out, *extra):
    return subprocess.run([sys.executable, "-m", "quieten", "denoise", str(pattern), "-o",
                           str(out), *extra], capture_output=True, text=True, timeout=300)


def test_all_zero_cycles_vectors_are_refused(blurred, tmp_path):
    r = _denoise(blurred, tmp_path / "o.####.exr")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "is exactly zero at every pixel" in r.stderr and "motion blur" in r.stderr
    assert "--zero-motion trust" in r.stderr and "--radius 0" in r.stderr
    assert "--zero-motion camera" in r.stderr
    assert "Traceback" not in r.stderr and not list(tmp_path.glob("o.*.exr"))


@pytest.mark.parametrize("way", [["--zero-motion", "trust"], ["--radius", "0"],
                                 ["--zero-motion", "camera"]])
def test_an_explicit_choice_denoises_it(blurred, tmp_path, way):
    r = _denoise(blurred, tmp_path / "o.####.exr", *way)
    assert r.returncode == 0, r.stderr[-2000:]
    assert len(list(tmp_path.glob("o.*.exr"))) == 3
