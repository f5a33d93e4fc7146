"""The device shape (quieten.device.DeviceShape): lanes per work-item and work-group sizes chosen
from what the device reports, their override, the launch sizes they give, and that the two
shapes (the CPU's 16 lanes in groups of 4, the GPU's 1 lane in 32x8 groups) give the same
pixels on PoCL. Bound of the whole-denoise comparison: the vector kernels do the scalar
kernels' operations per lane except exp, whose vector form may differ in the last bit
(tests/test_temporal_blend.py: 8 eps of the blend, test_acceptance.py: 4 eps of a weight);
through stages 2b-4 a pixel is held to 64 eps of max(|pixel|, 1) (measured on this 21x13 shot:
1 eps, 2026-12-15, /tmp script in docs/gpu.md's terms: the two shapes, one PoCL run each). The same comparison on Oclgrind is in tests/test_oclgrind.py."""
import subprocess
import sys

import numpy as np
import pytest

from quieten import exr
from quieten.device import (GPU_GROUP_ITEMS, GPU_GROUP_X, SCALAR_GROUP, VEC_GROUP, Device,
                            DeviceInfo, DeviceShape, choose_shape)
from quieten.errors import DeviceError
from quieten.shot.run import denoise
from quieten.settings import Settings
from quieten.synthetic import make_shot

EPS = float(np.finfo(np.float32).eps)


def _info(kind="CPU", native=16, preferred=None, cu=2, wg=4096, items=(4096, 4096, 4096)):
    return DeviceInfo(index=0, platform="p", platform_version="v", name="d", type=kind,
                      version="OpenCL 1.2", compute_units=cu, global_mem=2 ** 30,
                      max_alloc=2 ** 28, local_mem=32768, max_work_group=wg, fp16=False,
                      fp64=True, preferred_float_width=native if preferred is None else preferred,
                      native_float_width=native, max_item_sizes=items)


class _Dev:
    """What Device.lanes_ndrange and items_ndrange read: the info and the shape."""
    def __init__(self, info, shape=None):
        self.info, self.shape = info, shape or choose_shape(info)
    lanes_ndrange = Device.lanes_ndrange
    items_ndrange = Device.items_ndrange


def test_cpu_lanes_follow_the_native_width():
    assert choose_shape(_info(native=16)).vector_width == 16   # AVX-512 (PoCL here)
    assert choose_shape(_info(native=8)).vector_width == 16    # AVX2: two registers a vector
    assert choose_shape(_info(native=4)).vector_width == 4     # SSE
    assert choose_shape(_info(native=1, preferred=1)).vector_width == 4  # at least 4
    assert choose_shape(_info(native=32)).vector_width == 16   # at most 16
    assert choose_shape(_info(native=16)).group is None


