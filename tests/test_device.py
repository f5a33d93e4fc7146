"""Device selection, listing and the kernel build cache."""
import os
import subprocess
import sys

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


def test_loop_limit_only_on_llvmpipe(device):
    # llvmpipe (rusticl's CPU driver) stops a work-item's loops at 65535 iterations in all
    # (tests/test_rusticl.py); every other device is unbounded, so nothing changes there
    import dataclasses
    assert qd.loop_limit(device.info) is None and device.loop_limit is None
    name = "llvmpipe (LLVM 15.0.6, 256 bits)"
    assert qd.loop_limit(dataclasses.replace(device.info, name=name)) == qd.LLVMPIPE_LOOP_LIMIT == 65535
