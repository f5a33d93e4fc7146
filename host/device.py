"""OpenCL devices: choosing one, describing them, and building the kernels once per device.

Selection order: an explicit spec (``--device``), then ``QUIETEN_DEVICE``, then the first
GPU of any platform, else the first CPU device. A spec is a flat device index (as listed by
``quieten devices``) or a case-insensitive substring of "platform name / device name /
device type" (``pocl``, ``nvidia``, ``gpu``, ``cpu``); the platform's version string counts, so ``pocl``
finds "Portable Computing Language (OpenCL 3.0 PoCL 3.1)".
"""
from __future__ import annotations

import copy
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
ENV_VECTOR_WIDTH = "QUIETEN_VECTOR_WIDTH"        # overrides the device shape's lanes per item
ENV_KERNEL_TRANSFERS = "QUIETEN_KERNEL_TRANSFERS"  # 1: uploads/copies/fills by kernels (Device.write)
ENV_FLUSH_DENORMALS = "QUIETEN_FLUSH_DENORMALS"    # 1: build with -cl-denorms-are-zero (Device)
FLUSH_OPTION = "-cl-denorms-are-zero"   # PoCL honours it: FLT_MIN * 0.5f -> 0 (tests/test_device.py)
VEC_GROUP = 4   # work-items per group of the lane kernels (stages 2b-4) on CPU devices (Device.lanes_ndrange)
SCALAR_GROUP = 16   # items along x of a one-item-per-pixel kernel's group on CPU devices (Device.items_ndrange)
VECTOR_WIDTHS = (1, 2, 4, 8, 16)   # lanes per work-item the lane kernels are built for
GPU_GROUP_ITEMS = 256   # work-items per group on GPU-type devices (DeviceShape)
GPU_GROUP_X = 32        # of which along x: one warp / half a wavefront of adjacent pixels
# Mesa's llvmpipe (rusticl's CPU driver) ends a work-item's loops after this many iterations of
# all its loops together (gallivm's loop limiter, Mesa 22.3): results are silently wrong past it
LLVMPIPE_LOOP_LIMIT = 65535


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
    if not (root / name).is_file():
        raise DeviceError(f"kernel source {name} not found in {root}")
    return inline_includes((root / name).read_text(), {name})


def inline_includes(text: str, seen: set[str] | None = None) -> str:
    """``text`` with its local ``#include "x.h"`` lines replaced by the headers of kernels/
    (each once), as :func:`load_source` does for a shipped kernel file."""
    root, seen = kernel_dir(), set() if seen is None else seen

    def expand(fname: str) -> str:
        if fname in seen:
            return ""
        seen.add(fname)
        return _INCLUDE.sub(lambda m: expand(m.group(1)), (root / fname).read_text())

    return _INCLUDE.sub(lambda m: expand(m.group(1)), text)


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
    preferred_float_width: int = 1   # CL_DEVICE_PREFERRED_VECTOR_WIDTH_FLOAT (OpenCL 1.0)
    native_float_width: int = 1      # CL_DEVICE_NATIVE_VECTOR_WIDTH_FLOAT (OpenCL 1.1)
    max_item_sizes: tuple[int, ...] = (1, 1, 1)  # CL_DEVICE_MAX_WORK_ITEM_SIZES
    host_unified: bool = False       # CL_DEVICE_HOST_UNIFIED_MEMORY: its buffers are host RAM
    denormals: bool = True   # CL_FP_DENORM in CL_DEVICE_SINGLE_FP_CONFIG: float denormals kept

    def describe(self) -> str:
        gib = 1024 ** 3
        return (f"[{self.index}] {self.platform} ({self.platform_version}) / {self.name} "
                f"({self.type}), {self.version}, "
                f"{self.compute_units} compute units, {self.global_mem / gib:.1f} GiB memory, "
                f"max alloc {self.max_alloc / gib:.1f} GiB, local {self.local_mem // 1024} KiB, "
                f"work-group <= {self.max_work_group}, float vector width preferred "
                f"{self.preferred_float_width} / native {self.native_float_width}, "
                f"fp16 {'yes' if self.fp16 else 'no'}, "
                f"float denormals {'kept' if self.denormals else 'flushed'}, "
                f"fp64 {'yes' if self.fp64 else 'no'}")


