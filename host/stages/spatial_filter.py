"""Stage 4 on the device: the temporally informed spatial filter (eq. 1-4).

Rules, modes and numerics: quieten.reference.spatial_filter (the float64 reference this kernel
is tested against). Inputs: samples (S, C, H, W) float32, valid (S, H, W) uint8, the stage 3
stats buffer (5, C, H, W) and blend (C, H, W); output (C, H, W) float32. Optional guides
(feature-guided stage 4): a ring of guide planes (S_ring, NG, H, W) float32 with the ring slot of
the centre frame, and one scale per guide channel (quieten.guides.guide_scales).
"""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from quieten.guides import check_stack
from quieten.method import distance_weights
from quieten.stages.temporal_blend import stats_to_array
from quieten.stages import GuideArguments, Needs


class SpatialFilter:
    """``SpatialFilter(device, K=7, alpha=0.005, beta=5.0, blur_mode='aggressive', mu='mean',
    rules='normal', edge=None, vector_width=16, texture=0.0)``.

    ``texture`` = kappa > 0 switches on the texture term (normal mode only; the reference's
    module doc states it): a neighbour whose temporal mean differs from the pixel's by more than
    kappa standard errors counts less. 0 builds the program without it (-DTEXTURE=0: the old
    program). The pipeline passes ``Settings.texture`` (default 3, stage 2b's kappa).

    ``edge`` defaults to 'clamp' under the Goddard rules and 'skip' otherwise.

    ``vector_width`` (1, 2, 4, 8 or 16): in normal mode each work-item filters that many
    x-adjacent pixels as lanes (-DVW, NDRange (ceil(W / VW), H, C)), which PoCL compiles to
    packed code for VW > 1. One kernel body serves every width, 1 building it as a scalar kernel
    (kernels/lanes.h); widths differ only by float rounding (vector vs scalar exp). Reference
    mode (the author's rules) builds its own scalar kernel, and its vector_width is 1. Default
    16, the width PoCL packs best on a CPU (figures: 5dd71a4:docs/benchmarks.md, "Stage speed against peak").
    """

    def __init__(self, device, K: int = 7, alpha: float = 0.005, beta: float = 5.0,
                 blur_mode: str = "aggressive", mu: str = "mean", rules: str = "normal",
                 edge: str | None = None,
                 vector_width: int = 16, texture: float = 0.0):
        if K < 1 or K % 2 == 0:
            raise ValueError(f"window K must be odd and >= 1, not {K}")
        if blur_mode not in ("aggressive", "gentle"):
            raise ValueError(f"blur_mode must be 'aggressive' or 'gentle', not {blur_mode!r}")
        if mu not in ("mean", "blend"):
            raise ValueError(f"mu must be 'mean' or 'blend', not {mu!r}")
        if rules not in ("normal", "goddard"):
            raise ValueError(f"rules must be 'normal' or 'goddard', not {rules!r}")
        edge = edge or ("clamp" if rules == "goddard" else "skip")
        if edge not in ("clamp", "skip"):
            raise ValueError(f"edge must be 'clamp' or 'skip', not {edge!r}")
        if rules == "goddard" and (mu != "mean" or edge != "clamp"):
            raise ValueError("the Goddard rules use the plain mean and clamped edges")
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must be in 0..1, not {alpha}")
        if beta < 0:
            raise ValueError(f"beta must be >= 0, not {beta}")
        if int(vector_width) not in (1, 2, 4, 8, 16):
            raise ValueError(f"vector_width must be 1, 2, 4, 8 or 16, not {vector_width}")
        if not float(texture) >= 0.0:
            raise ValueError(f"texture (kappa) must be >= 0, not {texture}")
        if texture and rules == "goddard":
            raise ValueError("the Goddard rules have no texture term (the author's C++ had none)")
        self.texture = float(texture)
        self.device = device
        # the Goddard rules keep the scalar kernel exactly (tests/test_goddard.py)
        self.vector_width = 1 if rules == "goddard" else int(vector_width)
        self.K, self.alpha, self.beta = int(K), float(alpha), float(beta)
        self.blur_mode, self.mu, self.rules, self.edge = blur_mode, mu, rules, edge
        self._G = None
        self._guide_args = GuideArguments(device)

    def _kernel(self, S: int, NG: int = 0):
        defines = {"NS": int(S), "GODDARD": int(self.rules == "goddard"),
                   "AGGRESSIVE": int(self.blur_mode == "aggressive"),
                   "MU_BLEND": int(self.mu == "blend"), "EDGE_SKIP": int(self.edge == "skip")}
        if NG:
            defines["NG"] = int(NG)   # left out when 0, so the unguided program is the old one
        if self.texture:
            defines["TEXTURE"] = 1
        if self.rules == "normal":
            defines["VW"] = self.vector_width
        prog = self.device.program("spatial_filter.cl", defines)
        return self.device.kernel(prog, "spatial_filter")

    def _g_buffer(self) -> cl.Buffer:
        if self._G is None:
            self._G = self.device.to_device(distance_weights(self.K).astype(np.float32).ravel())
        return self._G

    @staticmethod
    def needs(plan, p, motion_y: float = 0.0) -> Needs:
        """Its output (C float32); its window reaches K // 2 rows."""
        return Needs(len(p.channels) * 4, p.settings.window // 2)

    def enqueue(self, samples: cl.Buffer, valid: cl.Buffer, stats: cl.Buffer,
                blend: cl.Buffer | None, out: cl.Buffer, shape: tuple[int, int, int, int],
                wait_for=None, guides: cl.Buffer | None = None, guide_scale=None,
                guide_slot: int = 0) -> cl.Event:
        """Launch on buffers; ``shape`` = (S, C, H, W). ``blend`` may be None unless mu='blend'.
        ``guides``: a (slots, NG, H, W) float32 ring read at ``guide_slot``, with ``guide_scale``
        (NG,) from quieten.guides; None (or NG = 0) runs the unguided filter."""
        S, C, H, W = (int(v) for v in shape)
        if blend is None:
            if self.mu == "blend":
                raise ValueError("mu='blend' needs the stage 3 blend buffer")
            blend = stats  # unread by a MU_BLEND=0 program
        NG, gbuf, sbuf = self._guide_args(guides, guide_scale)
        if NG and self.rules == "goddard":
            raise ValueError("the Goddard rules take no guides (the author's C++ had none)")
        k = self._kernel(S, NG)
        k.set_args(samples, valid, stats, blend, self._g_buffer(), out, np.int32(C), np.int32(H),
                   np.int32(W), np.int32((self.K - 1) // 2), np.float32(self.alpha),
                   np.float32(self.beta), gbuf, sbuf, np.int32(guide_slot),
                   np.float32(1.0 / self.texture if self.texture else 0.0))
        if self.rules == "goddard":  # the driver's groups: 16 along x took 1.18x the time at 512x512
            return cl.enqueue_nd_range_kernel(self.device.queue, k, (W, H, C), None,
                                              wait_for=wait_for)
        glob, local = self.device.lanes_ndrange(W, self.vector_width, H, C)
        return cl.enqueue_nd_range_kernel(self.device.queue, k, glob, local, wait_for=wait_for)

    def run(self, samples: np.ndarray, valid: np.ndarray, stats, blend: np.ndarray | None = None,
            guides: np.ndarray | None = None, guide_scale=None) -> np.ndarray:
        """numpy in, numpy out: stats is a Stats or a (5, C, H, W) array -> (C, H, W) float32.
        ``guides`` (NG, H, W) of the centre frame, ``guide_scale`` (NG,)."""
        x = np.ascontiguousarray(samples, np.float32)
        m = np.ascontiguousarray(valid, np.uint8)
        S, C, H, W = x.shape
        if m.shape != (S, H, W):
            raise ValueError(f"valid must be {(S, H, W)}, not {m.shape}")
        st = stats_to_array(stats)
        if st.shape != (5, C, H, W):
            raise ValueError(f"stats must be 5 planes of {(C, H, W)}, not {st.shape}")
        d = self.device
        bb = None if blend is None else d.to_device(np.ascontiguousarray(blend, np.float32))
        bg = None
        if guides is not None:
            g, _ = check_stack(guides, guide_scale, H, W, np.float32)
            bg = d.to_device(g) if g.size else None
        bx, bm, bs, bo = d.to_device(x), d.to_device(m), d.to_device(st), d.empty(4 * C * H * W)
        if C * H * W:
            self.enqueue(bx, bm, bs, bb, bo, x.shape, guides=bg,
                         guide_scale=None if bg is None else guide_scale)
        return d.read(bo, (C, H, W))