def test_gpu_runs_one_lane_in_groups_that_fit_the_device():
    s = choose_shape(_info("GPU", native=1, cu=132, wg=1024))
    assert s.vector_width == 1 and s.group == (GPU_GROUP_X, GPU_GROUP_ITEMS // GPU_GROUP_X)
    small = choose_shape(_info("GPU", native=1, wg=64, items=(64, 64, 64)))
    assert small.group[0] * small.group[1] <= 64
    assert choose_shape(_info("GPU", native=4)).vector_width == 1   # a GPU stays SIMT
    assert choose_shape(_info("accelerator", native=1)).vector_width == 1


def test_override_and_its_errors():
    s = choose_shape(_info("GPU", native=1), 8, "--vector-width")
    assert s.vector_width == 8 and s.source == "--vector-width" and s.group is not None
    assert "8 lanes" in s.describe() and "--vector-width" in s.describe()
    for bad in (3, 0, 32, "x", True, 2.5):
        with pytest.raises(DeviceError, match="--vector-width"):
            choose_shape(_info(), bad, "--vector-width")


@pytest.mark.parametrize("W,H,rest", [(1, 1, ()), (17, 5, (3,)), (40, 24, (3,)), (1920, 1080, (3,)),
                                      (7, 3, ())])
def test_gpu_launch_sizes(W, H, rest):
    """Local sizes divide the global ones, the grid covers the image, groups fit the device's
    limit, and a small image is spread over at least as many groups as compute units where
    it has that many rows."""
    for cu in (1, 8, 132):
        d = _Dev(_info("GPU", native=1, cu=cu, wg=1024))
        glob, local = d.lanes_ndrange(W, 1, H, *rest)
        assert len(glob) == len(local) == 2 + len(rest)
        assert all(g % l == 0 for g, l in zip(glob, local))
        assert glob[0] >= W and glob[1] >= H and tuple(glob[2:]) == rest
        assert np.prod(local) <= 1024 and local[0] <= GPU_GROUP_X
        groups = np.prod([g // l for g, l in zip(glob, local)])
        if local[1] > 1:
            assert groups >= cu
        assert d.items_ndrange(W, H, *rest) == ((W, H) + rest, None)  # the driver's choice


def test_cpu_launch_sizes():
    d = _Dev(_info("CPU", native=16))
    for W, vw in ((1, 16), (16, 16), (17, 16), (100, 8), (1920, 16)):
        items = -(-W // vw)
        glob, local = d.lanes_ndrange(W, vw, 7, 3)
        assert local == (VEC_GROUP, 1, 1) and glob[1:] == (7, 3)
        assert glob[0] % VEC_GROUP == 0 and items <= glob[0] < items + VEC_GROUP
    for W in (1, 16, 33):  # 1-lane builds: fixed groups, so one work-group compile per kernel
        assert d.lanes_ndrange(W, 1, 7, 3) == ((-(-W // SCALAR_GROUP) * SCALAR_GROUP, 7, 3),
                                               (SCALAR_GROUP, 1, 1))
        assert d.items_ndrange(W, 5) == ((-(-W // SCALAR_GROUP) * SCALAR_GROUP, 5),
                                         (SCALAR_GROUP, 1))


def test_this_device_reports_a_shape(device):
    s = device.shape
    assert s.vector_width in (1, 2, 4, 8, 16) and s.source in ("device", "QUIETEN_VECTOR_WIDTH")
    assert device.info.native_float_width >= 1 and len(device.info.max_item_sizes) >= 1
    assert "float vector width" in device.info.describe()


def _run(shot_dir, out, device, **kw):
    s = Settings(input=str(shot_dir / "shot.####.exr"), output=str(out / "o.####.exr"),
                 motion="motion", ident="Pref", radius=1, **kw).validate()
    denoise(s, device)
    return np.stack([exr.read_exr(out / f"o.{n:04d}.exr").get_pass() for n in (1, 2, 3)])


def test_cpu_and_gpu_shapes_give_the_same_pixels(device, tmp_path):
    """The same shot through the CPU shape (16 lanes, groups of 4 along x) and the GPU shape
    (1 lane, 32x8 groups, padded grid) on this device."""
    make_shot(21, 13, 3, camera="pan", seed=2).write(tmp_path / "in", reference=False,
                                                     truth=False)
    saved = device.shape
    try:
        device.shape = DeviceShape(16, None, "test")
        a = _run(tmp_path / "in", tmp_path / "cpu", device)
        device.shape = DeviceShape(1, (GPU_GROUP_X, GPU_GROUP_ITEMS // GPU_GROUP_X), "test")
        b = _run(tmp_path / "in", tmp_path / "gpu", device)
    finally:
        device.shape = saved
    assert np.isfinite(a).all() and np.isfinite(b).all()
    scale = np.maximum(np.abs(a), 1.0)
    assert np.max(np.abs(a - b) / scale) <= 64 * EPS
    assert not np.array_equal(a[:, :3], _noisy(tmp_path / "in")[:, :3])  # it did denoise


def _noisy(d):
    return np.stack([exr.read_exr(d / f"shot.{n:04d}.exr").get_pass() for n in (1, 2, 3)])


def test_vector_width_option_reaches_the_device(device, tmp_path):
    make_shot(9, 7, 3, seed=1).write(tmp_path / "in", reference=False, truth=False)
    saved = device.shape
    try:
        _run(tmp_path / "in", tmp_path / "o", device, vector_width=4)
        assert device.shape.vector_width == 4 and device.shape.source == "--vector-width"
    finally:
        device.shape = saved


def test_cli_devices_shows_the_shape_and_bad_widths_exit_2(tmp_path):
    p = subprocess.run([sys.executable, "-m", "quieten", "devices"], capture_output=True, text=True)
    assert p.returncode == 0 and "shape:" in p.stdout and "lanes per work-item" in p.stdout
    make_shot(8, 6, 2).write(tmp_path, reference=False, truth=False)
    p = subprocess.run([sys.executable, "-m", "quieten", "denoise", str(tmp_path / "shot.####.exr"),
                        "-o", str(tmp_path / "o" / "o.####.exr"), "--vector-width", "3"],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "--vector-width" in p.stderr
    assert not (tmp_path / "o").exists()
    cfg = tmp_path / "s.toml"
    cfg.write_text('[defaults]\nvector_width = 5\n')
    p = subprocess.run([sys.executable, "-m", "quieten", "denoise", str(tmp_path / "shot.####.exr"),
                        "-o", str(tmp_path / "o" / "o.####.exr"), "--config", str(cfg)],
                       capture_output=True, text=True)
    assert p.returncode == 2 and "vector_width" in p.stderr


def test_environment_override(monkeypatch):
    monkeypatch.setenv("QUIETEN_VECTOR_WIDTH", "2")
    d = Device()
    assert d.shape.vector_width == 2 and d.shape.source == "QUIETEN_VECTOR_WIDTH"
    monkeypatch.setenv("QUIETEN_VECTOR_WIDTH", "7")
    with pytest.raises(DeviceError, match="QUIETEN_VECTOR_WIDTH"):
        Device()


def test_kernel_transfers_equal_native_ones(tmp_path, monkeypatch):
    """Device.write/copy/fill through kernels (as on Oclgrind) give the native calls' bytes,
    at word and byte offsets, and a whole denoise is bit-identical with them."""
    monkeypatch.setenv("QUIETEN_KERNEL_TRANSFERS", "1")
    k = Device()
    monkeypatch.delenv("QUIETEN_KERNEL_TRANSFERS")
    n = Device()
    assert k.kernel_transfers and not n.kernel_transfers
    rng = np.random.default_rng(0)
    src = rng.integers(0, 255, 203, dtype=np.uint8)
    for d in (k, n):
        buf = d.empty(256)
        d.fill(buf, np.uint8(7))
        d.write(buf, src[:37], 5)              # byte offset
        d.write(buf, src[:64].view(np.float32), 64)
        d.fill(buf, np.float32(-1.5), 160, 32)
        d.fill(buf, np.uint8(9), 193, 3)
        other = d.to_device(src)
        d.copy(buf, other, 230, 11, 26)
        d.copy(buf, other, 128, 4, 32)
        d.result = d.read(buf, 256, np.uint8)
    np.testing.assert_array_equal(k.result, n.result)
    make_shot(10, 8, 3, camera="pan", seed=4).write(tmp_path / "in", reference=False, truth=False)
    a = _run(tmp_path / "in", tmp_path / "k", k)
    b = _run(tmp_path / "in", tmp_path / "n", n)
    np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