def _host_unified(dev) -> bool:
    """CL_DEVICE_HOST_UNIFIED_MEMORY (deprecated in OpenCL 2.0: False where not answered)."""
    try:
        return bool(dev.host_unified_memory)
    except (cl.Error, AttributeError):
        return False


def _type_name(dev) -> str:
    t = dev.type
    if t & cl.device_type.GPU:
        return "GPU"
    if t & cl.device_type.CPU:
        return "CPU"
    if t & cl.device_type.ACCELERATOR:
        return "accelerator"
    return "other"


def _keeps_denormals(dev) -> bool:
    """CL_FP_DENORM of CL_DEVICE_SINGLE_FP_CONFIG (optional for float: most GPUs flush)."""
    try:
        return bool(dev.single_fp_config & cl.device_fp_config.DENORM)
    except cl.Error:   # an implementation that does not answer: assume the worst
        return False


def _cl_version(text: str) -> tuple[int, int]:
    """(major, minor) of a version string "OpenCL 1.2 ..." (CL_DEVICE_VERSION's format)."""
    m = re.match(r"\s*OpenCL\s+(\d+)\.(\d+)", text)
    return (int(m.group(1)), int(m.group(2))) if m else (1, 0)


@dataclass(frozen=True)
class DeviceShape:
    """How the kernels are laid out on one device: lanes per work-item and work-group sizes.

    ``vector_width``: x-adjacent pixels per work-item of the lane kernels of stages 2b, 3
    and 4 (1 = their scalar kernels). ``group``: (x, y) work-group of every image kernel on a
    GPU-type device, None on CPU devices (the lane kernels take VEC_GROUP items along x, their
    1-lane builds SCALAR_GROUP, see Device.lanes_ndrange). ``source`` says where the width came from."""
    vector_width: int
    group: tuple[int, int] | None
    source: str = "device"
    why: str = ""

    def describe(self) -> str:
        g = f"work-groups {self.group[0]}x{self.group[1]}" if self.group else \
            f"work-groups along x: {VEC_GROUP} items (vector kernels), {SCALAR_GROUP} (1-lane)"
        lanes = "1 lane per work-item (scalar kernels)" if self.vector_width == 1 else \
            f"{self.vector_width} lanes per work-item"
        return f"{lanes} [{self.source}], {g}" + (f"; {self.why}" if self.why else "")


def check_vector_width(value, what: str = "--vector-width") -> int:
    try:
        vw = int(value)
    except (TypeError, ValueError):
        vw = -1
    if vw not in VECTOR_WIDTHS or isinstance(value, bool) or (isinstance(value, float) and value != vw):
        raise DeviceError(f"{what} must be one of {', '.join(map(str, VECTOR_WIDTHS))}, not {value!r}")
    return vw


