"""Stage 2b on the device: per-sample acceptance weights (kernels/acceptance.cl).

Rules: quieten.reference.acceptance (the float64 reference the kernel is tested against).
Four launches: a pre-pass (acceptance_luma) writes each sample's luminance and usability into
scratch buffers that this object keeps (5 bytes per sample and pixel), a second one
(acceptance_prep) the per-pixel terms of the box sums (``prep_planes(S, C)`` float32 planes:
each non-centre sample's luminance difference to the centre and its mask, the centre's neighbour
differences, their masks and per channel their squares), a third (acceptance_rows) their sums
along each pixel's box row (``row_planes(S, C)`` planes), then acceptance adds the 2 BOX + 1 row
sums of each box.
Inputs are the gather's outputs (window order) plus, for the registration weight, its score
buffer and the identifier ring with the centre's ring slot, and with --seen-through the ring of
seen-through shares (the same slot), which scale the non-centre weights. Outputs: weights
(S,H,W), the
repaired centre (C,H,W), the spatial noise variance (C,H,W) and the confidence (H,W), all float32;
stage 3's weighted mode consumes the first three.
"""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from quieten.method import BOX, KAPPA, LEVEL_BOX, MATCH_KAPPA
from quieten.stages import Needs


# The planes of acceptance_prep's output and of acceptance_rows' (what each holds: kernels/
# acceptance.cl, where they are read by these names): in buffer order, each a name and how many
# planes it takes: one per non-centre sample ("sample"), one ("single") or one per weighting
# channel ("channel"). plane_defines makes from them the kernel's first-plane indices (P_<name>,
# R_<name>) and counts (NPREP, NROW), build defines: the layout is stated here only.
PREP_PLANES = (("DZ", "sample"), ("MF", "sample"), ("UH", "single"), ("UV", "single"),
               ("MAX", "single"), ("DH", "single"), ("DV", "single"), ("HZ", "channel"),
               ("VZ", "channel"))
ROW_PLANES = (("N", "sample"), ("S", "sample"), ("E", "sample"), ("Q", "sample"),
              ("UH", "single"), ("UV", "single"), ("EY", "single"), ("QH", "single"),
              ("QV", "single"), ("HZ", "channel"), ("VZ", "channel"))
# Each kernel's arguments in kernels/acceptance.cl's order: enqueue sets them by name from this
# table (tests/test_acceptance.py reads it against the kernel source).
ARGS = {"acceptance_luma": ("samples", "valid", "luma", "luma_ok", "luma_max", "H", "W"),
        "acceptance_luma_scale": ("luma", "luma_max", "H", "W"),
        "acceptance_prep": ("samples", "luma", "luma_ok", "prep", "H", "W", "PS"),
        "acceptance_rows": ("prep", "rows", "H", "W", "PS"),
        "acceptance": ("samples", "valid", "score", "ident", "seen", "weights", "centre",
                       "noise_var",
                       "conf", "luma", "luma_ok", "prep", "rows", "H", "W", "PS", "CI", "s0",
                       "kappa", "luma_max"),
        "acceptance_joint_luma": ("samples", "joint_in", "aov", "H", "W"),
        "acceptance_joint": ("weights", "aux", "conf", "H", "W"),
        "acceptance_level_rows": ("samples", "luma_ok", "lrows", "H", "W", "LB"),
        "acceptance_level": ("samples", "valid", "lrows", "matched", "mvalid", "H", "W", "LB"),
        "acceptance_level_pick": ("samples", "weights", "matched", "mweights", "conf", "H",
                                  "W")}
# The prep and row planes' stride (kernels/acceptance.cl SPIX): H W floats, moved by half an L2
# set period and one cache line where planes of STRIDE_MIN floats or more lie within
# STRIDE_GUARD floats of a multiple of STRIDE_PERIOD (64 KiB, this machine's L2 size over its
# ways): there a pixel's planes fell into one L2 set (512 x 512: acceptance's kernels took
# 1.13-1.17x the time; docs/studies.md). Planes of STRIDE_MIN floats or more keep the padding
# under padding_bytes_per_pixel, which needs counts (quieten.shot.ring's budget is per pixel).
STRIDE_PERIOD = 16384
STRIDE_GUARD = 1024
STRIDE_MIN = 1 << 18
STRIDE_PAD = STRIDE_PERIOD // 2 + 16


