"""quieten.exr.use_cpus: OpenEXR's chunk threads (the pipeline sets them to the CPUs the job may
use). The bytes a file is written with, and the pixels read, do not depend on the count."""
import os

import numpy as np
import OpenEXR

from quieten import exr, synthetic


def test_thread_count_changes_no_byte(tmp_path):
    shot = synthetic.make_shot(96, 70, 1, camera="pan", spp=8, seed=3)
    src = tmp_path / "s.0001.exr"
    shot.write(tmp_path, "s.####.exr", layout="simple", reference=False, truth=False)
    kept = OpenEXR.global_thread_count()
    try:
        outs, pixels = [], []
        for n in (0, 1, 3):
            assert exr.use_cpus(n) == n == OpenEXR.global_thread_count()
            img = exr.read_exr(src)
            pixels.append(img.get_pass(""))
            out = tmp_path / f"o{n}.exr"
            exr.write_exr_atomic(img, out)
            outs.append(out.read_bytes())
        assert outs[0] == outs[1] == outs[2]
        assert all(np.array_equal(p.view(np.uint32), pixels[0].view(np.uint32)) for p in pixels)
        # the default: the CPUs this process may run on
        assert exr.use_cpus() == len(os.sched_getaffinity(0)) == OpenEXR.global_thread_count()
    finally:
        OpenEXR.set_global_thread_count(kept)


def test_environment_sets_the_default_count_and_refuses_a_non_count(monkeypatch):
    import pytest
    from quieten.errors import BadInputError
    kept = OpenEXR.global_thread_count()
    try:
        monkeypatch.setenv(exr.ENV_EXR_THREADS, "0")   # every chunk in the calling thread
        assert exr.use_cpus() == 0 == OpenEXR.global_thread_count()
        assert exr.use_cpus(2) == 2                    # an explicit count wins
        monkeypatch.setenv(exr.ENV_EXR_THREADS, "two")
        with pytest.raises(BadInputError, match="QUIETEN_EXR_THREADS"):
            exr.use_cpus()
    finally:
        OpenEXR.set_global_thread_count(kept)
