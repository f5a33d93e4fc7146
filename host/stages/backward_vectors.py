"""Stage 1 on the device: backward vectors from forward vectors (kernels/backward_vectors.cl).

Deterministic: the point cloud is binned by a counting sort (int atomics only) and every bin is
then sorted by source pixel index, so the weighted sums run in an order fixed by the data;
two runs give bit-identical output. Semantics: see quieten.reference.backward_vectors.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import numpy as np
import pyopencl as cl

from quieten.device import Device
from quieten.stages.identifier import MODE_DEFINE as _MODE_DEFINE
from quieten.stages.identifier import mask_prefill as _mask_fill
from quieten.stages.identifier import or_placeholder as _or
from quieten.stages import Needs, motion_rows


@dataclass(frozen=True)
class BackwardOptions:
    # Franke-Nielson radius R in pixels. Measured on both Cycles shots (scripts/
    # backward_vector_error.py): R = 0.5 leaves 13-15 % of truly visible pixels as holes, 0.75
    # 0.4-0.6 %, 1.0 0.14-0.16 %; beyond 1 the holes barely shrink while more disoccluded pixels
    # get filled (fast_object 40 % -> 49 % at 1.5) and the mean end-point error barely moves.
    radius: float = 1.0
    ident_mode: str = "distance"    # 'distance' (Pref/P) or 'exact' (integer ids); ignored without ident
    ident_threshold: float = 0.01   # absolute part of the threshold, identifier units (Pref: scene units)
    # plus this many pixel footprints of the target pixel: an absolute 1 cm alone (half-float
    # Pref, footprints above 1 cm) leaves 48-62 % of truly visible pixels invalid; + 1 footprint 0.1-0.2 %
    ident_relative: float = 1.0
    max_motion: float = 1.0e5       # |F| component above this (pixels) counts as garbage, not scattered

    @classmethod
    def coerce(cls, options) -> "BackwardOptions":
        if options is None:
            return cls()
        if isinstance(options, cls):
            return options
        return cls(**dict(options))


def margin(radius: float) -> int:
    """Bin-grid margin: a point within R of an image pixel has its nearest bin this close."""
    return int(math.floor(radius + 0.5))


class BackwardVectors:
    def __init__(self, device: Device, options=None):
        self.device = device
        self.options = BackwardOptions.coerce(options)
        if not (0.0 < self.options.radius <= 16.0):
            raise ValueError(f"radius must be in (0, 16] pixels, got {self.options.radius}")
        if self.options.ident_mode not in ("distance", "exact"):
            raise ValueError(f"ident_mode must be 'distance' or 'exact', not {self.options.ident_mode!r}")
        self._dummy = device.empty(4)
        self._scratch_shape = None

    def _program(self, has_ident: bool):
        mode = self.options.ident_mode if has_ident else "none"
        return self.device.program("backward_vectors.cl", {"IDENT_MODE": _MODE_DEFINE[mode]})

    def _scratch(self, H: int, W: int):
        """Per-size work buffers, allocated once and reused while the size stays the same."""
        if self._scratch_shape != (H, W):
            M = margin(self.options.radius)
            GW, GH = W + 2 * M, H + 2 * M
            e = self.device.empty
            self._bufs = dict(counts=e(GW * GH * 4), cursor=e(GW * GH * 4), offsets=e(GW * GH * 4),
                              row_total=e(GH * 4), row_base=e(GH * 4), pt_bin=e(H * W * 4),
                              entries=e(H * W * 4))
            self._scratch_shape = (H, W)
        return self._bufs

    @staticmethod
    def needs(plan, motion_y: float = 0.0) -> Needs:
        """Whole-frame copies in and out (vectors, masks, identifiers) and the sort's scratch;
        its scatter reaches the largest motion plus its radius."""
        return Needs(2 * 8 + 2 + 8 * max(plan.id_channels, 1) + 48, motion_rows(plan, motion_y) + 2)

    def enqueue(self, forward_prev, ident_prev, ident_cur, backward, valid, *, H: int, W: int,
                CI: int = 0, forward_valid_prev=None, wait_for=None):
        """Launch the six kernels; returns the last event.

        forward_prev: (2,H,W) float32 (F of frame t-1); ident_prev/ident_cur: (CI,H,W) float32,
        both or neither (None = no identifier test); forward_valid_prev: (H,W) uint8 or None.
        Writes backward (2,H,W) float32 (0 where invalid) and valid (H,W) uint8; every element
        is written. The queue is in order, so the kernels chain without explicit events.
        """
        if (ident_prev is None) != (ident_cur is None):
            raise ValueError("give both identifiers (previous and current frame) or neither")
        o = self.options
        q, nd = self.device.queue, self.device.items_ndrange
        M = margin(o.radius)
        GW, GH = W + 2 * M, H + 2 * M
        N = H * W
        b = self._scratch(H, W)
        prog = self._program(ident_prev is not None)
        d = self._dummy
        zero = np.int32(0)
        self.device.fill(b["counts"], zero, 0, GW * GH * 4,  # Device.fill: tracked on Oclgrind
                         wait_for=wait_for)
        self.device.fill(b["cursor"], zero, 0, GW * GH * 4)
        k = self.device.kernel(prog, "bv_count")
        k.set_args(forward_prev, _or(forward_valid_prev, d), np.int32(forward_valid_prev is not None),
                   np.int32(H), np.int32(W), np.int32(M), np.float32(o.max_motion),
                   b["counts"], b["pt_bin"])
        cl.enqueue_nd_range_kernel(q, k, *nd(N))
        k = self.device.kernel(prog, "bv_scan_rows")
        k.set_args(b["counts"], b["offsets"], b["row_total"], np.int32(GW), np.int32(GH))
        cl.enqueue_nd_range_kernel(q, k, *nd(GH))
        k = self.device.kernel(prog, "bv_scan_total")
        k.set_args(b["row_total"], b["row_base"], np.int32(GH))
        cl.enqueue_nd_range_kernel(q, k, *nd(1))
        k = self.device.kernel(prog, "bv_fill")
        k.set_args(b["pt_bin"], b["offsets"], b["row_base"], b["cursor"], b["entries"],
                   np.int32(GW), np.int32(N))
        cl.enqueue_nd_range_kernel(q, k, *nd(N))
        k = self.device.kernel(prog, "bv_sort")
        k.set_args(b["counts"], b["offsets"], b["row_base"], b["entries"], np.int32(GW), np.int32(GH))
        cl.enqueue_nd_range_kernel(q, k, *nd(GW, GH))
        k = self.device.kernel(prog, "bv_gather")
        k.set_args(forward_prev, _or(ident_prev, d), _or(ident_cur, d), b["counts"], b["offsets"],
                   b["row_base"], b["entries"], backward, valid, np.int32(H), np.int32(W),
                   np.int32(M), np.int32(max(CI, 1)), np.float32(o.radius),
                   np.float32(o.ident_threshold), np.float32(o.ident_relative))
        return cl.enqueue_nd_range_kernel(q, k, *nd(W, H))

    def run(self, forward_prev, ident_prev=None, ident_cur=None, *, forward_valid_prev=None,
            prefill: float | None = None):
        """numpy in, numpy out (tests): same arguments as quieten.reference.backward_vectors."""
        dev = self.device
        fwd = np.ascontiguousarray(forward_prev, np.float32)
        _, H, W = fwd.shape
        CI = 0 if ident_prev is None else ident_prev.shape[0]

        def up(a, dtype):
            return None if a is None else dev.to_device(np.ascontiguousarray(a, dtype))

        backward = dev.empty(2 * H * W * 4)
        valid = dev.empty(H * W)
        if prefill is not None:
            cl.enqueue_copy(dev.queue, backward, np.full(2 * H * W, prefill, np.float32))
            cl.enqueue_copy(dev.queue, valid, np.full(H * W, _mask_fill(prefill), np.uint8))
        self.enqueue(dev.to_device(fwd), up(ident_prev, np.float32), up(ident_cur, np.float32),
                     backward, valid, H=H, W=W, CI=CI,
                     forward_valid_prev=up(forward_valid_prev, np.uint8))
        return dev.read(backward, (2, H, W)), dev.read(valid, (H, W), np.uint8)

    def reference_kwargs(self) -> dict:
        """The options as keyword arguments of quieten.reference.backward_vectors."""
        return asdict(self.options)