def scratch_stride(H: int, W: int) -> int:
    """Floats from one prep or row plane to the next: H W unless planes of STRIDE_MIN floats
    or more would nearly alias (above), then H W + STRIDE_PAD."""
    n = int(H) * int(W)
    r = n % STRIDE_PERIOD
    if n >= STRIDE_MIN and min(r, STRIDE_PERIOD - r) < STRIDE_GUARD:
        return n + STRIDE_PAD
    return n


def padding_bytes_per_pixel(planes: int) -> int:
    """The most bytes a pixel that scratch_stride's padding of ``planes`` planes adds."""
    return -(-4 * int(planes) * STRIDE_PAD // STRIDE_MIN)


def plane_layout(table, S: int, C: int) -> tuple[dict[str, int], int]:
    """Each plane name's first plane in a buffer laid out by ``table`` (PREP_PLANES,
    ROW_PLANES) for S slots and C weighting channels, and the buffer's plane count."""
    size = {"sample": S - 1, "single": 1, "channel": C}
    first, n = {}, 0
    for name, kind in table:
        first[name], n = n, n + size[kind]
    return first, n


def plane_defines(S: int, C: int) -> dict[str, int]:
    """The kernel's plane build defines: P_<name> and NPREP (the prep planes), R_<name> and
    NROW (the row planes), C the weighting channels (NCW)."""
    prep, nprep = plane_layout(PREP_PLANES, S, C)
    rows, nrow = plane_layout(ROW_PLANES, S, C)
    return {**{f"P_{k}": v for k, v in prep.items()}, "NPREP": nprep,
            **{f"R_{k}": v for k, v in rows.items()}, "NROW": nrow}


class Acceptance:
    """``Acceptance(device, kappa=KAPPA, box=BOX, vector_width=16)``.

    ``vector_width`` (1, 2, 4, 8 or 16): each work-item of kernel acceptance handles that
    many x-adjacent pixels as lanes (-DVW; PoCL compiles VW > 1 to packed code). One kernel body
    serves every width, 1 building it as a scalar kernel (kernels/lanes.h);
    tests/test_acceptance.py compares the widths with the reference and with each other.
    Measured in docs/benchmarks.md ("Stage speed against peak").
    """

    def __init__(self, device, kappa: float = KAPPA, box: int = BOX, vector_width: int = 16):
        if not kappa > 0:
            raise ValueError(f"kappa must be > 0, not {kappa}")
        if box < 1:
            raise ValueError(f"box radius must be >= 1, not {box}")
        if int(vector_width) not in (1, 2, 4, 8, 16):
            raise ValueError(f"vector_width must be 1, 2, 4, 8 or 16, not {vector_width}")
        self.vector_width = int(vector_width)
        self.device = device
        self.kappa, self.box = float(kappa), int(box)
        self._dummy = device.empty(4)
        self._luma_max = device.empty(4)  # one int: float bits (kernels/acceptance.cl LUMA_SCALE)
        self._luma_px, self._luma_buf, self._luma_ok = 0, None, None
        self._scratch_floats, self._prep, self._rows = (0, 0), None, None
        self._aov_floats, self._aov, self._aov_bufs = 0, None, {}   # --aov-accept joint
        self._match_floats, self._match, self._match_bufs = 0, None, {}  # --light-match gain
        self._main = None   # the kernels of the last enqueue, whose window enqueue_joint reads

    @property
    def luma_scaled(self) -> bool:
        """Whether tiny windows' luminance is scaled (kernels/acceptance.cl LUMA_SCALE): on
        devices that flush denormals only, so that the others keep their builds and bits."""
        return not self.device.keeps_denormals

    def _kernels(self, S: int, C: int, reg: bool, cw: int | None = None, seen: bool = False):
        defines = {"NS": int(S), "NC": int(C), "BOX": self.box, "HAS_REG": int(reg),
                   "VW": self.vector_width}
        if self.luma_scaled:
            defines["LUMA_SCALE"] = 1
        if seen:  # --seen-through: without it the build is the one before it (the same bits)
            defines["HAS_SEEN"] = 1
        if cw is not None and int(cw) != int(C):  # light AOVs: the first cw channels weigh
            defines["NCW"] = int(cw)
        nw = int(C) if cw is None else int(cw)
        defines.update(plane_defines(S, nw))
        prog = self.device.program("acceptance.cl", defines)
        return {name: self.device.kernel(prog, name) for name in ARGS}

    @staticmethod
    def prep_planes(S: int, C: int) -> int:
        """Float32 planes of acceptance_prep's output (the NPREP build define), C the
        weighting channels (NCW)."""
        return plane_layout(PREP_PLANES, S, C)[1]

    @staticmethod
    def row_planes(S: int, C: int) -> int:
        """Float32 planes of acceptance_rows' output (the NROW build define)."""
        return plane_layout(ROW_PLANES, S, C)[1]

    def _luma(self, n: int):
        """The pre-pass's (S, H, W) luminance and usability buffers, grown as needed (kept)."""
        if self._luma_px < n:
            self._luma_buf = self.device.empty(4 * n)
            self._luma_ok = self.device.empty(n)
            self._luma_px = n
        return self._luma_buf, self._luma_ok

    def _prep_buffers(self, n: int, m: int):
        """acceptance_prep's planes (n floats) and acceptance_rows' (m), grown as needed (kept)."""
        if self._scratch_floats[0] < n or self._scratch_floats[1] < m:
            self._prep = self.device.empty(4 * n)
            self._rows = self.device.empty(4 * m)
            self._scratch_floats = (n, m)
        return self._prep, self._rows

    @staticmethod
    def needs(plan, p, motion_y: float = 0.0) -> Needs:
        """Scores and weights (S float32 each), centre and noise variance (C each), confidence,
        the luminance pre-pass (S float32 + S bytes), the box terms (prep_planes float32) and
        their row sums (row_planes float32), with their strides' padding (scratch_stride);
        with --aov-accept joint the same again for one AOV's test channel (:meth:`enqueue_joint`:
        one channel) and that channel (S float32); its box statistics reach BOX + 1 rows."""
        S, C = 2 * p.settings.radius + 1, len(p.channels)
        scratch = Acceptance.prep_planes(S, p.weighting) + Acceptance.row_planes(S, p.weighting)
        own = (S * 4 * 2 + C * 4 * 2 + 4 + S * 5 + 4 * scratch
               + padding_bytes_per_pixel(scratch))
        if p.aov_map and p.settings.aov_accept == "joint":   # one AOV's copy and acceptance
            aov = Acceptance.prep_planes(S, 1) + Acceptance.row_planes(S, 1)
            own += (S * 4 + S * 4 + 4 * 2 + 4 + S * 5 + 4 * aov
                    + padding_bytes_per_pixel(aov))
        if p.settings.light_match == "gain":   # enqueue_light_match: its scratch, a 2nd pass
            own += (max(S - 1, 1) * 2 * C * 4 + S * C * 4 + S + S * 4 + C * 4 * 2 + 4
                    + S * 5 + 4 * scratch + padding_bytes_per_pixel(scratch))
            return Needs(own, BOX + 1 + LEVEL_BOX)   # the matched window's gains reach LEVEL_BOX
        return Needs(own, BOX + 1)

    def enqueue(self, samples, valid, weights, centre, noise_var, conf, *, S, C, H, W,
                score=None, ident=None, ident_slot: int = 0, CI: int = 0, wait_for=None,
                cw: int | None = None, seen=None):
        """Launch on buffers. ``score`` and ``ident`` (ring, centre at ``ident_slot``) together
        switch the registration weight on; either missing leaves it out. ``seen`` (a ring of
        (H, W) seen-through shares in [0, 1], centre at ``ident_slot``; --seen-through) scales
        each non-centre weight by 1 - the centre's share. ``cw`` (light AOVs):
        the first cw of the C channels decide (kernels/acceptance.cl NCW); noise_var is then
        written for those only."""
        reg = score is not None and ident is not None and CI > 0
        if cw is not None and not 1 <= int(cw) <= int(C):
            raise ValueError(f"cw must be in 1..{C}, not {cw}")
        k = self._main = self._kernels(S, C, reg, cw, seen is not None)
        luma, luma_ok = self._luma(S * H * W)
        nw = C if cw is None else int(cw)
        PS = scratch_stride(H, W)
        prep, rows = self._prep_buffers(self.prep_planes(S, nw) * PS, self.row_planes(S, nw) * PS)
        value = dict(samples=samples, valid=valid, score=score if reg else self._dummy,
                     ident=ident if reg else self._dummy,
                     seen=self._dummy if seen is None else seen, weights=weights, centre=centre,
                     noise_var=noise_var, conf=conf, luma=luma, luma_ok=luma_ok, prep=prep,
                     rows=rows, H=np.int32(H), W=np.int32(W), PS=np.int32(PS),
                     CI=np.int32(max(CI, 1)),
                     s0=np.int32(ident_slot), kappa=np.float32(self.kappa),
                     luma_max=self._luma_max, aux=self._dummy, joint_in=self._dummy,
                     aov=np.int32(0), lrows=self._dummy, matched=self._dummy,
                     mvalid=self._dummy, mweights=self._dummy, LB=np.int32(LEVEL_BOX))
        for name, args in ARGS.items():
            k[name].set_args(*(value[a] for a in args))
        q, vw = self.device.queue, self.vector_width
        scaled = self.luma_scaled
        if scaled:  # the window's largest |Y|, taken by acceptance_luma (an in-order queue)
            self.device.fill(self._luma_max, np.int32(0), 0, 4, wait_for=wait_for)
        glob, local = self.device.lanes_ndrange(W, vw, H, S)  # quieten.device
        ev = cl.enqueue_nd_range_kernel(q, k["acceptance_luma"], glob, local, wait_for=wait_for)
        if scaled:
            ev = cl.enqueue_nd_range_kernel(q, k["acceptance_luma_scale"], glob, local,
                                            wait_for=[ev])
        glob, local = self.device.lanes_ndrange(W, vw, H)
        for name in ("acceptance_prep", "acceptance_rows", "acceptance"):
            ev = cl.enqueue_nd_range_kernel(q, k[name], glob, local, wait_for=[ev])
        return ev

    def enqueue_joint(self, samples, valid, weights, conf, *, S, C, H, W, cw: int, wait_for=None):
        """--aov-accept joint, after :meth:`enqueue` of the main pass (its first ``cw`` of the
        C channels) into ``weights`` and ``conf``: for each AOV (the channels after, cw at a
        time) the mean of the main pass's channels and the AOV's is accepted as one channel
        (the luminance of both: an AOV vetoes only a change that shows above the beauty's
        noise; no registration or seen-through factor, the main pass's carry them), and each
        non-centre weight becomes the smaller of the two (kernels/acceptance.cl
        acceptance_joint_luma, acceptance_joint; reference:
        quieten.reference.acceptance.joint_acceptance)."""
        if (C - cw) % cw:
            raise ValueError("joint acceptance needs whole passes of the main pass's channels")
        aux = self._aov_scratch(S, H, W)
        if self._main is None:
            raise RuntimeError("enqueue_joint follows enqueue of the main pass")
        k = self._main   # the main pass's build: the joint kernels do not read its options
        dev, vw, q = self.device, self.vector_width, self.device.queue
        ev = wait_for
        for a in range((C - cw) // cw):
            k["acceptance_joint_luma"].set_args(samples, aux["samples"], np.int32(a),
                                                np.int32(H), np.int32(W))
            glob, local = dev.lanes_ndrange(W, vw, H, S)
            ev = [cl.enqueue_nd_range_kernel(q, k["acceptance_joint_luma"], glob, local,
                                             wait_for=ev)]
            ev = [self._aov.enqueue(aux["samples"], valid, aux["weights"], aux["centre"],
                                    aux["noise_var"], aux["conf"], S=S, C=1, H=H, W=W,
                                    wait_for=ev)]
            k["acceptance_joint"].set_args(weights, aux["weights"], conf, np.int32(H),
                                           np.int32(W))
            glob, local = dev.lanes_ndrange(W, vw, H)
            ev = [cl.enqueue_nd_range_kernel(q, k["acceptance_joint"], glob, local, wait_for=ev)]
        return ev[0] if ev else None

    def enqueue_light_match(self, samples, valid, weights, conf, *, S, C, H, W, score=None,
                            ident=None, ident_slot: int = 0, CI: int = 0, seen=None,
                            wait_for=None):
        """--light-match gain, after :meth:`enqueue` of the same window (its usability flags)
        into ``weights`` and ``conf``, without light AOVs: each sample's per-channel level
        matched to the centre's over a (2 LEVEL_BOX + 1)^2 box, the matched window weighed by
        the same rules at MATCH_KAPPA (the same score, identifier and seen-through inputs), and
        a sample whose matched weight is larger takes the matched sample into ``samples`` and
        that weight; ``conf`` again (kernels/acceptance.cl acceptance_level_rows,
        acceptance_level, acceptance_level_pick; reference:
        quieten.reference.acceptance.light_match)."""
        if self._main is None:
            raise RuntimeError("enqueue_light_match follows enqueue of the same window")
        k, dev, q = self._main, self.device, self.device.queue
        m = self._match_scratch(S, C, H, W)
        LB = np.int32(LEVEL_BOX)
        k["acceptance_level_rows"].set_args(samples, self._luma_ok, m["lrows"], np.int32(H),
                                            np.int32(W), LB)
        glob, local = dev.items_ndrange(W, H, S)
        ev = cl.enqueue_nd_range_kernel(q, k["acceptance_level_rows"], glob, local,
                                        wait_for=wait_for)
        k["acceptance_level"].set_args(samples, valid, m["lrows"], m["samples"], m["valid"],
                                       np.int32(H), np.int32(W), LB)
        ev = cl.enqueue_nd_range_kernel(q, k["acceptance_level"], glob, local, wait_for=[ev])
        ev = self._match.enqueue(m["samples"], m["valid"], m["weights"], m["centre"],
                                 m["noise_var"], m["conf"], S=S, C=C, H=H, W=W, score=score,
                                 ident=ident, ident_slot=ident_slot, CI=CI, seen=seen,
                                 wait_for=[ev])
        k["acceptance_level_pick"].set_args(samples, weights, m["samples"], m["weights"], conf,
                                            np.int32(H), np.int32(W))
        glob, local = dev.items_ndrange(W, H)
        return cl.enqueue_nd_range_kernel(q, k["acceptance_level_pick"], glob, local,
                                          wait_for=[ev])

    def _match_scratch(self, S: int, C: int, H: int, W: int) -> dict:
        """The light match's row sums, matched window and its acceptance's outputs (kept, grown
        as needed), and the Acceptance at MATCH_KAPPA that weighs it."""
        n = S * C * H * W
        if self._match_floats < n:
            self._match = Acceptance(self.device, kappa=MATCH_KAPPA, box=self.box,
                                     vector_width=self.vector_width)
            e = self.device.empty
            self._match_bufs = {"lrows": e(4 * max(S - 1, 1) * 2 * C * H * W),
                                "samples": e(4 * n), "valid": e(S * H * W),
                                "weights": e(4 * S * H * W), "centre": e(4 * C * H * W),
                                "noise_var": e(4 * C * H * W), "conf": e(4 * H * W)}
            self._match_floats = n
        return self._match_bufs

    def _aov_scratch(self, S: int, H: int, W: int) -> dict:
        """One AOV's test channel and its acceptance's outputs (kept, grown as needed), and
        the Acceptance that computes them (the same tolerance)."""
        n = S * H * W
        if self._aov_floats < n:
            self._aov = Acceptance(self.device, kappa=self.kappa, box=self.box,
                                   vector_width=self.vector_width)
            e = self.device.empty
            self._aov_bufs = {"samples": e(4 * n), "weights": e(4 * n), "centre": e(4 * H * W),
                              "noise_var": e(4 * H * W), "conf": e(4 * H * W)}
            self._aov_floats = n
        return self._aov_bufs

    def run(self, samples, valid, score=None, ident=None, cw: int | None = None, seen=None,
            joint: bool = False, light_match: bool = False):
        """numpy in/out (tests); ident (CI,H,W) is the centre frame's identifier, seen (H,W)
        its seen-through share (quieten.shot.inputs.seen_through_share); ``joint`` (with cw)
        adds :meth:`enqueue_joint`, ``light_match`` :meth:`enqueue_light_match` (then the
        samples are returned too, last).
        -> (weights (S,H,W), centre (C,H,W), noise_var (C,H,W), conf (H,W)[, samples])."""
        dev = self.device
        x = np.ascontiguousarray(samples, np.float32)
        S, C, H, W = x.shape
        bw, bc = dev.empty(4 * S * H * W), dev.empty(4 * C * H * W)
        bn, bf = dev.empty(4 * C * H * W), dev.empty(4 * H * W)
        CI = 0 if ident is None else ident.shape[0]
        up = lambda a, t: None if a is None else dev.to_device(np.ascontiguousarray(a, t))
        bx, bv = dev.to_device(x), dev.to_device(np.ascontiguousarray(valid, np.uint8))
        bs, bi, bseen = up(score, np.float32), up(ident, np.float32), up(seen, np.float32)
        self.enqueue(bx, bv, bw, bc, bn, bf, S=S, C=C, H=H, W=W, score=bs, ident=bi,
                     ident_slot=0, CI=CI, cw=cw, seen=bseen)
        if joint:
            self.enqueue_joint(bx, bv, bw, bf, S=S, C=C, H=H, W=W, cw=cw)
        if light_match:
            self.enqueue_light_match(bx, bv, bw, bf, S=S, C=C, H=H, W=W, score=bs, ident=bi,
                                     ident_slot=0, CI=CI, seen=bseen)
        nw = C if cw is None else int(cw)
        out = (dev.read(bw, (S, H, W)), dev.read(bc, (C, H, W)), dev.read(bn, (nw, H, W)),
               dev.read(bf, (H, W)))
        return out + (dev.read(bx, x.shape),) if light_match else out
