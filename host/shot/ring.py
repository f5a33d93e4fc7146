"""The device side of a shot: the ring of 2r+1 frame slots (``FrameRing``, ``SlotView``) and the
memory and band arithmetic the planner sums from the ring and the stages' declared needs
(``device_bytes``, ``largest_buffer``, ``band_halo``, ``band_layout``)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from quieten.device import Device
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
        per_frame += 2 * (8 + 1) if plan.gather else 0   # forward and backward, with masks
        return (2 * plan.radius + 1) * per_frame

    def nbytes(self) -> int:
        bufs = list(self.values.values()) + [self.ident, self.forward, self.forward_valid,
                                             self.backward, self.backward_valid]
        return sum(b.size for b in bufs if b is not None)

    def reset(self) -> None:
        self.slot_of.clear()
        self.free = list(range(self.size))

    def evict_before(self, first_needed: int) -> None:
        for f in [f for f in self.slot_of if f < first_needed]:
            self.free.append(self.slot_of.pop(f))

    def view(self, name: str, slot: int, pass_name: str | None = None) -> "SlotView":
        """Frame slot ``slot`` of the ring buffer ``name`` (values of ``pass_name``, ident,
        guides, forward, forward_valid, backward, backward_valid), shaped."""
        h, w, plan = self.plan.height, self.plan.width, self.plan
        planes = {"ident": plan.id_channels, "guides": plan.guide_channels, "forward": 2,
                  "backward": 2, "forward_valid": 0, "backward_valid": 0}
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

