"""The stages of one shot on the device, in order, on the pipeline's frame ring.

``StageSet`` owns the stage objects (one program each, built once) and the work buffers of
each pass (samples, masks, stats, blend, output: allocated once per shot). The pipeline calls
``backward_vectors`` as each frame enters the ring and ``denoise_pass`` for each written frame.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from quieten.settings import stage4
from quieten.stages import nlm_filter
from quieten.stages.backward_vectors import BackwardOptions, BackwardVectors
from quieten.stages.acceptance import Acceptance
from quieten.stages.spatial_filter import SpatialFilter
from quieten.stages.temporal_blend import TemporalBlend
from quieten.stages.temporal_gather import GatherOptions, TemporalGather


def uses_nlm(s) -> bool:
    """Whether a pass's stage 4 is the NLM filter."""
    return stage4(s) == "nlm"


def accepts(s) -> bool:
    """Acceptance (stage 2b) runs in the normal rules whenever there are temporal samples, and
    at radius 0 before a stage 4, whose variance is then the frame's own spatial noise estimate
    (its noise_var: with no other frame stage 4 would otherwise have nothing to normalise by)."""
    if s.rules != "normal" or s.accept == "off":
        return False
    return s.radius > 0 or stage4(s) is not None


def pass_stages(p) -> list:
    """The stage classes one pass runs, in order (stage 2 owns the gathered window also when a
    static shot copies it without a kernel)."""
    s = p.settings
    last = {"nlm": [nlm_filter.NLMFilter], "goddard": [SpatialFilter], None: []}[stage4(s)]
    return [TemporalGather] + ([Acceptance] if accepts(s) else []) + [TemporalBlend] + last


def bytes_per_pixel(plan) -> int:
    """Device bytes per pixel of every stage's work buffers, all passes and stage 1."""
    total = sum(st.needs(plan, p).bytes_per_pixel for p in plan.passes for st in pass_stages(p))
    return total + (BackwardVectors.needs(plan).bytes_per_pixel if plan.derive_backward else 0)


def halo_rows(plan, motion_y: float) -> int:
    """Rows a band needs beyond its own so that they come out as in a whole frame: the reach of
    each stage in a pass's chain added up (the widest pass), and stage 1's scatter."""
    chain = max(sum(st.needs(plan, p, motion_y).halo_rows for st in pass_stages(p))
                for p in plan.passes)
    return chain + (BackwardVectors.needs(plan, motion_y).halo_rows if plan.derive_backward else 0)


STAGE4_MODES = ("auto", "tiles", "passes")  # or an int: the passes over strips of that many rows


def nlm_mode(mode) -> dict:
    """NLMFilter's arguments for a stage-4 mode: 'auto' (the device's choice: tiles on CPU
    devices), 'tiles', 'passes' (three passes over the frame as one strip) or an int (the
    passes over launch strips of that many rows, CPU devices): all give the same bits."""
    if mode == "auto":
        return {}
    if mode == "tiles":
        return {"tiles": True}
    if mode == "passes":
        return {"tiles": False, "strip_rows": 1 << 30}
    if isinstance(mode, int) and not isinstance(mode, bool) and mode >= 1:
        return {"tiles": False, "strip_rows": mode}
    raise ValueError(f"stage 4 mode must be one of {STAGE4_MODES} or a row count >= 1, "
                     f"not {mode!r}")


class _PassWork:
    """A pass's stage objects and device buffers."""

    def __init__(self, device, plan, p, stage4_mode="auto"):
        s = p.settings
        self.S = 2 * s.radius + 1
        self.C = len(p.channels)   # the pass's own channels, then its light AOVs' (if any)
        self.cw = p.weighting   # the channels that give the weights
        self.aov_map = p.aov_map
        # stage 4's joint distance reads the AOVs' own noise, which stage 3 then writes
        self.aov_stats = bool(p.aov_map) and uses_nlm(s) and s.aov_distance != "beauty"
        px = plan.height * plan.width
        self.gather = TemporalGather(device, GatherOptions(
            bilinear=s.read == "bilinear", ident_mode=plan.id_mode or "distance",
            ident_threshold=s.id_threshold, hidden=s.hidden_frames)) if plan.gather else None
        rules = s.rules
        vw = device.shape.vector_width  # lanes per work-item: the device's shape (quieten.device)
        # the Goddard rules keep the author's blend: no falloff in time there
        self.blend = TemporalBlend(device, rules=rules, vector_width=vw,
                                   time_sigma=s.time_sigma if rules == "normal" else None)
        if uses_nlm(s):
            self.spatial = nlm_filter.NLMFilter(device, search=s.search, patch=s.patch,
                                                k=s.nlm_k, firefly=s.firefly,
                                                feature_k=s.feature_k,
                                                feature_floor=s.feature_floor, vector_width=vw,
                                                joint=s.aov_distance,
                                                **nlm_mode(stage4_mode))
        else:
            self.spatial = SpatialFilter(device, K=s.window, alpha=s.alpha, beta=s.beta,
                                         blur_mode=s.blur_mode, mu=s.mu,
                                         rules=rules,
                                         texture=s.texture if s.rules == "normal" else 0.0,
                                         vector_width=vw) if stage4(s) else None
        self.samples = device.empty(self.S * self.C * px * 4)
        self.valid = device.empty(self.S * px)
        self.blend_buf = device.empty(self.C * px * 4)
        self.stats = device.empty(5 * self.C * px * 4)
        self.out = device.empty(self.C * px * 4) if self.spatial else None
        # Acceptance (stage 2b) in the normal mode whenever there are temporal samples, traced
        # or co-located (a static shot's light can change too); the Goddard rules keep the
        # author's rules untouched (the Goddard match).
        on = accepts(s)
        self.accept = Acceptance(device, vector_width=vw) if on else None
        self.score = device.empty(self.S * px * 4) if on and plan.reject and plan.gather else None
        self.weights = device.empty(self.S * px * 4) if on else None
        self.centre = device.empty(self.C * px * 4) if on else None
        self.noise_var = device.empty(self.C * px * 4) if on else None
        self.conf = device.empty(px * 4) if on else None


