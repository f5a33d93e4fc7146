"""The device side of a shot: the ring of 2r+1 frame slots (``FrameRing``, ``SlotView``) and the
memory and band arithmetic the planner sums from the ring and the stages' declared needs
(``device_bytes``, ``largest_buffer``, ``band_halo``, ``band_layout``), with the run's whole
memory budget (``MemoryBudget``, ``fit_memory``: issue 28)."""
from __future__ import annotations

import ctypes
import dataclasses
import os
import re
import tracemalloc
from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from quieten.device import Device
from quieten.errors import BadInputError
from quieten.shot.inputs import FrameInputs
from quieten.shot.plan import Plan
from quieten.stages.stage_set import bytes_per_pixel, halo_rows


def device_bytes(plan: Plan, rows: int | None = None) -> int:
    """Device memory a shot needs for frames of ``rows`` rows (default: whole frames): the
    ring of 2r+1 frames and what every stage declares (quieten.stages.Needs)."""
    px = (plan.height if rows is None else rows) * plan.width
    return px * (FrameRing.bytes_per_pixel(plan) + bytes_per_pixel(plan))


def largest_buffer(plan: Plan, rows: int | None = None) -> int:
    px = (plan.height if rows is None else rows) * plan.width
    s = 2 * plan.radius + 1
    return max(max(s, 2 * p.settings.radius + 1) * len(p.channels) * 4 * px for p in plan.passes)


def return_freed_memory() -> None:
    """Have glibc give every freed buffer of 1 MiB or more back to the system at once (its
    default threshold grows to 32 MiB, keeping freed frame-sized arrays resident), so that
    the process's peak is the MemoryBudget's and not the allocator's; a no-op elsewhere."""
    try:
        ctypes.CDLL("libc.so.6").mallopt(-3, 2 ** 20)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


def _status_bytes(field: str) -> int:
    """A figure of /proc/self/status in bytes (0 where /proc is absent)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def resident_bytes() -> int:
    """This process's resident memory now (VmRSS; 0 where /proc is absent)."""
    return _status_bytes("VmRSS")


def peak_resident_bytes() -> int:
    """This process's peak resident memory so far (VmHWM; 0 where /proc is absent)."""
    return _status_bytes("VmHWM")


def allocation_peak(make):
    """(make(), the most bytes Python's allocator, numpy's arrays included, held at once for it
    beyond what it held before): a frame's planes peak at about twice their final size while
    they are made (float64 checks, casts), and that peak, not the planes kept, is resident.
    tracemalloc runs for this call only (an outer trace stays on, its peak reset)."""
    started = not tracemalloc.is_tracing()
    if started:
        tracemalloc.start(1)
    try:
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        result = make()
        return result, max(tracemalloc.get_traced_memory()[1] - before, 0)
    finally:
        if started:
            tracemalloc.stop()


# What the OpenCL runtime adds to the process after the baseline is taken (the programs loaded
# and their first launches: PoCL's compiled work-group functions mapped, its threads' buffers):
# about 19 MiB on PoCL 3.1 at 320x180 and 960x540 alike (VmRSS at each step), with a margin
RUNTIME_GROWTH = 32 * 2 ** 20

# A band's planes at their peak, in frames' planes of its rows: the frame's band being made, the
# float64 temporaries of its vectors' checks (quieten.motion.validity) and the one uploaded
BAND_PLANE_COPIES = 3