def choose_shape(info: DeviceInfo, vector_width: int | None = None, source: str = "") -> DeviceShape:
    """The device's shape from what it reports; ``vector_width`` (with its ``source``, such as
    "--vector-width") overrides the lanes only.

    * CPU devices: 16 lanes where the native float vector width is 8 or more, else the native
      width (at least 4). 16 measured fastest on PoCL's AVX-512 device (native 16) and on its
      AVX2 one (native 8: two registers a lane vector, 0.88-0.90x the whole frame's time of 8
      lanes, 5dd71a4:docs/benchmarks.md); the lanes are the SIMD, so work-groups stay small (VEC_GROUP
      items, Device.lanes_ndrange).
    * GPU-type (and accelerator) devices: 1 lane, the scalar build of each kernel (SIMT
      hardware vectorises across work-items: NVIDIA and AMD report native width 1), with
      work-groups of GPU_GROUP_ITEMS (at most the device's work-group limit) as GPU_GROUP_X
      along x times rows; a launch with fewer groups than compute units halves the rows per
      group until it has them (lanes_ndrange). The kernels use no local memory, so the local
      memory size does not bound the groups.
    """
    if info.type == "CPU":
        native = max(int(info.native_float_width), int(info.preferred_float_width), 1)
        vw = 16 if native >= 8 else max(w for w in VECTOR_WIDTHS if w <= max(4, native))
        group = None
        why = f"CPU, native float width {info.native_float_width}"
    else:
        vw = 1
        items = max(1, min(GPU_GROUP_ITEMS, int(info.max_work_group)))
        gx = max(1, min(GPU_GROUP_X, items, int(info.max_item_sizes[0])))
        gy = max(1, min(items // gx, int(info.max_item_sizes[1]) if len(info.max_item_sizes) > 1 else 1))
        group = (gx, gy)
        why = (f"{info.type}, native float width {info.native_float_width}, "
               f"{info.compute_units} compute units, work-group <= {info.max_work_group}")
    if vector_width is not None:
        return DeviceShape(check_vector_width(vector_width, source or "vector width"), group,
                           source or "override", why)
    return DeviceShape(vw, group, "device", why)


def loop_limit(info: DeviceInfo) -> int | None:
    """The most loop iterations (all of a work-item's loops together) the device runs correctly,
    None where unbounded: Mesa's llvmpipe, under rusticl, stops them at LLVMPIPE_LOOP_LIMIT
    without an error (tests/test_rusticl.py keeps a reproducer)."""
    return LLVMPIPE_LOOP_LIMIT if "llvmpipe" in info.name.lower() else None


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
                fp16="cl_khr_fp16" in ext, fp64="cl_khr_fp64" in ext or dev.double_fp_config != 0,
                preferred_float_width=dev.preferred_vector_width_float,
                # NATIVE_VECTOR_WIDTH is OpenCL 1.1: an OpenCL 1.0 device is not asked for it
                native_float_width=(dev.native_vector_width_float
                                    if _cl_version(dev.version) >= (1, 1)
                                    else dev.preferred_vector_width_float),
                max_item_sizes=tuple(int(v) for v in dev.max_work_item_sizes),
                host_unified=bool(_host_unified(dev)) or _type_name(dev) == "CPU",
                denormals=_keeps_denormals(dev))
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

    def __init__(self, spec: str | None = None, profiling: bool = False,
                 vector_width: int | None = None, flush_denormals: bool | None = None):
        """``flush_denormals``: build every program with -cl-denorms-are-zero, which makes a
        device that keeps denormals compute as one that flushes them (how the tests emulate a
        flushing GPU); None: ``QUIETEN_FLUSH_DENORMALS=1`` asks for it."""
        self.info, self.cl_device = find_device(spec)
        if flush_denormals is None:
            flush_denormals = os.environ.get(ENV_FLUSH_DENORMALS, "") == "1"
        self.flush_denormals = bool(flush_denormals)
        self.build_options = ("-cl-std=CL1.2",) + ((FLUSH_OPTION,) if self.flush_denormals else ())
        env_vw = os.environ.get(ENV_VECTOR_WIDTH) or None
        self.shape = choose_shape(self.info, vector_width if vector_width is not None else env_vw,
                                  "--vector-width" if vector_width is not None else ENV_VECTOR_WIDTH)
        # Oclgrind tracks what a kernel stores exactly but re-creates a buffer's shadow on each
        # host write or fill (docs/gpu.md): there, transfers at an offset go through kernels
        self.kernel_transfers = (self.info.platform.lower().startswith("oclgrind")
                                 or os.environ.get(ENV_KERNEL_TRANSFERS, "") == "1")
        # the most loop iterations a work-item may run (None: unbounded); docs/gpu.md, rusticl
        self.loop_limit = loop_limit(self.info)
        try:
            self.context = cl.Context([self.cl_device])
            props = cl.command_queue_properties.PROFILING_ENABLE if profiling else 0
            self.queue = cl.CommandQueue(self.context, properties=props)
        except cl.Error as exc:
            raise DeviceError(f"cannot open device {self.info.describe()}: {exc}") from exc
        self._programs: dict[tuple[str, tuple[str, ...]], cl.Program] = {}
        self._transfer_kernels: dict[str, cl.Kernel] = {}
        self._kernels = threading.local()  # per thread: a kernel's arguments are its caller's
        self._lock = threading.Lock()
        self.builds = 0  # programs built (from source or binary cache) in this process
        self.sources: dict[str, str] = {}  # kernel file -> source text used instead (with_sources)
        self.reuse_kernels = True  # False: a new cl.Kernel per launch (with_kernel_per_launch)

    def with_sources(self, sources: dict[str, str]) -> "Device":
        """This device (same context, queue and shape: buffers are shared) building each kernel
        file named in ``sources`` from the text given instead of kernels/ (its local includes
        from kernels/, as for the shipped file), with a program table of its own: an A/B
        comparison of a kernel edit in one process (scripts/acceptance_ab.py, stage4_ab.py)."""
        other = copy.copy(self)
        other.sources = {**self.sources, **sources}
        other._programs, other._transfer_kernels = {}, {}
        other._lock = threading.Lock()
        return other

    def with_kernel_per_launch(self) -> "Device":
        """This device (same context, queue, programs and buffers) making a new cl.Kernel for
        every launch instead of reusing one: the cost the kernel cache saves, timed in one
        process (scripts/frame_costs.py --compare kernel-cache)."""
        other = copy.copy(self)
        other.reuse_kernels = False
        return other

    def __repr__(self) -> str:
        flush = ", denormals flushed" if self.flush_denormals else ""
        return f"Device({self.info.platform} / {self.info.name}{flush})"

    @property
    def keeps_denormals(self) -> bool:
        """Whether float denormals survive this device's kernels (the device keeps them and no
        build option flushes them)."""
        return self.info.denormals and not self.flush_denormals

    def set_vector_width(self, vector_width: int | None, source: str = "--vector-width") -> None:
        """Override the lanes of this device's shape (None: back to the device's choice)."""
        self.shape = choose_shape(self.info, vector_width, source if vector_width is not None else "")

    def items_ndrange(self, *sizes: int):
        """(global, local) sizes of a kernel with one work-item per element of ``sizes`` (x
        first) that returns for items past them. On CPU devices groups of SCALAR_GROUP items
        along x, the grid padded: with the driver's choice PoCL compiled a work-group function
        for every new grid size (issue 29: most of the test suite's time). Elsewhere the
        driver's choice."""
        sizes = tuple(int(n) for n in sizes)
        if self.shape.group is not None:
            return sizes, None
        gx = -(-sizes[0] // SCALAR_GROUP) * SCALAR_GROUP
        return (gx,) + sizes[1:], (SCALAR_GROUP,) + (1,) * (len(sizes) - 1)

    def lanes_ndrange(self, width: int, vw: int, *rest: int):
        """(global, local) sizes of a kernel whose work-items take ``vw`` x-adjacent pixels of
        rows ``width`` wide (the lane kernels; vw = 1: one pixel per item): x items =
        ceil(width / vw), then ``rest`` (rows, then channels or samples). Every kernel returns
        for items past the image, so the grid may be padded to whole groups.

        GPU-type devices (a ``group`` in the shape): groups of the shape's (x, y) items, the
        rows per group halved while the launch has fewer groups than the device has compute
        units (a small image still spreads over the device), the grid padded to whole groups.

        On CPU devices the groups are VEC_GROUP items along x (the grid padded to a multiple;
        the kernels return past the row's end): PoCL otherwise chose groups as large as the grid
        (24 x 120 was seen) and kept each item's private lane arrays for all of them on its
        worker's stack, which overflowed (a segfault). The lanes are the vectorisation there, so
        small groups cost nothing (stage 4, 1920x540: 0.86 s driver's choice, 0.84 s groups of 4).
        Their 1-lane builds (vw = 1) take items_ndrange's groups."""
        gx = (width + vw - 1) // vw
        rest = tuple(int(r) for r in rest)
        group = self.shape.group
        if group is None:
            if vw == 1:
                return self.items_ndrange(gx, *rest)
            gx = (gx + VEC_GROUP - 1) // VEC_GROUP * VEC_GROUP
            return (gx,) + rest, (VEC_GROUP,) + (1,) * len(rest)
        lx = max(1, min(group[0], _pow2_at_least(gx)))
        ly = max(1, min(group[1], _pow2_at_least(rest[0]))) if rest else 1
        cu = max(1, int(self.info.compute_units))
        n_other = 1
        for r in rest[1:]:
            n_other *= r

        def groups(ly_):
            return -(-gx // lx) * (-(-rest[0] // ly_) if rest else 1) * n_other
        while ly > 1 and groups(ly) < cu:
            ly //= 2
        glob = ((gx + lx - 1) // lx * lx,)
        local = (lx,)
        if rest:
            glob += ((rest[0] + ly - 1) // ly * ly,) + rest[1:]
            local += (ly,) + (1,) * (len(rest) - 1)
        return glob, local

    def lanes_rows(self, width: int, vw: int, y0: int, y1: int):
        """(global, local, offset) of a lane kernel over rows y0 .. y1 - 1 only (one z): on CPU
        devices exactly those rows; GPU-type devices pad the rows to whole groups, so there
        only the whole frame's rows (y0 = 0, the kernels returning past the image) qualify."""
        if self.shape.group is not None and y0 != 0:
            raise ValueError("a launch over a strip of rows needs a CPU device")
        glob, local = self.lanes_ndrange(width, vw, y1 - y0, 1)
        return glob, local, (0, y0, 0)

    def program(self, name: str, defines: dict[str, object] | None = None) -> "cl.Program":
        """Build (once per device and options) the kernel file ``name`` from ``kernels/``.

        ``defines`` become ``-D`` options, after ``build_options``. pyopencl's binary cache, kept in our cache folder,
        makes a second process skip the compile; for drivers with their own source-build cache
        (PoCL, in ``POCL_CACHE_DIR``) pyopencl defers to that one.
        """
        opts = tuple(f"-D{k}={v}" for k, v in sorted((defines or {}).items()))
        key = (name, opts)
        with self._lock:
            prog = self._programs.get(key)
            if prog is not None:
                return prog
            src = (inline_includes(self.sources[name]) if name in self.sources
                   else load_source(name))
            try:
                prog = cl.Program(self.context, src).build(
                    options=list(opts) + list(self.build_options), cache_dir=str(cache_dir()))
            except cl.RuntimeError as exc:  # build failures carry the log
                raise DeviceError(f"building {name} {' '.join(opts)} for {self.info.name} "
                                  f"failed:\n{exc}") from exc
            self._programs[key] = prog
            self.builds += 1
            return prog

    def kernel(self, program: "cl.Program", name: str) -> "cl.Kernel":
        """Kernel ``name`` of ``program``, made once per thread and reused: a new cl.Kernel per
        launch costs pyopencl's invoker lookup (an SQLite read) and the driver's kernel setup,
        milliseconds a frame at small sizes (issue 31). Callers set every argument each launch."""
        if not self.reuse_kernels:
            return cl.Kernel(program, name)
        cache = getattr(self._kernels, "by_program", None)
        if cache is None:
            cache = self._kernels.by_program = {}
        key = (id(program), name)
        hit = cache.get(key)
        if hit is None or hit[0] is not program:  # the program kept: its id is not reused
            hit = cache[key] = (program, cl.Kernel(program, name))
        return hit[1]

    # Small helpers for host code that reads top to bottom: upload, allocate, read back.
    def to_device(self, array: np.ndarray) -> "cl.Buffer":
        a = np.ascontiguousarray(array)
        mf = cl.mem_flags
        return cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a) if a.nbytes \
            else cl.Buffer(self.context, mf.READ_WRITE, 4)

    # Transfers into part of a buffer. Natively the OpenCL calls; with kernel_transfers (Oclgrind)
    # copies and fills are kernel stores from a whole-buffer staging upload (kernels/transfer.cl).
    def write(self, buf: "cl.Buffer", array: np.ndarray, offset: int = 0) -> None:
        """Upload ``array`` into ``buf`` at byte ``offset``."""
        a = np.ascontiguousarray(array)
        if not a.nbytes:
            return
        if not self.kernel_transfers or (offset == 0 and a.nbytes == buf.size):
            cl.enqueue_copy(self.queue, buf, a, dst_offset=int(offset))
            return
        self.copy(buf, self.to_device(a), int(offset), 0, a.nbytes)

    def copy(self, dst: "cl.Buffer", src: "cl.Buffer", dst_offset: int = 0, src_offset: int = 0,
             nbytes: int | None = None) -> None:
        """Device-to-device copy of ``nbytes`` (default: all of ``src`` after ``src_offset``)."""
        n = int(src.size - src_offset if nbytes is None else nbytes)
        if n <= 0:
            return
        if not self.kernel_transfers:
            cl.enqueue_copy(self.queue, dst, src, dst_offset=int(dst_offset),
                            src_offset=int(src_offset), byte_count=n)
            return
        if dst_offset % 4 == 0 and src_offset % 4 == 0 and n % 4 == 0:
            k, unit = self._transfer_kernel("copy_words"), 4
        else:
            k, unit = self._transfer_kernel("copy_bytes"), 1
        cnt = n // unit
        k(self.queue, (cnt,), None, dst, np.uint64(dst_offset // unit), src,
          np.uint64(src_offset // unit), np.uint64(cnt))

    def fill(self, buf: "cl.Buffer", value, offset: int = 0, nbytes: int | None = None,
             wait_for=None) -> None:
        """Fill ``nbytes`` (default: the rest of the buffer) from byte ``offset`` with the numpy
        scalar ``value`` (its bytes repeated)."""
        pattern = np.asarray(value)
        n = int(buf.size - offset if nbytes is None else nbytes)
        if n <= 0:
            return
        if not self.kernel_transfers:
            cl.enqueue_fill_buffer(self.queue, buf, pattern, int(offset), n, wait_for=wait_for)
            return
        raw = pattern.tobytes()
        if len(raw) not in (1, 2, 4) or n % len(raw) or offset % len(raw):
            raise ValueError(f"fill pattern of {len(raw)} bytes at {offset}+{n}")
        word = int.from_bytes(raw * (4 // len(raw)), "little")
        if offset % 4 == 0 and n % 4 == 0:
            self._transfer_kernel("fill_words")(self.queue, (n // 4,), None, buf, np.uint64(offset // 4),
                            np.uint64(n // 4), np.uint32(word), wait_for=wait_for)
        else:
            self._transfer_kernel("fill_bytes")(self.queue, (n,), None, buf, np.uint64(offset), np.uint64(n),
                            np.uint32(word), np.uint32(4), wait_for=wait_for)

    def _transfer_kernel(self, name: str) -> "cl.Kernel":
        with self._lock:
            k = self._transfer_kernels.get(name)
        if k is None:
            k = cl.Kernel(self.program("transfer.cl"), name)
            with self._lock:
                self._transfer_kernels[name] = k
        return k

    def empty(self, nbytes: int) -> "cl.Buffer":
        return cl.Buffer(self.context, cl.mem_flags.READ_WRITE, max(int(nbytes), 4))

    def read(self, buf: "cl.Buffer", shape, dtype=np.float32, offset: int = 0) -> np.ndarray:
        """``shape`` of ``dtype`` from ``buf``, starting ``offset`` bytes in."""
        out = np.empty(shape, dtype)
        if out.nbytes:
            cl.enqueue_copy(self.queue, out, buf, src_offset=offset)
        return out


def _pow2_at_least(n: int) -> int:
    p = 1
    while p < n:
        p *= 2
    return p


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
