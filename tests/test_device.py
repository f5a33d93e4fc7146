"""Device selection, listing and the kernel build cache."""
import dataclasses
import os
import subprocess
import sys

import numpy as np
import pyopencl as cl
import pytest

from quieten import device as qd
from quieten.errors import DeviceError


def test_lists_at_least_one_device_with_facts():
    devs = qd.all_devices()
    assert devs, "CI installs PoCL, so there is always a device"
    info = devs[0][0]
    assert info.compute_units >= 1 and info.global_mem > 0 and info.max_alloc > 0
    assert info.index == 0 and "compute units" in info.describe()


def test_select_by_index_substring_env_and_default(monkeypatch):
    first, _ = qd.all_devices()[0]
    assert qd.find_device("0")[0] == first
    # a substring of platform, platform version, device name or type selects
    assert qd.find_device(first.type.lower())[0].type == first.type
    assert qd.find_device(first.name[:6].upper())[0].name == first.name
    monkeypatch.setenv(qd.ENV_DEVICE, "0")
    assert qd.find_device(None)[0] == first
    monkeypatch.delenv(qd.ENV_DEVICE)
    default = qd.find_device(None)[0]
    gpus = [i for i, _ in qd.all_devices() if i.type == "GPU"]
    assert default == (gpus[0] if gpus else [i for i, _ in qd.all_devices() if i.type == "CPU"][0])


def test_bad_specs_name_what_exists():
    with pytest.raises(DeviceError, match="out of range"):
        qd.find_device("99")
    with pytest.raises(DeviceError, match="available"):
        qd.find_device("no-such-vendor-xyz")


def test_program_is_built_once_per_options(device):
    before = device.builds
    p1 = device.program("sanity.cl")
    p2 = device.program("sanity.cl")
    assert p1 is p2
    device.program("sanity.cl", {"QUIETEN_UNUSED": 1})  # other options: another program
    assert device.builds - before <= 2
    assert qd.self_test(device) == "ok"


def test_build_failure_carries_the_log(device, tmp_path, monkeypatch):
    bad = tmp_path / "kernels"
    bad.mkdir()
    (bad / "common.h").write_text("")
    (bad / "broken.cl").write_text("__kernel void k(__global float *x) { x[0] = undefined_thing; }")
    monkeypatch.setattr(qd, "kernel_dir", lambda: bad)
    with pytest.raises(DeviceError) as exc:
        device.program("broken.cl")
    assert "broken.cl" in str(exc.value) and "undefined_thing" in str(exc.value)


def test_headers_are_inlined_so_cache_keys_follow_them(tmp_path, monkeypatch):
    k = tmp_path / "kernels"
    k.mkdir()
    (k / "common.h").write_text("#define A 1\n")
    (k / "x.cl").write_text('#include "common.h"\nint f() { return A; }\n')
    monkeypatch.setattr(qd, "kernel_dir", lambda: k)
    assert "#define A 1" in qd.load_source("x.cl")


def test_with_sources_builds_the_given_text_and_shares_buffers(device):
    # an A/B of a kernel edit (scripts/acceptance_ab.py, stage4_ab.py): no module global patched
    import pyopencl as cl
    text = '#include "common.h"\n__kernel void k(__global int *o) { o[0] = VALUE; }\n'
    ab = device.with_sources({"ab_probe.cl": text})
    buf = device.empty(4)   # a buffer of the original device, written by the view's program
    cl.Kernel(ab.program("ab_probe.cl", {"VALUE": 7}), "k")(ab.queue, (1,), None, buf)
    out = np.zeros(1, np.int32)
    cl.enqueue_copy(device.queue, out, buf)
    assert out[0] == 7 and ab.context is device.context
    with pytest.raises(DeviceError, match="ab_probe.cl not found"):
        device.program("ab_probe.cl", {"VALUE": 7})   # the original still reads kernels/ only


def test_second_process_uses_the_binary_cache(tmp_path):
    # pyopencl keeps binaries in our cache folder, except for drivers with their own source-build
    # cache (PoCL: POCL_CACHE_DIR), where it defers to theirs. Either way the first process
    # fills an empty folder and the second adds nothing, i.e. it did not compile again.
    env = dict(os.environ, QUIETEN_CACHE_DIR=str(tmp_path / "ours"),
               POCL_CACHE_DIR=str(tmp_path / "pocl"))
    code = ("import quieten.device as d; dev = d.Device(); "
            "dev.program('sanity.cl', {'QUIETEN_CACHE_PROBE': 7})")
    listing = lambda: sorted(str(p) for p in tmp_path.rglob("*") if p.is_file()
                             and p.name != "lock" and not p.name.startswith("tempfile"))
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    first = listing()
    assert first, "neither pyopencl nor the driver cached the built program"
    subprocess.run([sys.executable, "-c", code], env=env, check=True)
    assert listing() == first, "the second process compiled again"