@dataclass
class MemoryBudget:
    """Every buffer of a run, counted so that the logged peak bounds the measured one (issue 28):
    the process's baseline (Python, OpenCL) and what the runtime adds after it (the programs
    loaded: RUNTIME_GROWTH), each decoded frame in flight (the whole file as read), each
    frame's float32 planes while they live on the host, the one being made at its peak
    (``making``; from the read until the ring holds them, or until its whole-frame statistics
    are taken for bands; then each band's rows of the window's frames, made from the decoded
    images), the output (the denoised planes and their stored copy) and the device ring and
    scratch, which are host memory too where the device's memory is the host's (``unified``)."""
    baseline: int
    decoded: int          # one frame's file, decoded
    planes: int           # one frame's float32 planes (FrameInputs.plane_bytes)
    output: int           # the denoised planes of one frame and their stored copy
    device_row: int       # device bytes per row of a band (ring + scratch)
    height: int
    size: int             # frames of the window (2r+1)
    unified: bool
    reads: int = 1 << 30  # frames the run reads: no more than these are ever in flight
    rows: int = 0
    prefetch: int = 0     # decoded frames read ahead
    pending: int = 0      # written frames waiting on the writer
    neighbour: int = 0    # files decoded beside the run's: a neighbour read for its camera
    making: int = 0       # one frame's planes at their peak while made (allocation_peak)
    runtime: int = RUNTIME_GROWTH  # the OpenCL runtime's growth after the baseline

    @property
    def banded(self) -> bool:
        return self.rows < self.height

    def host(self, rows: int | None = None, prefetch: int | None = None,
             pending: int | None = None) -> int:
        rows = self.rows if rows is None else rows
        p = self.prefetch if prefetch is None else prefetch
        w = self.pending if pending is None else pending
        made = (self.held(p) - 1) * self.planes + max(self.making, self.planes)  # one made
        band = self.band_bytes * rows // self.height if rows < self.height else 0
        # a band's buffers beside the frame's denoised planes being put together (the last
        # frame's are the output's); the encoder's copy of the frame being written
        banding, writing = band + (self.output if band else 0), self.decoded
        # without overlap a frame is made, then denoised, then written, each waiting for the
        # last (quieten.shot.run): their own buffers never coincide
        moment = (max(made, banding, writing) if p == 0 and w == 0
                  else made + banding + writing)
        return (self.baseline + self.runtime + (self.in_flight(p, w) + self.neighbour)
                * self.decoded + moment + self.output)

    @property
    def band_bytes(self) -> int:
        """Host bytes of a band of the frame's whole height: one frame's planes of its rows (a
        frame's band is uploaded, blocking, before the next frame's is made) with the
        temporaries of making them (BAND_PLANE_COPIES), and its results."""
        return BAND_PLANE_COPIES * self.planes + self.output

    def held(self, prefetch: int | None = None) -> int:
        """Frames whose whole-frame planes are on the host at once: the one being read and those
        read ahead (whole frames drop them once the ring holds them; bands once the frame's
        statistics are taken, each band making its rows from the decoded image)."""
        p = self.prefetch if prefetch is None else prefetch
        return min(p + 1, self.reads)

    def in_flight(self, prefetch: int | None = None, pending: int | None = None) -> int:
        """Decoded frames held at once: the window's, those read ahead, those being written."""
        p = self.prefetch if prefetch is None else prefetch
        w = self.pending if pending is None else pending
        return min(self.size + p + w, self.reads)

    def device(self, rows: int | None = None) -> int:
        return self.device_row * (self.rows if rows is None else rows)

    def peak(self, rows: int | None = None, prefetch: int | None = None,
             pending: int | None = None) -> int:
        """The process's peak resident memory (host, plus the device where it is host memory)."""
        return self.host(rows, prefetch, pending) + (self.device(rows) if self.unified else 0)

    def describe(self) -> str:
        mib = 2 ** 20
        parts = (f"baseline {self.baseline / mib:.0f} MiB + the runtime's growth "
                 f"{self.runtime / mib:.0f} MiB, {self.in_flight()} decoded frames (+ the "
                 "encoder's copy"
                 + (", + a neighbour read for its camera" if self.neighbour else "") + ") of "
                 f"{self.decoded / mib:.1f} MiB, float32 "
                 "planes of "
                 f"{self.held()}"
                 " frames of "
                 f"{self.planes / mib:.1f} MiB ({max(self.making, self.planes) / mib:.1f} MiB "
                 f"while made), output {self.output / mib:.1f} MiB"
                 + ("; made, denoised and written in turn, the largest step counted"
                    if not (self.prefetch or self.pending) else ""))
        if self.unified:
            return (f"memory bound: peak {self.peak() / mib:.1f} MiB resident ({parts}, device "
                    f"ring and scratch {self.device() / mib:.1f} MiB: the device's memory is "
                    "the host's)")
        return (f"memory bound: peak {self.host() / mib:.1f} MiB resident on the host ({parts}); "
                f"device memory bound {self.device() / mib:.1f} MiB")


def peak_against_bound(budget: MemoryBudget, peak_before: int) -> tuple[bool, str] | None:
    """(exceeded, a line): the run's measured peak (VmHWM) against the bound it logged, so a
    farm sees a job's real figure in its log; None where that says nothing: no /proc, or the
    process had peaked above the bound before the run began (a caller's own memory)."""
    bound, peak, mib = (budget.peak() if budget.unified else budget.host()), \
        peak_resident_bytes(), 2 ** 20
    if not peak or peak_before >= bound:
        return None
    if peak > bound:
        return True, (f"peak resident {peak / mib:.1f} MiB (VmHWM) exceeded the logged memory "
                      f"bound {bound / mib:.1f} MiB, by what it does not count (a cold kernel "
                      "cache's compile, about 175 MiB; --finish oidn; docs/farm.md)")
    return False, (f"peak resident {peak / mib:.1f} MiB (VmHWM), {peak / bound:.3f} of the "
                   "memory bound")


# MemoryBudget.describe's figure, read back by the scripts and tests that check it against a peak
BOUND_RE = re.compile(r"memory bound: peak ([\d.]+) MiB")


