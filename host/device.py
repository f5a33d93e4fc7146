"""OpenCL devices: choosing one, describing them, and building the kernels once per device.

Selection order: an explicit spec (``--device``), then ``QUIETEN_DEVICE``, then the first
GPU of any platform, else the first CPU device. A spec is a flat device index (as listed by
``quieten devices``) or a case-insensitive substring of "platform name / device name /
device type" (``pocl``, ``nvidia``, ``gpu``, ``cpu``); the platform's version string counts, so ``pocl``
finds "Portable Computing Language (OpenCL 3.0 PoCL 3.1)".
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from quieten.errors import DeviceError

try:  # pyopencl is a hard dependency, but give a clear message when its ICD loader is broken
    import pyopencl as cl
except ImportError as exc:  # pragma: no cover - exercised only on broken installs
    raise DeviceError(f"pyopencl is not importable: {exc}") from exc

ENV_DEVICE = "QUIETEN_DEVICE"
ENV_CACHE = "QUIETEN_CACHE_DIR"
VEC_GROUP = 4   # work-items per group of the *_vec kernels on CPU devices (Device.lanes_ndrange)


def kernel_dir() -> Path:
    """Folder holding the ``*.cl`` kernels.

    Installed, they are package data beside this module (``quieten/kernels``); in an editable
    install of the work tree, ``host/`` and ``kernels/`` are siblings.
    """
    here = Path(__file__).resolve().parent
    candidates = [here / "kernels", here.parent / "kernels"]
    spec = importlib.util.find_spec("quieten.kernels")
    if spec is not None and spec.submodule_search_locations:
        candidates[:0] = [Path(p) for p in spec.submodule_search_locations]
    for path in candidates:
        if (path / "common.h").is_file():
            return path
    raise DeviceError(f"the quieten kernels are missing from this installation (looked in "
                      f"{', '.join(map(str, candidates))})")


def cache_dir() -> Path:
    base = os.environ.get(ENV_CACHE) or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "quieten", "kernels")
    path = Path(base)
    path.mkdir(parents=True, exist_ok=True)
    return path


_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"\s*$', re.M)


def load_source(name: str) -> str:
    """Read a kernel file and inline its local ``#include "x.h"`` headers.

    Inlining (instead of ``-I``) keeps paths with spaces out of build options and makes the
    source text, and so every cache key, change whenever a header changes.
    """
    root = kernel_dir()
    seen: set[str] = set()

    def expand(fname: str) -> str:
        if fname in seen:
            return ""
        seen.add(fname)
        text = (root / fname).read_text()
        return _INCLUDE.sub(lambda m: expand(m.group(1)), text)

    if not (root / name).is_file():
        raise DeviceError(f"kernel source {name} not found in {root}")
    return expand(name)


@dataclass(frozen=True)
class DeviceInfo:
    index: int
    platform: str
    platform_version: str
    name: str
    type: str
    version: str
    compute_units: int
    global_mem: int
    max_alloc: int
    local_mem: int
    max_work_group: int
    fp16: bool
    fp64: bool

    def describe(self) -> str:
        gib = 1024 ** 3
        return (f"[{self.index}] {self.platform} ({self.platform_version}) / {self.name} "
                f"({self.type}), {self.version}, "
                f"{self.compute_units} compute units, {self.global_mem / gib:.1f} GiB memory, "
                f"max alloc {self.max_alloc / gib:.1f} GiB, local {self.local_mem // 1024} KiB, "
                f"work-group <= {self.max_work_group}, fp16 {'yes' if self.fp16 else 'no'}, "
                f"fp64 {'yes' if self.fp64 else 'no'}")


def _type_name(dev) -> str:
    t = dev.type
    if t & cl.device_type.GPU:
        return "GPU"
    if t & cl.device_type.CPU:
        return "CPU"
    if t & cl.device_type.ACCELERATOR:
        return "accelerator"
    return "other"


def all_devices() -> list[tuple[DeviceInfo, "cl.Device"]]:
    """Every OpenCL device of every platform, in a stable flat order."""
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise DeviceError(
            "no OpenCL platform found (install a driver, or PoCL: `apt-get install "
            f"pocl-opencl-icd` or `pip install pocl-binary-distribution`): {exc}") from exc
    out = []
    for plat in platforms:
        try:
            devs = plat.get_devices()
        except cl.Error:
            continue
        for dev in devs:
            ext = dev.extensions
            info = DeviceInfo(
                index=len(out), platform=plat.name.strip(), platform_version=plat.version.strip(),
                name=dev.name.strip(),
                type=_type_name(dev), version=dev.version.strip(),
                compute_units=dev.max_compute_units, global_mem=dev.global_mem_size,
                max_alloc=dev.max_mem_alloc_size, local_mem=dev.local_mem_size,
                max_work_group=dev.max_work_group_size,
                fp16="cl_khr_fp16" in ext, fp64="cl_khr_fp64" in ext or dev.double_fp_config != 0)
            out.append((info, dev))
    if not out:
        raise DeviceError("OpenCL platforms exist but expose no device")
    return out


def find_device(spec: str | None = None) -> tuple[DeviceInfo, "cl.Device"]:
    """Resolve a device spec (see module doc); None falls back to the environment and defaults."""
    devices = all_devices()
    spec = spec if spec not in (None, "") else os.environ.get(ENV_DEVICE) or None
    if spec is None:
        for kind in ("GPU", "CPU"):
            for info, dev in devices:
                if info.type == kind:
                    return info, dev
        return devices[0]
    spec = str(spec).strip()
    if spec.isdigit():
        idx = int(spec)
        if idx >= len(devices):
            raise DeviceError(f"device index {idx} out of range: {len(devices)} device(s); "
                              "see `quieten devices`")
        return devices[idx]
    needle = spec.lower()
    for info, dev in devices:
        if needle in f"{info.platform} {info.platform_version} / {info.name} / {info.type}".lower():
            return info, dev
    names = "; ".join(f"[{i.index}] {i.platform} / {i.name}" for i, _ in devices)
    raise DeviceError(f"no OpenCL device matches {spec!r}; available: {names}")


class Device:
    """One OpenCL device with its context, an in-order queue and a per-device program cache."""

    def __init__(self, spec: str | None = None, profiling: bool = False):
        self.info, self.cl_device = find_device(spec)
        try:
            self.context = cl.Context([self.cl_device])
            props = cl.command_queue_properties.PROFILING_ENABLE if profiling else 0
            self.queue = cl.CommandQueue(self.context, properties=props)
        except cl.Error as exc:
            raise DeviceError(f"cannot open device {self.info.describe()}: {exc}") from exc
        self._programs: dict[tuple[str, tuple[str, ...]], cl.Program] = {}
        self._lock = threading.Lock()
        self.builds = 0  # programs built (from source or binary cache) in this process

    def __repr__(self) -> str:
        return f"Device({self.info.platform} / {self.info.name})"

    def lanes_ndrange(self, width: int, vw: int, *rest: int):
        """(global, local) sizes of a kernel whose work-items take ``vw`` x-adjacent pixels of
        rows ``width`` wide (the ``*_vec`` kernels): x items = ceil(width / vw), then ``rest``.

        On CPU devices the groups are VEC_GROUP items along x (the grid padded to a multiple;
        the kernels return past the row's end): PoCL otherwise chose groups as large as the grid
        (24 x 120 was seen) and kept each item's private lane arrays for all of them on its
        worker's stack, which overflowed (a segfault). The lanes are the vectorisation there, so
        small groups cost nothing (stage 4, 1920x540: 0.86 s driver's choice, 0.84 s groups of 4).
        Other devices keep the driver's choice."""
        gx = (width + vw - 1) // vw
        if self.info.type != "CPU":
            return (gx,) + tuple(rest), None
        gx = (gx + VEC_GROUP - 1) // VEC_GROUP * VEC_GROUP
        return (gx,) + tuple(rest), (VEC_GROUP,) + (1,) * len(rest)

    def program(self, name: str, defines: dict[str, object] | None = None) -> "cl.Program":
        """Build (once per device and options) the kernel file ``name`` from ``kernels/``.

        ``defines`` become ``-D`` options. pyopencl's binary cache, kept in our cache folder,
        makes a second process skip the compile; for drivers with their own source-build cache
        (PoCL, in ``POCL_CACHE_DIR``) pyopencl defers to that one.
        """
        opts = tuple(f"-D{k}={v}" for k, v in sorted((defines or {}).items()))
        key = (name, opts)
        with self._lock:
            prog = self._programs.get(key)
            if prog is not None:
                return prog
            src = load_source(name)
            try:
                prog = cl.Program(self.context, src).build(
                    options=list(opts) + ["-cl-std=CL1.2"], cache_dir=str(cache_dir()))
            except cl.RuntimeError as exc:  # build failures carry the log
                raise DeviceError(f"building {name} {' '.join(opts)} for {self.info.name} "
                                  f"failed:\n{exc}") from exc
            self._programs[key] = prog
            self.builds += 1
            return prog

    # Small helpers for host code that reads top to bottom: upload, allocate, read back.
    def to_device(self, array: np.ndarray) -> "cl.Buffer":
        a = np.ascontiguousarray(array)
        mf = cl.mem_flags
        return cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a) if a.nbytes \
            else cl.Buffer(self.context, mf.READ_WRITE, 4)

    def empty(self, nbytes: int) -> "cl.Buffer":
        return cl.Buffer(self.context, cl.mem_flags.READ_WRITE, max(int(nbytes), 4))

    def read(self, buf: "cl.Buffer", shape, dtype=np.float32) -> np.ndarray:
        out = np.empty(shape, dtype)
        if out.nbytes:
            cl.enqueue_copy(self.queue, out, buf)
        return out


def source_hash(name: str) -> str:
    return hashlib.sha256(load_source(name).encode()).hexdigest()[:16]


def self_test(device: Device) -> str:
    """Build and run a tiny kernel; 'ok' or the reason it failed (for `quieten devices --check`)."""
    n = 1024
    x = np.arange(n, dtype=np.float32)
    try:
        prog = device.program("sanity.cl")
        bx, out = device.to_device(x), device.empty(x.nbytes)
        prog.axpy(device.queue, (n,), None, np.float32(2.0), bx, bx, out, np.int32(n))
        got = device.read(out, n)
    except (cl.Error, DeviceError) as exc:
        return f"failed: {exc}"
    return "ok" if np.array_equal(got, 3 * x) else "failed: wrong result"
