"""Stage 4 on the device, the default: variance-normalised patch NLM with feature weights.

Rules and numerics: quieten.reference.nlm_filter (the float64 reference this kernel is tested
against); kernels/nlm_filter.cl (prepare; per row of offsets distance, box_y, accumulate; finish). Inputs:
stage 3's stats buffer (5, C, H, W) (count and var are read) and blend (C, H, W); output
(C, H, W) float32. Optional guides: a ring of guide planes (S_ring, NG, H, W) float32 read at the
centre frame's slot, with one scale per guide channel (quieten.guides.window_scales).

The weights are computed once per pixel and tap from the channel mean of the distances and
applied to every channel of the pass (with light AOVs, ``aov_map``: from the weighting
channels' distances, applied to the AOV channels too).
"""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from quieten.guides import check_stack, feature_sizes
from quieten.settings import knob_of
from quieten.stages import GuideArguments, Needs, check_strip_rows, row_strips
from quieten.stages.temporal_blend import check_aov_map, stats_to_array

MAX_SEARCH = int(knob_of("search").high)  # --search's range; the tile ring's size (build define)
MAX_PATCH = 4
# Each per-strip kernel's arguments, in kernels/nlm_filter.cl's order: _passes sets them from
# this table, and the offset row dy is set at its position here (tests/test_nlm_filter.py).
PASS_ARGS = {"nlm_distance": ("u", "sd", "scale", "D", "H", "W", "R", "dy", "k2"),
             "nlm_box_y": ("D", "Dv", "H", "W", "R", "dy"),
             "nlm_accumulate": ("u", "Dv", "guides", "B", "Z", "V", "H", "W", "R", "dy", "gslot")}
DY_ARG = {name: args.index("dy") for name, args in PASS_ARGS.items()}
# CPU devices run nlm_tile (one pass over the window per tile) unless strips are asked for;
# its work-item: TILE_VECTORS vectors of lanes by TILE_ROWS rows (git show 5dd71a4:docs/benchmarks.md,
# "Stage 4 in tiles": 8 x 32 fastest of 1-16 x 16-64).
CPU_TILES = True
TILE_VECTORS = 8
TILE_ROWS = 32
# The joint distance of light AOVs (--aov-distance; kernels/nlm_filter.cl NLM_JOINT,
# quieten.reference.nlm_filter): the beauty's channels alone, the mean over every pass's
# channels, the largest of the passes' means.
JOINT_CODE = {"beauty": 0, "mean": 1, "max": 2}


def halo(search: int, patch: int) -> int:
    """Rows beyond a band's own rows that stage 4 reads (quieten.shot.ring.band_halo): the
    search radius, the patch radius and the 3x3 variance box / firefly neighbours."""
    return int(search) + int(patch) + 1


def work_bytes(C: int, px: int, search: int, NG: int = 0) -> int:
    """Device bytes of one pass's stage 4 work buffers for ``px`` pixels: u, sd, their scales
    and V (C planes each), Z, one row of offsets' distance planes and their vertical patch sums
    (2 (2 search + 1) planes), and the guides' inverse bandwidths (NG planes)."""
    K = 2 * int(search) + 1
    return (4 * C + 1 + 2 * K + NG) * 4 * px


def guide_parameters(guide_scale, guide_features, feature_k: float,
                     feature_floor: float) -> np.ndarray:
    """The kernel's per-channel guide constants (2 NG,) float32: the floors
    feature_floor / scale^2 (inf for a feature that is off), then the weights
    1 / (feature_k^2 n_f) (quieten.reference.nlm_filter step 5)."""
    sc = np.asarray(guide_scale, np.float64).reshape(-1)
    sizes = feature_sizes(guide_features, sc.size)
    with np.errstate(divide="ignore", over="ignore"):
        floor = np.where(sc != 0, feature_floor / (sc * sc), np.inf)
    weight = 1.0 / (feature_k * feature_k * np.repeat(np.asarray(sizes, np.float64), sizes))
    return np.concatenate([floor, weight]).astype(np.float32)