def test_kernel_dir_holds_every_stage_source():
    names = {p.name for p in qd.kernel_dir().iterdir()}
    assert {"common.h", "sanity.cl"} <= names


_PROBE = """__kernel void probe(__global const float *x, __global float *o)
{ const int i = get_global_id(0); o[2 * i] = x[i] * 0.5f; o[2 * i + 1] = x[i] + 0.0f; }"""


def _probe(dev, x):
    prog = cl.Program(dev.context, _PROBE).build(options=list(dev.build_options))
    out = np.empty(2 * x.size, np.float32)
    bo = dev.empty(out.nbytes)
    prog.probe(dev.queue, (x.size,), None, dev.to_device(x), bo)
    return dev.read(bo, out.shape)


def test_flushing_device_flushes_denormals(device, flushing_device):
    """Device(flush_denormals=True) builds with -cl-denorms-are-zero, and the implementation
    honours it (PoCL does: FLT_MIN * 0.5f is 0, a denormal input reads as 0), so the stability
    tests that run on `any_device` really compute as a flushing GPU does."""
    x = np.array([np.finfo(np.float32).tiny, 1e-40, 1.0], np.float32)
    assert qd.FLUSH_OPTION in flushing_device.build_options
    assert not flushing_device.keeps_denormals and "flushed" in repr(flushing_device)
    got = _probe(flushing_device, x)
    assert list(got) == [0.0, x[0], 0.0, 0.0, 0.5, 1.0]
    if device.info.denormals:
        assert device.keeps_denormals and qd.FLUSH_OPTION not in device.build_options
        assert list(_probe(device, x)) == [x[0] / 2, x[0], np.float32(1e-40) / 2, x[1], 0.5, 1.0]


def test_denormal_support_is_read_from_the_device(monkeypatch):
    info, dev = qd.all_devices()[0]
    assert info.denormals == bool(dev.single_fp_config & cl.device_fp_config.DENORM)
    assert ("denormals kept" if info.denormals else "denormals flushed") in info.describe()
    monkeypatch.setenv(qd.ENV_FLUSH_DENORMALS, "1")
    assert qd.Device().flush_denormals
    monkeypatch.setenv(qd.ENV_FLUSH_DENORMALS, "0")
    assert not qd.Device().flush_denormals


def test_loop_limit_only_on_llvmpipe(device):
    # llvmpipe (rusticl's CPU driver) stops a work-item's loops at 65535 iterations in all
    # (tests/test_rusticl.py); every other device is unbounded, so nothing changes there
    assert qd.loop_limit(device.info) is None and device.loop_limit is None
    name = "llvmpipe (LLVM 15.0.6, 256 bits)"
    assert qd.loop_limit(dataclasses.replace(device.info, name=name)) == qd.LLVMPIPE_LOOP_LIMIT == 65535


def test_kernel_is_made_once_per_program_and_thread(device):
    """Device.kernel reuses a kernel object within a thread (issue 31: a new one per launch
    cost an invoker lookup) and never hands one thread's object to another, whose arguments
    would race with it."""
    import threading
    prog = device.program("transfer.cl")
    k = device.kernel(prog, "fill_bytes")
    assert device.kernel(prog, "fill_bytes") is k
    assert device.kernel(prog, "fill_bytes") is not device.kernel(prog, "copy_bytes")
    other = []
    t = threading.Thread(target=lambda: other.append(device.kernel(prog, "fill_bytes")))
    t.start()
    t.join()
    assert other[0] is not k and other[0].function_name == "fill_bytes"


def test_kernel_per_launch_device_makes_a_new_kernel_each_call(device):
    """with_kernel_per_launch (the A/B of scripts/frame_costs.py) shares the programs but not
    the cache; the device it came from still reuses."""
    prog = device.program("transfer.cl")
    other = device.with_kernel_per_launch()
    a, b = other.kernel(prog, "fill_bytes"), other.kernel(prog, "fill_bytes")
    assert a is not b and a.function_name == b.function_name == "fill_bytes"
    assert other.program("transfer.cl") is prog
    assert device.kernel(prog, "fill_bytes") is device.kernel(prog, "fill_bytes")
