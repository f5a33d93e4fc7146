"""The steps after stage 4, on the host, in order: remodulation (albedo demodulation multiplied
back), the OIDN finisher, storing the denoised channels into the frame's image, and the
confidence AOV. Each declares what it asks of a band (nothing: they run on the whole frame
after the bands are put together) and applies to one pass of one frame.
"""
from __future__ import annotations

import json
import logging
import time

import numpy as np

from quieten import exr, provenance
from quieten import guides as qguides
from quieten.errors import printable
from quieten.finish import finish, mix_own, split_guides
from quieten.method import MIN_COUNT
from quieten.shot.inputs import crop, own_pass
from quieten.shot.job import MISSING_HANDLES_ATTRIBUTE
from quieten.stages import Needs

log = logging.getLogger(__name__)


class HostStep:
    """A step on the host after the bands are put together: it asks nothing of a band."""
    @staticmethod
    def needs(plan, p, motion_y: float = 0.0) -> Needs:
        return Needs()

    @staticmethod
    def reads_confidence(settings) -> bool:
        """Whether ``apply`` reads stage 2b's confidence (else the run does not read it back)."""
        return False


class Remodulate(HostStep):
    """--demodulate: the pass was denoised divided by albedo; multiply it back."""
    @staticmethod
    def enabled(plan, settings) -> bool:
        return settings.demodulate is not None

    @staticmethod
    def apply(plan, settings, fi, p, d, confidence):
        return d if fi.factors is None else qguides.remodulate(d, fi.factors[p.name])


class OidnFinish(HostStep):
    """--finish oidn: Intel Open Image Denoise with the frame's albedo and normal."""
    @staticmethod
    def enabled(plan, settings) -> bool:
        return settings.finish != "none"

    @staticmethod
    def reads_confidence(settings) -> bool:
        return settings.finish_fallback == "oidn"

    @staticmethod
    def apply(plan, settings, fi, p, d, confidence):
        albedo, normal = split_guides(fi.guides, plan.guides)
        cw = p.weighting
        done = finish(settings.finish, d[:cw], albedo, normal, settings.finish_quality)
        if settings.finish_fallback == "oidn" and confidence is not None \
                and np.any(~(confidence >= MIN_COUNT)):
            # where few samples were accepted the blend holds the frame's own noise inside a
            # clean image: OIDN on the whole raw frame does better there (docs/hard_shots.md)
            raw = own_pass(plan, fi, p)
            raw = np.where(np.isfinite(raw), raw, d[:cw])   # outside its data window
            mine = finish(settings.finish, raw, albedo, normal, settings.finish_quality)
            done = mix_own(done, mine, confidence)
        if cw == d.shape[0]:
            return done
        # light AOVs bypass OIDN, which is not linear (one network per image): they keep stage
        # 4's result and stay composable among themselves; the beauty is finished (logged once
        # by make_plan: it then no longer equals their sum exactly)
        return np.concatenate([np.asarray(done, np.float32), d[cw:]])


class Store(HostStep):
    """The denoised channels into the frame's image, cut to the part's own data window; alpha
    (HALF, FLOAT or UINT) and every other channel keep the bits they were read with."""
    @staticmethod
    def enabled(plan, settings) -> bool:
        return True

    @staticmethod
    def apply(plan, settings, fi, p, d, confidence):
        part = fi.image.locate(p.name)[0]
        cw = p.weighting
        fi.image.set_channels(p.channels[:cw], crop(d[:cw], plan.data_window, part.data_window),
                              part.index)
        at = cw
        for a in p.aovs:  # each light AOV into its own layer and part
            apart = fi.image.locate(a.name)[0]
            n = len(a.channels)
            fi.image.set_channels(a.channels, crop(d[at:at + n], plan.data_window,
                                                   apart.data_window), apart.index)
            at += n
        return d


class ConfidenceAOV(HostStep):
    """--confidence-aov: the effective number of temporal samples each pixel used, as a channel
    beside the pass (confidence_channel), so a lighter sees where the temporal
    stages helped."""
    @staticmethod
    def enabled(plan, settings) -> bool:
        return settings.confidence_aov

    @staticmethod
    def reads_confidence(settings) -> bool:
        return True

    @staticmethod
    def apply(plan, settings, fi, p, d, confidence):
        if confidence is None:  # no acceptance ran: every pixel used only its own sample
            confidence = np.ones((plan.height, plan.width), np.float32)
        part = fi.image.locate(p.name)[0]
        fi.image.add_channel(confidence_channel(p.name),
                             crop(confidence, plan.data_window, part.data_window), part=part.index)
        return d


STEPS = (Remodulate, OidnFinish, Store, ConfidenceAOV)


def needs_confidence(plan, settings) -> bool:
    """Whether an enabled step reads the confidence (finish_frame's ``confidence``)."""
    return any(st.enabled(plan, settings) and st.reads_confidence(settings) for st in STEPS)


def finish_frame(plan, settings, fi, denoised: dict, confidence: dict) -> None:
    """Every enabled step, in order, on every pass of the frame ``fi``."""
    steps = [st for st in STEPS if st.enabled(plan, settings)]
    for p in plan.passes:
        d = denoised[p.name]
        for st in steps:
            d = st.apply(plan, settings, fi, p, d, confidence.get(p.name))


def confidence_channel(pass_name: str) -> str:
    """The output channel ``--confidence-aov`` writes for a pass (read back by quieten.report)."""
    return f"{pass_name}.quieten_confidence" if pass_name else "quieten.confidence"


# Each output frame's header: the seconds its denoising took on the device (JSON, read back by
# quieten.report); the settings are in the ``quieten`` attribute (quieten.exr).
TIMING_ATTRIBUTE = "quieten.timing"
# a frame whose motion quieten estimated (quieten.shot.cameras), not the renderer's: how
MOTION_ESTIMATED_ATTRIBUTE = "quieten.motion_estimated"


def write_frame(settings, device_name: str, image, path, frame, seconds,
                missing_handles=None, inputs=None, estimated=None) -> int:
    """Frame ``frame``'s finished image written atomically to ``path``, with the settings
    record, its inputs (quieten.provenance: file names and sizes), the handles it lacked, how
    its motion was estimated (``estimated``, a line) and (--record-timing) its denoising time
    in its header."""
    t0 = time.perf_counter()
    extra = {provenance.INPUTS_ATTRIBUTE: inputs} if inputs else {}
    if missing_handles:
        extra[MISSING_HANDLES_ATTRIBUTE] = ",".join(map(str, missing_handles))
    if estimated:
        extra[MOTION_ESTIMATED_ATTRIBUTE] = estimated
    if settings.record_timing:  # off by default: reruns and chunks write equal bytes
        extra[TIMING_ATTRIBUTE] = json.dumps({"denoise_seconds": round(seconds, 4),
                                              "device": device_name})
    exr.write_exr_atomic(image, path, extra or None,
                         settings=json.loads(settings.record()),
                         compression=settings.compression)
    log.info("frame %d written to %s (denoise %.2f s, write %.2f s)", frame, printable(path),
             seconds, time.perf_counter() - t0)
    return frame
