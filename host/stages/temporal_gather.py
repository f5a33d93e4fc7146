"""Stage 2 on the device: temporal gather with identifier rejection (kernels/temporal_gather.cl).

The pipeline keeps every per-frame input in a ring of NR frames allocated once and passes a small
int32 buffer ``slots`` (length S = 2r+1): ``slots[k + r]`` is the ring slot of time offset k, or
-1 when that frame does not exist. Sliding the window rewrites ``slots`` only. Outputs are in
window order (slot k + r), as docs/architecture.md lays out. Semantics: see
quieten.reference.temporal_gather, which the kernel matches.
"""
from __future__ import annotations

from dataclasses import dataclass, asdict

import numpy as np
import pyopencl as cl

from quieten.device import Device
from quieten.method import HIDDEN_ID_SHARE
from quieten.stages.identifier import MODE_DEFINE as _MODE_DEFINE
from quieten.stages.identifier import mask_prefill as _mask_fill
from quieten.stages.identifier import or_placeholder as _or
from quieten.stages import Needs, motion_rows


@dataclass(frozen=True)
class GatherOptions:
    bilinear: bool = False          # bilinear vector/value/identifier reads instead of nearest
    ident_mode: str = "distance"    # 'distance' (Pref/P) or 'exact' (integer ids); ignored without ident
    ident_threshold: float = 0.01   # absolute part of the threshold, identifier units (Pref: scene units)
    # plus this many pixel footprints (local identifier spread at the source pixel); None picks
    # 0.5 for nearest reads (a nearest read is up to ~0.7 px off, so its Pref is too) and 0 for
    # bilinear (the interpolated Pref is sub-pixel accurate). Measured on the Cycles shots by
    # scripts/backward_vector_error.py --gather: an absolute 1 cm with nearest reads rejects
    # 50-62 % of truly visible samples.
    ident_relative: float | None = None
    # carried steps in a row a chain may take across frames where its point is hidden (its
    # landing's identifier rejected) or its vector invalid; 0 = a chain stops at the first miss
    hidden: int = 0
    # a carried landing's distance bound (None: quieten.method.HIDDEN_ID_SHARE x ident_threshold)
    hidden_threshold: float | None = None

    def __post_init__(self):
        if self.ident_relative is None:
            object.__setattr__(self, "ident_relative", 0.0 if self.bilinear else 0.5)
        if self.hidden_threshold is None:
            object.__setattr__(self, "hidden_threshold", HIDDEN_ID_SHARE * self.ident_threshold)
        if not float(self.hidden_threshold) >= 0.0:   # NaN too
            raise ValueError(f"hidden_threshold must be >= 0, not {self.hidden_threshold!r}")
        if not (isinstance(self.hidden, int) and self.hidden >= 0):
            raise ValueError(f"hidden must be an int >= 0, not {self.hidden!r}")

    @classmethod
    def coerce(cls, options) -> "GatherOptions":
        if options is None:
            return cls()
        if isinstance(options, cls):
            return options
        return cls(**dict(options))