def logged_bound(log_text: str) -> float | None:
    """The peak (bytes) the first ``memory bound:`` line of ``log_text`` states, or None."""
    m = BOUND_RE.search(log_text)
    return float(m.group(1)) * 2 ** 20 if m else None


# Without --max-memory, a run whose device memory is the host's keeps its peak to this share of
# the machine's RAM (fewer frames in flight, then bands: the same bytes); a farm host runs
# several jobs, and whole 4K frames on a CPU device would take 8 GiB (5dd71a4:docs/benchmarks.md)
DEFAULT_RAM_SHARE = 0.25


def physical_memory() -> int:
    """The machine's RAM in bytes (0 where the system does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def default_memory_cap(unified: bool) -> int | None:
    """The process's cap when --max-memory is not given: DEFAULT_RAM_SHARE of the RAM where the
    device's memory is the host's, else none (a GPU's buffers are its own)."""
    ram = physical_memory()
    return int(DEFAULT_RAM_SHARE * ram) if unified and ram else None


# The share of --max-memory the counted buffers may fill: what the budget does not see (the
# allocator, small buffers, the encoder's chunks) measured at up to 3 % of the peak
CAP_HEADROOM = 0.95


def fit_memory(budget: MemoryBudget, cap: int | None, device_cap: int, overlap: bool,
               min_rows: int) -> MemoryBudget:
    """The budget's frames in flight and band rows: whole frames with reads and writes
    overlapped when they fit, else without overlap, else bands as tall as ``cap`` (the whole
    process, --max-memory) and ``device_cap`` (the device buffers) allow. ``BadInputError``
    when even ``min_rows`` rows without overlap exceed the cap, decided before any allocation."""
    h = budget.height
    cap = None if cap is None else int(cap * CAP_HEADROOM)
    flights = ([(2, 2)] if overlap else []) + [(0, 0)]
    if cap is None:
        flights = flights[:1]
    for p, w in flights:
        if budget.device(h) <= device_cap and (cap is None or budget.peak(h, p, w) <= cap):
            return dataclasses.replace(budget, rows=h, prefetch=p, pending=w)
    p, w = flights[-1]
    rows = min(device_cap // max(budget.device_row, 1), h)
    if cap is not None:  # the tallest band that fits: below whole frames the peak grows with rows
        fits = budget.peak if budget.unified else budget.host
        low, high = 0, rows
        while low < high:
            mid = (low + high + 1) // 2
            low, high = (mid, high) if fits(mid, p, w) <= cap else (low, mid - 1)
        rows = low
    if rows < min_rows:
        need = dataclasses.replace(budget, rows=min(min_rows, h), prefetch=p, pending=w)
        what = (f"--max-memory {cap / CAP_HEADROOM / 2 ** 20:.1f} MiB" if cap is not None and
                (need.peak() > cap if budget.unified else need.host() > cap)
                else f"device memory limit {device_cap / 2 ** 20:.1f} MiB")
        raise BadInputError(f"{what} is too small for this shot: bands of {min_rows} rows need "
                            f"{need.describe()}")
    return dataclasses.replace(budget, rows=rows, prefetch=p, pending=w)


def band_halo(plan: Plan, max_motion_y: float) -> int:
    """Rows a band needs beyond the rows it owns so that they come out exactly as in a whole
    frame: the stages' reaches (quieten.stages.stage_set.halo_rows), with three rows to spare."""
    return halo_rows(plan, max_motion_y) + 3


def band_layout(height: int, rows: int, halo: int) -> list[tuple[int, int, int]]:
    """Bands of ``rows`` rows covering ``height``: (first row, first owned row, end owned row).

    A row is owned by a band when it is at least ``halo`` rows from the band's cut edges (the
    image's own edges need no halo). Rows owned by two bands come out identical in both."""
    if rows >= height:
        return [(0, 0, height)]
    step = rows - 2 * halo
    if step < 1:
        raise ValueError("band too small for its halo")
    bands, y = [], 0
    while True:
        start = min(max(y - halo, 0), height - rows)
        own0 = 0 if start == 0 else start + halo
        own1 = height if start + rows == height else start + rows - halo
        bands.append((start, own0, own1))
        if own1 >= height:
            return bands
        y = own1


# -------------------------------------------------------------------------------- device ring
@dataclass(frozen=True)
class SlotView:
    """One frame's slot of a ring buffer: where it lies and what it holds."""
    buffer: "cl.Buffer"
    offset: int
    nbytes: int
    shape: tuple
    dtype: type


class FrameRing:
    """2r+1 frame slots on the device, allocated once; a frame is uploaded when it enters."""

    def __init__(self, device: Device, plan: Plan):
        self.device, self.plan = device, plan
        self.size = 2 * plan.radius + 1
        h, w, s = plan.height, plan.width, self.size
        px = h * w
        self.values = {p.name: device.empty(s * len(p.channels) * px * 4) for p in plan.passes}
        self.ident = device.empty(s * plan.id_channels * px * 4) if plan.reject else None
        # stage 4's guides: (s, G, H, W), read at the centre frame's slot (quieten.stages.stage_set)
        self.guides = device.empty(s * plan.guide_channels * px * 4) if plan.guide_ring else None
        self.guide_scale = None  # per written frame, from its own window (Window.choose)
        # stage 2b's seen-through share (s, H, W), read at the centre frame's slot
        self.seen = device.empty(s * px * 4) if plan.seen_through else None
        vectors = plan.gather
        self.forward = device.empty(s * 2 * px * 4) if vectors else None
        self.forward_valid = device.empty(s * px) if vectors else None
        self.backward = device.empty(s * 2 * px * 4) if vectors else None
        self.backward_valid = device.empty(s * px) if vectors else None
        if vectors and not plan.trace:  # rejection on a static shot: zero motion, all valid
            for buf, pattern in ((self.forward, np.float32(0)), (self.backward, np.float32(0)),
                                 (self.forward_valid, np.uint8(1)),
                                 (self.backward_valid, np.uint8(1))):
                device.fill(buf, pattern)
        self.slot_of: dict[int, int] = {}
        self.free = list(range(s))

    @staticmethod
    def bytes_per_pixel(plan: Plan) -> int:
        """Per pixel of a frame: every slot's passes, identifier, guides and vectors."""
        per_frame = sum(4 * len(p.channels) for p in plan.passes)
        per_frame += 4 * plan.id_channels if plan.reject else 0
        per_frame += 4 * plan.guide_channels if plan.guide_ring else 0
        per_frame += 4 if plan.seen_through else 0
        per_frame += 2 * (8 + 1) if plan.gather else 0   # forward and backward, with masks
        return (2 * plan.radius + 1) * per_frame

    def nbytes(self) -> int:
        bufs = list(self.values.values()) + [self.ident, self.forward, self.forward_valid,
                                             self.backward, self.backward_valid, self.seen]
        return sum(b.size for b in bufs if b is not None)

    def reset(self) -> None:
        self.slot_of.clear()
        self.free = list(range(self.size))

    def evict_before(self, first_needed: int) -> None:
        for f in [f for f in self.slot_of if f < first_needed]:
            self.free.append(self.slot_of.pop(f))

    def view(self, name: str, slot: int, pass_name: str | None = None) -> "SlotView":
        """Frame slot ``slot`` of the ring buffer ``name`` (values of ``pass_name``, ident,
        guides, seen, forward, forward_valid, backward, backward_valid), shaped."""
        h, w, plan = self.plan.height, self.plan.width, self.plan
        planes = {"ident": plan.id_channels, "guides": plan.guide_channels, "forward": 2,
                  "backward": 2, "forward_valid": 0, "backward_valid": 0, "seen": 0}
        if name == "values":
            buf = self.values[pass_name]
            shape = (len(next(p.channels for p in plan.passes if p.name == pass_name)), h, w)
        else:
            buf = getattr(self, name)
            shape = (planes[name], h, w) if planes[name] else (h, w)
        dtype = np.uint8 if name.endswith("_valid") else np.float32
        nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
        return SlotView(buf, slot * nbytes, nbytes, shape, dtype)

    def _upload(self, view: "SlotView", array: np.ndarray) -> None:
        a = np.ascontiguousarray(array, view.dtype)
        if a.shape != view.shape:
            raise ValueError(f"frame of shape {a.shape} for a ring slot of {view.shape}")
        self.device.write(view.buffer, a, view.offset)  # Device.write: tracked on Oclgrind too

    def insert(self, fi: FrameInputs) -> int:
        if not self.free:
            raise RuntimeError("frame ring overflow (a scheduling bug)")
        slot = self.free.pop(0)
        self.slot_of[fi.frame] = slot
        for name, arr in fi.passes.items():
            self._upload(self.view("values", slot, name), arr)
        if self.ident is not None:
            self._upload(self.view("ident", slot), fi.ident)
        if self.guides is not None:
            self._upload(self.view("guides", slot), fi.guides)
        if self.seen is not None:
            self._upload(self.view("seen", slot), fi.seen)
        if self.plan.trace:
            self._upload(self.view("forward", slot), fi.forward)
            self._upload(self.view("forward_valid", slot), fi.forward_valid)
            if fi.backward is not None:
                self._upload(self.view("backward", slot), fi.backward)
                self._upload(self.view("backward_valid", slot), fi.backward_valid)
        return slot

    def slots(self, frame: int, radius: int, step: int) -> np.ndarray:
        """Ring slot of each time offset k in -radius..radius (or -1 where there is no frame)."""
        return np.array([self.slot_of.get(frame + k * step, -1) for k in range(-radius, radius + 1)],
                        np.int32)