class NLMFilter:
    """``NLMFilter(device, search=4, patch=2, k=1.0, firefly=2.0, feature_k=0.85,
    feature_floor=0.25, vector_width=16, strip_rows=None, tiles=None)`` (the defaults of
    quieten.settings, chosen in docs/benchmarks.md "Stage 4: NLM"; tiles: one launch of
    nlm_tile, None for CPU devices' default, else the three passes, over strip_rows strips,
    quieten.stages.row_strips; both give the same bits): taps
    within search + 1/2 pixels (a disc), patches (2 patch + 1)^2, k the colour distance's noise
    multiple, feature_k the guides' (a larger one lets guides that differ more count),
    feature_floor the guides' flat-region bandwidth as a multiple of the window's, firefly the
    guard's noise multiple (0 = off); joint: the distance with light AOVs (JOINT_CODE; their
    stats planes must then hold their own count and var, TemporalBlend aov_stats)."""

    def __init__(self, device, search: int = 4, patch: int = 2, k: float = 1.0,
                 firefly: float = 2.0, feature_k: float = 0.85, feature_floor: float = 0.25,
                 vector_width: int = 16, strip_rows: int | None = None,
                 tiles: bool | None = None, joint: str = "beauty"):
        if not (isinstance(search, int) and 0 <= search <= MAX_SEARCH):
            raise ValueError(f"search radius must be an integer in 0..{MAX_SEARCH}, not {search!r}")
        if not (isinstance(patch, int) and 0 <= patch <= MAX_PATCH):
            raise ValueError(f"patch radius must be an integer in 0..{MAX_PATCH}, not {patch!r}")
        if not float(k) > 0:
            raise ValueError(f"k must be > 0, not {k}")
        if not float(feature_k) > 0:
            raise ValueError(f"feature_k must be > 0, not {feature_k}")
        if not (float(feature_floor) > 0 and np.isfinite(feature_floor)):
            raise ValueError(f"feature_floor must be > 0 and finite, not {feature_floor}")
        if joint not in JOINT_CODE:
            raise ValueError(f"joint must be one of {', '.join(JOINT_CODE)}, not {joint!r}")
        if not float(firefly) >= 0:
            raise ValueError(f"firefly must be >= 0, not {firefly}")
        if int(vector_width) not in (1, 2, 4, 8, 16):
            raise ValueError(f"vector_width must be 1, 2, 4, 8 or 16, not {vector_width}")
        self.device = device
        self.search, self.patch = int(search), int(patch)
        self.k, self.firefly, self.feature_k = float(k), float(firefly), float(feature_k)
        self.feature_floor = float(feature_floor)
        self.vector_width = int(vector_width)
        self.strip_rows = check_strip_rows(strip_rows)
        if tiles is not None and not isinstance(tiles, bool):
            raise ValueError(f"tiles must be True, False or None, not {tiles!r}")
        if tiles and strip_rows is not None:
            raise ValueError("strip_rows applies to the passes (tiles=False), not to tiles")
        self._tiles = tiles
        self.joint = joint
        self.tile_vectors, self.tile_rows = TILE_VECTORS, TILE_ROWS
        self._bufs = {}
        self._guide_args = GuideArguments(device)

    @property
    def tiles(self) -> bool:
        """One pass over the window per tile (nlm_tile): CPU devices unless told; GPU-type
        devices run the three passes (a private ring per pixel would not stay in registers),
        and so do devices that bound a work-item's loops (llvmpipe: a tile's loops run ~10^5
        iterations, Device.loop_limit)."""
        if self._tiles is None:
            return (CPU_TILES and self.device.shape.group is None and self.strip_rows is None
                    and self.device.loop_limit is None)
        return self._tiles

    def _defines(self, C: int, NG: int, aov_map=()) -> dict:
        # the patch radius built in (its loops unroll); the search radius an argument, so one
        # program serves every search radius (each build costs seconds on PoCL)
        defines = {"VW": self.vector_width, "NC": int(C), "NG": int(NG), "PATCH": self.patch}
        if self.tiles:  # the tile pass's shape and its ring's size (kernels/nlm_filter.cl)
            defines.update(NLM_M=self.tile_vectors, NLM_TH=self.tile_rows, MAX_SEARCH=MAX_SEARCH)
        if aov_map:  # light AOVs (kernels/nlm_filter.cl NA, AMAP); none: today's build
            defines["NA"] = len(aov_map)
            defines["AMAP"] = ",".join(str(int(m)) for m in aov_map)
            if self.joint != "beauty":  # every pass's distance (stage 3's AOV_STATS planes)
                defines["NLM_JOINT"] = JOINT_CODE[self.joint]
        return defines

    def _kernels(self, C: int, NG: int, aov_map=()):
        p = self.device.program("nlm_filter.cl", self._defines(C, NG, aov_map))
        names = ("nlm_tile",) if self.tiles else ("nlm_distance", "nlm_box_y", "nlm_accumulate")
        return {n: self.device.kernel(p, n)
                for n in ("nlm_prepare", "nlm_guides", "nlm_finish") + names}

    def _work(self, C: int, NG: int, H: int, W: int):
        key = (C, NG, H, W, self.tiles)
        if key not in self._bufs:
            px, K = H * W, 2 * self.search + 1
            d = self.device
            # u, sd, sc, Z, V, D, Dv, B (one shape kept: a shot's bands share it); tiles keep
            # their distances in the work-items, so D and Dv are placeholders of one float
            planes = (C, C, C, 1, C, K, K, max(NG, 1))
            self._bufs = {key: tuple(d.empty(4 if self.tiles and i in (5, 6) else n * 4 * px)
                                     for i, n in enumerate(planes))}
        return self._bufs[key]

    @staticmethod
    def needs(plan, p, motion_y: float = 0.0) -> Needs:
        """Its output and work buffers (C float32 + work_bytes per pixel); it reads
        search + patch + 1 rows beyond a band's own."""
        s = p.settings
        NG = plan.guide_channels if plan.guide_ring else 0
        work = work_bytes(len(p.channels), 1, s.search, NG)
        if getattr(plan, "nlm_tiles", None):  # nlm_tile keeps its distances in the work-items
            work -= 2 * (2 * s.search + 1) * 4 - (4 if NG == 0 else 0)  # (one B plane at least)
        return Needs(len(p.channels) * 4 + work, halo(s.search, s.patch))

    def enqueue(self, stats: cl.Buffer, blend: cl.Buffer, out: cl.Buffer,
                shape: tuple[int, int, int], guides: cl.Buffer | None = None, guide_scale=None,
                guide_slot: int = 0, guide_features=None, wait_for=None,
                aov_map=()) -> cl.Event:
        """Launch on buffers; ``shape`` = (C, H, W). ``guides`` a (slots, NG, H, W) ring read at
        ``guide_slot`` with ``guide_scale`` (NG,) and ``guide_features`` (each feature's
        channel count, in order; None: one feature of NG channels); None runs on colour alone.
        ``aov_map``: the last len(aov_map) channels are light AOVs, each following the
        weighting channel it names (quieten.reference.nlm_filter, aov_map)."""
        C, H, W = (int(v) for v in shape)
        aov_map = check_aov_map(aov_map, C)
        if aov_map and self.joint == "max" and len(aov_map) % (C - len(aov_map)):
            raise ValueError(f"joint 'max' needs whole passes: {len(aov_map)} AOV channels for "
                             f"{C - len(aov_map)} weighting channels")
        params = None if guides is None or guide_scale is None else guide_parameters(
            guide_scale, guide_features, self.feature_k, self.feature_floor)
        NG, gbuf, pbuf = self._guide_args(guides, params)
        NG //= 2
        k = self._kernels(C, NG, aov_map)
        u, sd, sc, Z, V, D, Dv, B = self._work(C, NG, H, W)
        q, vw, R = self.device.queue, self.vector_width, self.search
        g, l = self.device.lanes_ndrange(W, vw, H, C - len(aov_map))
        k["nlm_prepare"].set_args(blend, stats, u, sd, sc, Z, V, np.int32(H), np.int32(W),
                                  np.float32(self.firefly))
        cl.enqueue_nd_range_kernel(q, k["nlm_prepare"], g, l, wait_for=wait_for)
        if NG:
            gg, lg = self.device.lanes_ndrange(W, vw, H, NG)
            k["nlm_guides"].set_args(gbuf, pbuf, B, np.int32(H), np.int32(W),
                                     np.int32(guide_slot))
            cl.enqueue_nd_range_kernel(q, k["nlm_guides"], gg, lg)
        if self.tiles:
            gt, lt = self.device.lanes_ndrange(W, self.tile_vectors * vw, -(-H // self.tile_rows), 1)
            k["nlm_tile"].set_args(u, sd, sc, gbuf, B, Z, V, np.int32(H), np.int32(W),
                                   np.int32(R), np.float32(self.k * self.k), np.int32(guide_slot))
            cl.enqueue_nd_range_kernel(q, k["nlm_tile"], gt, lt)
        else:
            self._passes(k, u, sd, sc, D, Dv, gbuf, B, Z, V, H, W, guide_slot)
        g1, l1 = self.device.lanes_ndrange(W, vw, H, 1)
        k["nlm_finish"].set_args(u, sd, Z, V, out, np.int32(H), np.int32(W))
        return cl.enqueue_nd_range_kernel(q, k["nlm_finish"], g1, l1)

    def _passes(self, k, u, sd, sc, D, Dv, gbuf, B, Z, V, H, W, guide_slot):
        """The offsets' three passes, strip by strip of rows, each row of offsets at a time."""
        q, vw, R = self.device.queue, self.vector_width, self.search
        value = dict(u=u, sd=sd, scale=sc, D=D, Dv=Dv, guides=gbuf, B=B, Z=Z, V=V,
                     H=np.int32(H), W=np.int32(W), R=np.int32(R), dy=np.int32(0),
                     k2=np.float32(self.k * self.k), gslot=np.int32(guide_slot))
        for name, args in PASS_ARGS.items():
            k[name].set_args(*(value[a] for a in args))
        # Strips of rows (quieten.stages.row_strips), every offset row dy of a strip before the
        # next strip: its distances, sums and Z, V stay in the cores' caches between the three
        # passes (the whole frame's planes did not). A strip's distances cover its rows +- F.
        F = self.patch
        for y0, y1 in row_strips(self.device, H, self.strip_rows):
            d0, d1 = max(0, y0 - F), min(H, y1 + F)
            gd, ld, od = self.device.lanes_rows(W, vw, d0, d1)
            gb, lb, ob = self.device.lanes_rows(W, vw, y0, y1)
            for dy in range(-R, R + 1):
                for name, (gs, ls, os_) in (("nlm_distance", (gd, ld, od)),
                                             ("nlm_box_y", (gb, lb, ob)),
                                             ("nlm_accumulate", (gb, lb, ob))):
                    k[name].set_arg(DY_ARG[name], np.int32(dy))
                    cl.enqueue_nd_range_kernel(q, k[name], gs, ls, global_work_offset=os_)

    def run(self, blend: np.ndarray, stats, guides: np.ndarray | None = None,
            guide_scale=None, guide_features=None, aov_map=()) -> np.ndarray:
        """numpy in, numpy out: blend (C, H, W), stats a Stats or (5, C, H, W) array;
        ``guides`` (NG, H, W) of the centre frame with ``guide_scale`` (NG,) and
        ``guide_features`` -> (C, H, W)."""
        b = np.ascontiguousarray(blend, np.float32)
        C, H, W = b.shape
        st = stats_to_array(stats)
        if st.shape != (5, C, H, W):
            raise ValueError(f"stats must be 5 planes of {(C, H, W)}, not {st.shape}")
        d = self.device
        bg = None
        if guides is not None:
            gg, _ = check_stack(guides, guide_scale, H, W, np.float32)
            bg = d.to_device(gg) if gg.size else None
        bb, bs, bo = d.to_device(b), d.to_device(st), d.empty(4 * C * H * W)
        if C * H * W:
            self.enqueue(bs, bb, bo, (C, H, W), guides=bg,
                         guide_scale=None if bg is None else guide_scale,
                         guide_features=guide_features, aov_map=aov_map)
        return d.read(bo, (C, H, W))