class TemporalGather:
    """``TemporalGather(device, options=None, vector_width=None)``.

    ``vector_width`` (1, 2, 4, 8 or 16; None: the device's shape, quieten.device): each
    work-item follows the chains of that many x-adjacent pixels as lanes (-DVW, kernels/lanes.h;
    1 builds the same body as a scalar kernel). Every width gives the same bits
    (tests/test_temporal_gather.py).
    """

    def __init__(self, device: Device, options=None, vector_width: int | None = None):
        self.device = device
        self.options = GatherOptions.coerce(options)
        vw = device.shape.vector_width if vector_width is None else int(vector_width)
        if vw not in (1, 2, 4, 8, 16):
            raise ValueError(f"vector_width must be 1, 2, 4, 8 or 16, not {vector_width}")
        self.vector_width = vw
        if self.options.ident_mode not in ("distance", "exact"):
            raise ValueError(f"ident_mode must be 'distance' or 'exact', not {self.options.ident_mode!r}")
        self._dummy = device.empty(4)

    def _kernel(self, has_ident: bool):
        mode = self.options.ident_mode if has_ident else "none"
        prog = self.device.program("temporal_gather.cl", {
            "BILINEAR": int(bool(self.options.bilinear)), "IDENT_MODE": _MODE_DEFINE[mode],
            "VW": self.vector_width})
        return self.device.kernel(prog, "temporal_gather")

    @staticmethod
    def needs(plan, p, motion_y: float = 0.0) -> Needs:
        """The pass's gathered window (samples (S,C) float32, valid (S) bytes) and the rows its
        traced paths cross: r steps of the largest motion, plus a bilinear tap."""
        S, C = 2 * p.settings.radius + 1, len(p.channels)
        return Needs(S * C * 4 + S, plan.radius * (motion_rows(plan, motion_y) + 2))

    def enqueue(self, values, slots, forward, forward_valid, backward, backward_valid, ident,
                samples, valid, *, S: int, C: int, H: int, W: int, CI: int = 0, score=None,
                wait_for=None):
        """Launch the gather; returns the event.

        values: ring (NR,C,H,W) float32; slots: (S,) int32; forward/backward: rings (NR,2,H,W)
        float32 or None (that direction unavailable); forward_valid/backward_valid: rings
        (NR,H,W) uint8 or None (all valid); ident: ring (NR,CI,H,W) float32 or None (no
        rejection). Writes samples (S,C,H,W) float32, valid (S,H,W) uint8 and, when given,
        score (S,H,W) float32 (identifier distance of accepted samples). Every output element
        is written, so the buffers need no clearing.
        """
        if S < 1 or S % 2 != 1:
            raise ValueError(f"window size S must be odd, got {S}")
        d = self._dummy
        k = self._kernel(ident is not None)
        k.set_args(values, slots, _or(forward, d), _or(forward_valid, d), _or(backward, d),
                   _or(backward_valid, d), _or(ident, d), samples, valid, _or(score, d),
                   np.int32(H), np.int32(W), np.int32(C), np.int32(max(CI, 1)), np.int32((S - 1) // 2),
                   np.int32(forward is not None), np.int32(forward_valid is not None),
                   np.int32(backward is not None), np.int32(backward_valid is not None),
                   np.int32(score is not None), np.float32(self.options.ident_threshold),
                   np.float32(self.options.ident_relative), np.int32(self.options.hidden),
                   np.float32(self.options.hidden_threshold))
        glob, local = self.device.lanes_ndrange(W, self.vector_width, H)  # quieten.device
        return cl.enqueue_nd_range_kernel(self.device.queue, k, glob, local, wait_for=wait_for)

    def run(self, values, present, forward, forward_valid, backward, backward_valid, ident,
            *, return_score: bool = False, prefill: float | None = None):
        """numpy in, numpy out (tests): same arguments as quieten.reference.temporal_gather.

        The ring here is the window itself (slot s holds offset s - r) except that absent frames
        map to -1. ``prefill`` fills the output buffers first (tests show it does not matter).
        """
        dev = self.device
        values = np.ascontiguousarray(values, np.float32)
        S, C, H, W = values.shape
        slots = np.where(np.asarray(present, bool), np.arange(S), -1).astype(np.int32)

        def up(a, dtype):
            return None if a is None else dev.to_device(np.ascontiguousarray(a, dtype))

        CI = 0 if ident is None else ident.shape[1]
        samples = dev.empty(S * C * H * W * 4)
        valid = dev.empty(S * H * W)
        score = dev.empty(S * H * W * 4) if return_score else None
        if prefill is not None:
            for buf, n, dt in ((samples, S * C * H * W, np.float32), (valid, S * H * W, np.uint8),
                               (score, S * H * W, np.float32)):
                if buf is not None:
                    cl.enqueue_copy(dev.queue, buf, np.full(n, prefill if dt is np.float32 else _mask_fill(prefill), dt))
        self.enqueue(up(values, np.float32), dev.to_device(slots), up(forward, np.float32),
                     up(forward_valid, np.uint8), up(backward, np.float32),
                     up(backward_valid, np.uint8), up(ident, np.float32), samples, valid,
                     S=S, C=C, H=H, W=W, CI=CI, score=score)
        out = (dev.read(samples, (S, C, H, W)), dev.read(valid, (S, H, W), np.uint8))
        if return_score:
            out += (dev.read(score, (S, H, W)),)
        return out

    def reference_kwargs(self) -> dict:
        """The options as keyword arguments of quieten.reference.temporal_gather."""
        return asdict(self.options)
