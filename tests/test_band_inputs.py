"""A band's inputs made from the decoded image (quieten.shot.inputs.band_inputs, what banded
runs upload since the window's whole-frame planes are no longer held: issue 28) equal the rows
of the whole frame's planes, byte for byte: the non-finite fill, the vectors' statistics and the
id and guide statistics stay whole-frame, a canvas larger than the data window pads with NaN,
and storing the denoised pass into the image does not change a later band's inputs."""
import copy
import dataclasses

import numpy as np
import pytest

from quieten import exr, synthetic
from quieten.settings import Settings
from quieten.shot.inputs import band_inputs, load_frame
from quieten.shot.job import make_job
from quieten.shot.plan import make_plan

ARRAYS = ("ident", "forward", "forward_valid", "backward", "backward_valid", "guides")


def _same(a, b):
    if a is None or b is None:
        return a is None and b is None
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


L = "ViewLayer."
LAYOUTS = {"simple": ("", dict(ident="Pref", motion="motion")),
           # multi-part, Blender's vectors, guides (albedo, normals) and demodulation
           "cycles": (L + "Combined", dict(passes=[L + "Combined"], ident=L + "Pref",
                                           motion=L + "Vector", motion_convention="cycles",
                                           demodulate=L + "Denoising Albedo"))}


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_band_inputs_equal_the_whole_frames_rows(tmp_path, layout):
    shot = synthetic.make_shot(64, 48, 3, camera="pan", spp=4, seed=3)
    paths = shot.write(tmp_path, "b.####.exr", layout=layout, reference=False, truth=False,
                       guides=layout == "cycles")
    beauty, extra = LAYOUTS[layout]
    s = Settings(input=str(paths["noisy"]), output=str(tmp_path / "o" / "o.####.exr"),
                 radius=1, **extra).validate()
    job = make_job(s)
    image = exr.read_exr(job.inp.path(2))
    part, names = image.locate(beauty)
    # non-finite values at and beside the cut edges of the bands below: each filled from its
    # whole frame's neighbours, also those in the next band
    rgb = image.get_channels(names[:3], part.index)
    for y, x, v in ((11, 5, np.nan), (12, 6, np.inf), (20, 40, -np.inf), (27, 9, np.nan),
                    (28, 9, np.nan), (0, 0, np.nan)):
        rgb[y % 3, y, x] = v
    image.set_channels(names[:3], rgb, part.index)
    plan = make_plan(s, image, image.path)
    assert plan.guide_ring == (layout == "cycles")
    # the shot's canvas larger than this frame's data window (rows and columns of NaN)
    plan = dataclasses.replace(plan, data_window=((-2, -4), (65, 51)), height=56, width=68)
    fi = load_frame(plan, s, job.inp, 2, image=image)
    assert fi.nonfinite, "the fill must have had something to do"
    whole = copy.copy(fi)
    fi.release_planes(keep_guides=False, bands=True)
    assert not fi.passes and fi.motion_y == whole.max_motion_y()
    image.set_channels(names[:3], np.zeros_like(rgb), part.index)  # the output stored into it
    for y0, rows in ((0, 16), (12, 16), (28, 16), (40, 16), (3, 1), (0, 56)):
        a, b = whole.band(y0, rows), band_inputs(plan, s, fi, y0, rows)
        for name in ARRAYS:
            assert _same(getattr(a, name), getattr(b, name)), (name, y0, rows)
        assert a.passes.keys() == b.passes.keys()
        for k in a.passes:
            assert _same(a.passes[k], b.passes[k]), (k, y0, rows)
        assert (a.guide_spreads, a.id_integer, a.nonfinite) == \
            (b.guide_spreads, b.id_integer, b.nonfinite)