class StageSet:
    def __init__(self, device, plan, launches: dict[str, int], stage4_mode="auto"):
        """``stage4_mode``: how the NLM filter runs (:func:`nlm_mode`; the same bits in each)."""
        self.device, self.plan, self.launches = device, plan, launches
        h, w = plan.height, plan.width
        self.px = h * w
        nlm_mode(stage4_mode)  # refused here, whether or not a pass runs the NLM filter
        self.work = {p.name: _PassWork(device, plan, p, stage4_mode) for p in plan.passes}
        self.backward = None
        if plan.derive_backward:
            ps = plan.passes[0].settings
            self.backward = BackwardVectors(device, BackwardOptions(
                ident_mode=plan.id_mode or "distance", ident_threshold=ps.id_threshold))
            # stage 1 reads/writes whole frames; the ring slots are copied in and out of these
            self.bv_fprev = device.empty(2 * self.px * 4)
            self.bv_fvprev = device.empty(self.px)
            self.bv_idprev = device.empty(max(plan.id_channels, 1) * self.px * 4)
            self.bv_idcur = device.empty(max(plan.id_channels, 1) * self.px * 4)
            self.bv_out = device.empty(2 * self.px * 4)
            self.bv_valid = device.empty(self.px)

    def set_id_mode(self, mode: str) -> None:
        """The identifier match of the next launches ('distance' | 'exact'): --id-mode auto
        is decided per frame's window by the pipeline; each mode's program is built once."""
        for wk in self.work.values():
            if wk.gather is not None and wk.gather.options.ident_mode != mode:
                wk.gather.options = dataclasses.replace(wk.gather.options, ident_mode=mode)
        if self.backward is not None and self.backward.options.ident_mode != mode:
            self.backward.options = dataclasses.replace(self.backward.options, ident_mode=mode)

    # ------------------------------------------------------------------------ stage 1
    def backward_vectors(self, ring, slot: int, prev_slot: int | None) -> None:
        """Backward vectors of the frame in ``slot`` from the forward vectors of the one before."""
        dev = self.device  # Device.fill/copy: tracked on Oclgrind too
        back, back_ok = ring.view("backward", slot), ring.view("backward_valid", slot)
        if prev_slot is None:  # the first frame of what is loaded has no past: nothing valid
            dev.fill(back_ok.buffer, np.uint8(0), back_ok.offset, back_ok.nbytes)
            dev.fill(back.buffer, np.float32(0), back.offset, back.nbytes)
            return
        for dst, v in ((self.bv_fprev, ring.view("forward", prev_slot)),
                       (self.bv_fvprev, ring.view("forward_valid", prev_slot))):
            dev.copy(dst, v.buffer, 0, v.offset, v.nbytes)
        ident_prev = ident_cur = None
        CI = 0
        if self.plan.reject:
            CI = self.plan.id_channels
            for dst, v in ((self.bv_idprev, ring.view("ident", prev_slot)),
                           (self.bv_idcur, ring.view("ident", slot))):
                dev.copy(dst, v.buffer, 0, v.offset, v.nbytes)
            ident_prev, ident_cur = self.bv_idprev, self.bv_idcur
        self.backward.enqueue(self.bv_fprev, ident_prev, ident_cur, self.bv_out, self.bv_valid,
                              H=self.plan.height, W=self.plan.width, CI=CI,
                              forward_valid_prev=self.bv_fvprev)
        self.launches["backward_vectors"] += 1
        dev.copy(back.buffer, self.bv_out, back.offset, 0, back.nbytes)
        dev.copy(back_ok.buffer, self.bv_valid, back_ok.offset, 0, back_ok.nbytes)

    # ------------------------------------------------------------------------ stages 2-4
    def _samples_without_gather(self, ring, name: str, wk: _PassWork, slots: np.ndarray) -> None:
        """Static shot, no identifier: the samples are the co-located pixels, copied, no kernel;
        the mask filled on the device (stage 3 rewrites it each frame, so it is set each frame,
        but no host array is made and copied: issue 31, a 512x512 frame's fixed costs)."""
        dev, n = self.device, wk.C * self.px * 4
        for k, slot in enumerate(slots):
            present = slot >= 0
            if present:
                v = ring.view("values", int(slot), name)
                dev.copy(wk.samples, v.buffer, k * n, v.offset, v.nbytes)
            else:  # absent frame: zeros, so that even the zero-as-missing rules see "missing"
                dev.fill(wk.samples, np.float32(0), k * n, n)
            dev.fill(wk.valid, np.uint8(present), k * self.px, self.px)

    def denoise_pass(self, ring, p, slots: np.ndarray) -> np.ndarray:
        """Stages 2-4 for one pass of the frame at the window centre; returns (C, H, W) float32."""
        wk = self.work[p.name]
        plan, h, w = self.plan, self.plan.height, self.plan.width
        shape = (wk.S, wk.C, h, w)
        if wk.gather is not None:
            wk.gather.enqueue(ring.values[p.name], self.device.to_device(slots), ring.forward,
                              ring.forward_valid, ring.backward, ring.backward_valid,
                              ring.ident if plan.reject else None, wk.samples, wk.valid,
                              S=wk.S, C=wk.C, H=h, W=w, CI=plan.id_channels if plan.reject else 0,
                              score=wk.score)
            self.launches["temporal_gather"] += 1
        else:
            self._samples_without_gather(ring, p.name, wk, slots)
        if wk.weights is not None:
            # which gathered samples belong (stage 2b); stage 3 then counts only those
            centre_slot = int(slots[(wk.S - 1) // 2])
            wk.accept.enqueue(wk.samples, wk.valid, wk.weights, wk.centre, wk.noise_var, wk.conf,
                              S=wk.S, C=wk.C, H=h, W=w, score=wk.score,
                              ident=ring.ident if plan.reject else None, ident_slot=centre_slot,
                              CI=plan.id_channels if plan.reject else 0,
                              cw=wk.cw if wk.aov_map else None,
                              seen=getattr(ring, "seen", None))
            if wk.aov_map and p.settings.aov_accept == "joint":   # every pass's tests
                wk.accept.enqueue_joint(wk.samples, wk.valid, wk.weights, wk.conf, S=wk.S,
                                        C=wk.C, H=h, W=w, cw=wk.cw)
            if p.settings.light_match == "gain" and wk.S > 1:   # settings refuse light AOVs
                wk.accept.enqueue_light_match(wk.samples, wk.valid, wk.weights, wk.conf,
                                              S=wk.S, C=wk.C, H=h, W=w, score=wk.score,
                                              ident=ring.ident if plan.reject else None,
                                              ident_slot=centre_slot,
                                              CI=plan.id_channels if plan.reject else 0,
                                              seen=getattr(ring, "seen", None))
            self.launches["acceptance"] = self.launches.get("acceptance", 0) + 1
            wk.blend.enqueue(wk.samples, wk.valid, wk.blend_buf, wk.stats, shape,
                             weights=wk.weights, centre=wk.centre, noise_var=wk.noise_var,
                             aov_map=wk.aov_map, aov_stats=wk.aov_stats)
        else:
            wk.blend.enqueue(wk.samples, wk.valid, wk.blend_buf, wk.stats, shape,
                             aov_map=wk.aov_map, aov_stats=wk.aov_stats)
        self.launches["temporal_blend"] += 1
        if wk.spatial is None:
            return self.device.read(wk.blend_buf, (wk.C, h, w))
        # feature-guided stage 4 when the ring holds guides (normal mode only: the reference
        # mode is the author's unguided filter); they are read at the centre frame's slot
        if isinstance(wk.spatial, nlm_filter.NLMFilter):
            wk.guide_slot = int(slots[(wk.S - 1) // 2])   # kept for Window.stage4_inputs
            wk.spatial.enqueue(wk.stats, wk.blend_buf, wk.out, (wk.C, h, w),
                               guides=getattr(ring, "guides", None),
                               guide_scale=getattr(ring, "guide_scale", None),
                               guide_slot=wk.guide_slot,
                               guide_features=[f.channels for f in plan.guides],
                               aov_map=wk.aov_map)
            self.launches["spatial_filter"] += 1
            return self.device.read(wk.out, (wk.C, h, w))
        if wk.aov_map:  # quieten.aovs.resolve refuses this before any frame
            raise ValueError("light AOVs need stage 4's NLM filter")
        guides = getattr(ring, "guides", None) if wk.spatial.rules == "normal" else None
        wk.spatial.enqueue(wk.samples, wk.valid, wk.stats, wk.blend_buf, wk.out, shape,
                           guides=guides, guide_scale=getattr(ring, "guide_scale", None),
                           guide_slot=int(slots[(wk.S - 1) // 2]))
        self.launches["spatial_filter"] += 1
        return self.device.read(wk.out, (wk.C, h, w))

    def confidence(self, name: str):
        """(H, W) effective number of accepted samples of the last denoise_pass of ``name``
        (stage 2b), or None when the pass runs without acceptance."""
        wk = self.work[name]
        if wk.conf is None:
            return None
        return self.device.read(wk.conf, (self.plan.height, self.plan.width))
