"""Frames processed in bands under a memory cap come out bit-identical to whole frames."""
import numpy as np
import pytest

from quieten import exr, synthetic
from quieten.frames import FramePattern
from quieten.shot.ring import band_layout, device_bytes
from quieten.shot.run import denoise
from quieten.settings import Settings, parse_bytes


def test_band_layout_covers_every_row_with_halos():
    for height, rows, halo in ((100, 40, 5), (97, 30, 7), (50, 50, 9), (64, 17, 8)):
        bands = band_layout(height, rows, halo)
        owned = np.zeros(height, int)
        for start, own0, own1 in bands:
            assert 0 <= start and start + min(rows, height) <= height
            # owned rows keep `halo` rows from every cut edge (image edges need none)
            assert own0 == 0 or own0 - start >= halo
            assert own1 == height or start + rows - own1 >= halo
            owned[own0:own1] += 1
        assert (owned >= 1).all()


def test_sizes_parse():
    assert parse_bytes("512M") == 512 * 2 ** 20 and parse_bytes("1.5GiB") == int(1.5 * 2 ** 30)
    assert parse_bytes("2048") == 2048


@pytest.mark.parametrize("width, read", [(8192, "nearest"), (2048, "bilinear")])
def test_8k_wide_frame_under_a_cap_equals_the_whole_frame(tmp_path, device, width, read):
    # 8K wide, slow pan (about 1 px/frame) so the halo stays small; the cap forces >= 3 bands
    shot = synthetic.make_shot(width, 96, 3, camera="pan", spp=8, seed=9, speed=0.012 * 8192 / width)
    paths = shot.write(tmp_path, "w.####.exr", reference=False, truth=False)
    common = dict(input=str(paths["noisy"]), ident="Pref", motion="motion", radius=1, read=read)
    whole = denoise(Settings(output=str(tmp_path / "whole" / "o.####.exr"), **common),
                    device=device)
    cap = f"{int(device_bytes(whole.plan) / 2.2 / 2 ** 20)}M"
    assert device_bytes(whole.plan) > 2.1 * parse_bytes(cap), "the cap must force bands"
    denoise(Settings(output=str(tmp_path / "band" / "o.####.exr"), max_device_memory=cap, **common),
            device=device)
    for f in (1, 2, 3):
        a = exr.read_exr(FramePattern(tmp_path / "whole" / "o.####.exr").path(f)).get_pass("")
        b = exr.read_exr(FramePattern(tmp_path / "band" / "o.####.exr").path(f)).get_pass("")
        assert a.tobytes() == b.tobytes(), f"frame {f}: banded output differs"


def test_cap_too_small_for_the_motion_is_a_clear_error(tmp_path, device):
    shot = synthetic.make_shot(256, 64, 3, camera="pan", spp=8, speed=8.0)
    paths = shot.write(tmp_path, "m.####.exr", reference=False, truth=False)
    from quieten.errors import BadInputError
    with pytest.raises(BadInputError, match="max-memory|too small"):
        denoise(Settings(input=str(paths["noisy"]), output=str(tmp_path / "o.####.exr"),
                         motion="motion", max_device_memory="2M"), device=device)
