"""A shot's sliding window on the device: the ring of 2r+1 frames and the stages on it.

This is the one window loop. The run (whole frames and bands) and every script drive it
through the same five calls: ``evict_before``, ``insert`` (upload, and stage 1 when the
renderer gave no backward vectors), ``choose`` (the frame's shot-level choices from its own
window, docs/farm.md), ``denoise`` (stages 2-4 of every pass) and ``samples`` (the last
gathered window of a pass, for studies). Knobs are set through the plan's Settings, never by
patching stage classes.
"""
from __future__ import annotations

import numpy as np

from quieten import guides as qguides
from quieten.device import Device
from quieten.errors import BadInputError
from quieten.shot.inputs import band_inputs
from quieten.shot.ring import FrameRing, band_halo, band_layout, device_bytes
from quieten.stages.stage_set import StageSet


class Window:
    def __init__(self, device: Device, plan, launches: dict[str, int] | None = None,
                 stage4_mode="auto"):
        """``stage4_mode``: how stage 4's NLM filter runs (quieten.stages.stage_set.nlm_mode)."""
        self.device, self.plan = device, plan
        self.launches = launches if launches is not None else {}
        for name in ("backward_vectors", "temporal_gather", "acceptance", "temporal_blend",
                     "spatial_filter"):
            self.launches.setdefault(name, 0)
        self.ring = FrameRing(device, plan)
        self.stages = StageSet(device, plan, self.launches, stage4_mode)

    @property
    def size(self) -> int:
        return self.ring.size

    def __contains__(self, frame: int) -> bool:
        return frame in self.ring.slot_of

    def evict_before(self, first_needed: int) -> None:
        self.ring.evict_before(first_needed)

    def reset(self) -> None:
        self.ring.reset()

    def insert(self, fi, step: int = 1, previous=None) -> int:
        """Upload a frame's inputs; derive its backward vectors from the frame ``step`` before
        (``previous``, its FrameInputs, decides --id-mode auto for that pair)."""
        slot = self.ring.insert(fi)
        if self.plan.derive_backward:
            if self.plan.id_auto:  # exact when the pair's frames (those present) are integer
                pair = [fi] + ([previous] if previous is not None else [])
                self.stages.set_id_mode("exact" if all(x.id_integer for x in pair) else "distance")
            self.stages.backward_vectors(self.ring, slot, self.ring.slot_of.get(fi.frame - step))
        return slot

    def choose(self, frames: list) -> None:
        """The shot-level choices of the frame whose window is ``frames`` (FrameInputs): the
        identifier match under --id-mode auto and stage 4's guide bandwidths."""
        if self.plan.id_auto:
            self.stages.set_id_mode("exact" if all(fi.id_integer for fi in frames)
                                    else "distance")
        if self.plan.guide_ring:
            self.ring.guide_scale = qguides.window_scales([fi.guide_spreads for fi in frames],
                                                          self.plan.guides)

    def denoise(self, frame: int, step: int = 1, confidence: bool = True) -> tuple[dict, dict]:
        """Stages 2-4 of every pass for ``frame`` at the window's centre: (pass -> (C, H, W)
        float32, pass -> (H, W) effective sample count or None); ``confidence`` False: the
        second dict is empty (the counts are not read back: no step of the run reads them)."""
        out, conf = {}, {}
        for p in self.plan.passes:
            out[p.name] = self.stages.denoise_pass(self.ring, p, self.ring.slots(
                frame, p.settings.radius, step))
            if confidence:
                conf[p.name] = self.stages.confidence(p.name)
        return out, conf

    def samples(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The last ``denoise``'s gathered window of pass ``name``: samples (S, C, H, W) and
        the accepted mask (S, H, W)."""
        wk = self.stages.work[name]
        H, W = self.plan.height, self.plan.width
        return (self.device.read(wk.samples, (wk.S, wk.C, H, W)),
                self.device.read(wk.valid, (wk.S, H, W), np.uint8))


    def stage4_inputs(self, name: str) -> dict:
        """What the last ``denoise`` gave pass ``name``'s NLM stage 4, read back: ``stats``
        (5, C, H, W), ``blend`` (C, H, W), ``guides`` (G, H, W) at the centre's slot (None
        without guides), ``guide_scale`` and ``guide_features`` (scripts/stage4_ab.py)."""
        wk = self.stages.work[name]
        H, W = self.plan.height, self.plan.width
        scale = getattr(self.ring, "guide_scale", None)
        guides = None
        if getattr(self.ring, "guides", None) is not None and scale is not None:
            G = np.asarray(scale).size
            guides = self.device.read(self.ring.guides, (G, H, W),
                                      offset=wk.guide_slot * G * H * W * 4)
        return {"stats": self.device.read(wk.stats, (5, wk.C, H, W)),
                "blend": self.device.read(wk.blend_buf, (wk.C, H, W)),
                "guides": guides, "guide_scale": np.asarray(scale, np.float32),
                "guide_features": [f.channels for f in self.plan.guides]}


def denoise_in_bands(window: Window, plan, settings, frames: dict, needed: list[int], f: int,
                     step: int, confidence: bool = True) -> tuple[dict, dict]:
    """Frame ``f`` of the whole-frame ``plan`` in horizontal bands of the window's height: each
    band's frames are uploaded, traced and filtered with a halo wide enough that the rows it
    owns equal a whole-frame run bit for bit. A frame whose planes are released is cut into
    each band's rows from its decoded image (quieten.shot.inputs.band_inputs)."""
    rows = window.plan.height
    motion_y = max(frames[g].max_motion_y() for g in needed)
    halo = band_halo(plan, motion_y)
    if 2 * halo + 1 > rows:
        raise BadInputError(
            f"frame {f}: motion of {motion_y:.0f} px needs bands of at least {2 * halo + 1} "
            f"rows ({device_bytes(plan, 2 * halo + 1) / 2 ** 20:.0f} MiB); raise --max-memory")
    out = {p.name: np.empty((len(p.channels), plan.height, plan.width), np.float32)
           for p in plan.passes}
    # a pass without acceptance keeps None, as a whole frame gives (not a plane of zeros)
    conf = {p.name: None for p in plan.passes} if confidence else {}
    for start, own0, own1 in band_layout(plan.height, rows, halo):
        window.reset()
        for g in needed:
            window.insert(band_inputs(plan, settings, frames[g], start, rows), step,
                          frames.get(g - step))
        window.choose([frames[g] for g in needed])  # the frame's own choice (stage 1: each pair's)
        res, res_conf = window.denoise(f, step, confidence)
        for p in plan.passes:
            out[p.name][:, own0:own1] = res[p.name][:, own0 - start:own1 - start]
            c = res_conf.get(p.name)
            if c is not None:
                if conf[p.name] is None:
                    conf[p.name] = np.zeros((plan.height, plan.width), np.float32)
                conf[p.name][own0:own1] = c[own0 - start:own1 - start]
    return out, conf

