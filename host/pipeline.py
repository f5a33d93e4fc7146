"""The shot loop: frames in, stages in order on the device, frames out.

Reads top to bottom like the task that owns the buffers:
  1. plan     what the shot needs (which passes, whether to trace, whether to reject),
  2. device   a ring of 2r+1 frame slots allocated once,
  3. per frame: load the frames entering the window (prefetched on a thread), run stage 1 for
     each frame as it enters, then stages 2-4 per pass for the frame being written,
  4. write    the result with every other channel untouched (on a writer thread, atomically).
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
import pyopencl as cl

from quieten import exr, motion, provenance
from quieten import guides as qguides
from quieten.finish import check_finish
from quieten.nonfinite import describe as describe_nonfinite, fill_nonfinite
from quieten.device import Device
from quieten.errors import BadInputError, DeviceError, OutputError, printable
from quieten.frames import FramePattern, coinciding, frames_text, parse_frames
from quieten.progress import Progress
from quieten.settings import Settings, parse_bytes
from quieten.stages.finishing import finish_frame
from quieten.stages.stage_set import stage4
from quieten.window import Window, denoise_in_bands

log = logging.getLogger("quieten")


# ----------------------------------------------------------------------------------------- plan
@dataclass
class PassPlan:
    name: str                 # layer as the user named it
    channels: list[str]       # the channels denoised (colour without alpha), then its AOVs'
    settings: Settings
    aovs: list = field(default_factory=list)   # quieten.aovs.LightAov co-denoised with it

    @property
    def weighting(self) -> int:
        """The pass's own channels (the first ones): they alone give the weights."""
        return len(self.channels) - sum(len(a.channels) for a in self.aovs)

    @property
    def aov_map(self) -> tuple:
        """Per AOV channel (after the pass's own), the pass channel whose weights it takes."""
        return tuple(m for a in self.aovs for m in a.map)


@dataclass
class Plan:
    """What a shot needs, decided from its first frame; nothing else is modelled or run."""
    passes: list[PassPlan]
    radius: int               # largest radius of any pass: the ring holds 2*radius+1 frames
    ident: str | None         # identifier layer, None = no rejection
    id_mode: str | None       # 'distance' | 'exact' | None
    id_channels: int
    motion: str | None
    forward_given: bool
    backward_given: bool
    height: int
    width: int
    data_window: tuple = ()
    guides: list = field(default_factory=list)   # quieten.guides.Feature per guide layer
    guide_scale: np.ndarray | None = None         # unused: scales are per window (guides.window_scales)
    guide_ring: bool = False                      # stage 4 reads guides (normal-mode spatial pass)
    demodulate: str | None = None                 # albedo layer dividing the passes
    id_auto: bool = False                         # --id-mode auto: decided per frame's window
    nlm_tiles: bool | None = None                 # stage 4 in tiles (a CPU device); None: unknown

    @property
    def guide_channels(self) -> int:
        return sum(f.channels for f in self.guides)

    @property
    def trace(self) -> bool:          # stages 1-2 follow motion only when there is motion
        return self.motion is not None and self.radius > 0

    @property
    def derive_backward(self) -> bool:  # stage 1 only when the renderer gave no backward vectors
        return self.trace and not self.backward_given

    @property
    def reject(self) -> bool:
        return self.ident is not None and self.radius > 0

    @property
    def gather(self) -> bool:         # stage 2 runs when it has something to do
        return self.trace or self.reject

    def describe(self) -> list[str]:
        lines = [f"frame size {self.width}x{self.height}, window {2 * self.radius + 1} frames"]
        for p in self.passes:
            s = p.settings
            lines.append(f"pass {printable(p.name or '(default layer)')}: "
                         f"{', '.join(p.channels[:p.weighting])}; radius "
                         f"{s.radius}, window {s.window}, alpha {s.alpha}, beta {s.beta}, "
                         f"{s.blur_mode}, stage 4 {stage4(s) or 'off'}"
                         + (" (--spatial auto: off before --finish oidn)"
                            if s.spatial and stage4(s) is None else ""))
            if p.aovs:
                lines.append(f"light AOVs co-denoised with {p.name!r} (its weights, applied to "
                             "each: they still add up): "
                             + ", ".join(printable(a.name) for a in p.aovs))
        if self.motion is None:
            lines.append("no motion layer: the shot is taken as static, no tracing")
        else:
            how = "given by the renderer" if self.backward_given else "derived (stage 1)"
            lines.append(f"motion {self.motion!r}; backward vectors {how}")
        if self.ident and self.id_auto:
            lines.append(f"identifier {self.ident!r}, match mode auto: decided for each frame "
                         "from its own window (exact when every frame of it has one "
                         "integer-valued channel, else distance)")
        else:
            lines.append(f"identifier {self.ident!r}, {self.id_mode} match (fixed by the "
                         "settings)" if self.ident else "no identifier layer: no rejection")
        lines.append("guides " + ", ".join(f"{f.layer!r} ({f.kind})" for f in self.guides)
                     if self.guides else "no guide layers: stage 4 on colour alone")
        if self.guide_ring:
            lines.append("guide bandwidths: computed for each frame from the mean spread over "
                         "its own window of frames (not fixed in the settings)")
        if self.demodulate:
            lines.append(f"passes demodulated by {self.demodulate!r}")
        return lines


def _denoised_channels(image: "exr.ExrImage", layer: str) -> list[str]:
    part, channels = image.locate(layer)
    # Alpha is coverage, not light: it passes through untouched.
    if len(channels) == 4 and channels[3].rsplit(".", 1)[-1] in ("A", "a"):
        channels = channels[:3]
    uint = [c for c in channels if part.channel_types.get(c) == exr.OpenEXR.UINT]
    if uint:  # integer ids are not light: averaging them would round and mix them
        raise BadInputError(f"{image.path}: pass {layer!r} has UINT channel(s) "
                            f"{', '.join(map(repr, uint))} (integer ids or masks): they are "
                            "copied as read, not denoised; use it with --id, or name a colour pass")
    return channels


def _log_compression(first: "exr.ExrImage", policy: str) -> None:
    """One line per part whose output codec differs from its input's, with the flag."""
    for part in first.parts:
        was = part.compression
        now = exr.output_compression(was, policy)
        if now != was:
            why = ("so that the channels and parts not denoised keep their bits "
                   "(--compression keep keeps it)" if policy == exr.WHEN_NEEDED
                   else f"(--compression {policy})")
            log.info("%s: %s written as %s %s", printable(part.label()), exr.codec_name(was),
                     exr.codec_name(now), why)


def make_plan(settings: Settings, first: "exr.ExrImage", path) -> Plan:
    passes = []
    for name in settings.passes:
        ps = settings.for_pass(name)
        if ps.pass_overrides.get(name) is not None and ps.pass_overrides[name].skip:
            continue
        passes.append(PassPlan(name, _denoised_channels(first, name), ps))
    if not passes:
        raise BadInputError("every requested pass is marked skip: nothing to denoise")
    from quieten import aovs as qaovs
    qaovs.resolve(settings, first, passes)   # --light-aov: appended to the first pass
    radius = max(p.settings.radius for p in passes) if settings.temporal else 0
    if not settings.temporal:
        for p in passes:
            p.settings = _replace(p.settings, radius=0)
    h, w = first.data_window_shape(passes[0].name)
    window = first.locate(passes[0].name)[0].data_window
    ident, id_mode, id_ch, id_auto = settings.ident, None, 0, False
    if ident is not None:
        ids = first.get_pass(ident)
        id_ch = min(ids.shape[0], 3)
        id_mode = settings.id_mode
        if id_mode == "auto":  # per frame's window (ShotDenoiser.run); the stages start with:
            id_mode, id_auto = "distance", True
    fwd_given = bwd_given = False
    if settings.motion is not None:
        conv = motion.convention(settings.motion_convention)
        layer = first.get_pass(settings.motion)
        if layer.shape[0] < conv.channels:
            raise BadInputError(f"{path}: motion layer {settings.motion!r} has {layer.shape[0]} "
                                f"channels, convention {conv.name!r} needs {conv.channels}")
        fwd_given, bwd_given = conv.has_forward, conv.has_backward
        if not fwd_given:
            raise BadInputError(f"motion convention {conv.name!r} carries no forward vectors")
    check_finish(settings.finish, settings.finish_quality)  # missing pyoidn: before any frame
    names = qguides.find_guides(first.layers()) if settings.guides is None else list(settings.guides)
    feats = qguides.features(first, names) if names else []
    scale = None  # per written frame, from its window (qguides.window_scales)
    guide_ring = bool(feats) and any(p.settings.rules == "normal" and stage4(p.settings)
                                     for p in passes)
    if settings.finish != "none" and any(p.aovs for p in passes):
        log.warning("--finish %s: the light AOVs bypass it (it is not linear): they keep the "
                    "stages' result (stage 4's where it runs) and still add up among themselves, but no longer exactly to the "
                    "finished beauty", settings.finish)
    if settings.finish == "oidn" and not any(f.kind == "albedo" for f in feats):
        log.warning("--finish oidn without an albedo guide: OIDN sees colour alone")
    if settings.demodulate is not None:
        first.get_pass(settings.demodulate)  # a missing layer fails here, not on frame 1
    return Plan(passes, radius, ident, id_mode, id_ch, settings.motion, fwd_given, bwd_given, h, w,
                window, feats, scale, guide_ring, settings.demodulate, id_auto)


def _replace(s: Settings, **kw) -> Settings:
    import dataclasses
    return dataclasses.replace(s, **kw)


# ----------------------------------------------------------------------------- frames in memory
@dataclass
class FrameInputs:
    """One frame as the stages need it: planar float32 arrays, read once from disk."""
    frame: int
    image: "exr.ExrImage"
    passes: dict[str, np.ndarray]     # the channels denoised, (C, H, W)
    full: dict[str, np.ndarray]       # the whole pass as read (alpha included), for write-back
    ident: np.ndarray | None
    forward: np.ndarray | None
    forward_valid: np.ndarray | None
    backward: np.ndarray | None
    backward_valid: np.ndarray | None
    nonfinite: dict = field(default_factory=dict)  # pass -> quieten.nonfinite.Report
    bad_vectors: int = 0                           # NaN, Inf or absurd motion vectors
    guides: np.ndarray | None = None     # (G, H, W) guide planes (quieten.guides.load_guides)
    factors: dict | None = None          # pass -> demodulation factor (C, H, W)
    guide_spreads: list | None = None    # per guide feature, this frame's spread (whole frame)
    id_integer: bool = False             # one finite integer-valued identifier channel

    def band(self, y0: int, rows: int) -> "FrameInputs":
        """Rows y0..y0+rows of every per-pixel array (for a frame processed in bands)."""
        cut = lambda a: None if a is None else np.ascontiguousarray(a[..., y0:y0 + rows, :])
        return FrameInputs(self.frame, self.image, {k: cut(v) for k, v in self.passes.items()},
                           {}, cut(self.ident), cut(self.forward), cut(self.forward_valid),
                           cut(self.backward), cut(self.backward_valid), self.nonfinite,
                           self.bad_vectors, cut(self.guides), guide_spreads=self.guide_spreads,
                           id_integer=self.id_integer)

    def release_planes(self, keep_guides: bool) -> None:
        """Drop the float32 planes once the ring holds them (whole frames): what the steps after
        stage 4 read (the image, the demodulation factors, the guides for --finish) stays."""
        self.passes, self.full = {}, {}
        self.ident = self.forward = self.forward_valid = self.backward = None
        self.backward_valid = None
        if not keep_guides:
            self.guides = None

    def plane_bytes(self) -> int:
        """Bytes of the per-pixel arrays this frame holds (each underlying buffer once)."""
        arrays = list(self.passes.values()) + list(self.full.values()) + [
            self.ident, self.forward, self.forward_valid, self.backward, self.backward_valid,
            self.guides] + list((self.factors or {}).values())
        bases = {}
        for a in arrays:
            if a is not None:
                while a.base is not None and isinstance(a.base, np.ndarray):
                    a = a.base
                bases[id(a)] = a.nbytes
        return sum(bases.values())

    def max_motion_y(self) -> float:
        """Largest vertical motion of a valid vector, in pixels (what a band's halo must cover)."""
        m = 0.0
        for vec, ok in ((self.forward, self.forward_valid), (self.backward, self.backward_valid)):
            if vec is not None and ok is not None and ok.any():
                m = max(m, float(np.abs(vec[1][ok.astype(bool)]).max()))
        return m


def place(values: np.ndarray, window, canvas) -> np.ndarray:
    """``values`` (C, h, w) of data window ``window`` on the canvas window ``canvas`` (both
    ``((x0, y0), (x1, y1))`` in display-window pixel coordinates): pixels of the canvas outside
    ``window`` are NaN, missing samples for every stage (the NaN policy), not zeros."""
    if window == canvas:
        return values
    (cx0, cy0), (cx1, cy1) = canvas
    (x0, y0), (x1, y1) = window
    out = np.full(values.shape[:-2] + (cy1 - cy0 + 1, cx1 - cx0 + 1), np.nan, np.float32)
    ix0, iy0, ix1, iy1 = max(x0, cx0), max(y0, cy0), min(x1, cx1), min(y1, cy1)
    if ix0 <= ix1 and iy0 <= iy1:
        out[..., iy0 - cy0:iy1 - cy0 + 1, ix0 - cx0:ix1 - cx0 + 1] = \
            values[..., iy0 - y0:iy1 - y0 + 1, ix0 - x0:ix1 - x0 + 1]
    return out


def crop(values: np.ndarray, canvas, window) -> np.ndarray:
    """The inverse of :func:`place`: the pixels of ``window`` from a canvas-sized array."""
    if window == canvas:
        return values
    (cx0, cy0), _ = canvas
    (x0, y0), (x1, y1) = window
    return np.ascontiguousarray(values[..., y0 - cy0:y1 - cy0 + 1, x0 - cx0:x1 - cx0 + 1])


def _inside(window, canvas) -> bool:
    (x0, y0), (x1, y1) = window
    (cx0, cy0), (cx1, cy1) = canvas
    return cx0 <= x0 and cy0 <= y0 and x1 <= cx1 and y1 <= cy1


def check_windows(head) -> None:
    """Refuse (``BadInputError``, from the header alone, before any pixel is allocated) a part
    whose data window reaches more than the display window's own width or height beyond the
    display window on any side: overscan is a few percent of the frame, and a header claiming
    more would make the run allocate what its frame size does not justify."""
    (dx0, dy0), (dx1, dy1) = head.parts[0].display_window
    dw, dh = dx1 - dx0 + 1, dy1 - dy0 + 1
    for part in head.parts:
        (x0, y0), (x1, y1) = window = part.data_window
        if (x0 < dx0 - dw or y0 < dy0 - dh or x1 > dx1 + dw or y1 > dy1 + dh
                or x1 < x0 or y1 < y0):
            raise BadInputError(
                f"{head.path}: {part.label()} has data window {window} "
                f"({x1 - x0 + 1}x{y1 - y0 + 1}) for a display window "
                f"{head.parts[0].display_window} ({dw}x{dh}): a data window may reach at most "
                "the display window's own size beyond it (damaged or hostile header)")


def shot_canvas(plan: Plan, pattern: FramePattern, frames: list[int], first) -> tuple:
    """The window every frame is placed on: the union of the data windows of the passes over
    ``frames`` (headers only). A frame with another display window is another resolution, one
    whose data window is out of bounds (:func:`check_windows`) damaged: ``BadInputError``.
    A frame whose header cannot be read is left to its own read."""
    display = first.parts[0].display_window
    x0, y0 = plan.data_window[0]
    x1, y1 = plan.data_window[1]
    for f in frames:
        try:
            head = exr.read_header(pattern.path(f))
        except BadInputError:
            continue  # reported (with its frame) when the frame is read
        check_windows(head)
        if head.parts[0].display_window != display:
            (a, b), (c, d) = head.parts[0].display_window
            (e, g), (h, i) = display
            raise BadInputError(
                f"{head.path}: frame size {c - a + 1}x{d - b + 1} (display window "
                f"{head.parts[0].display_window}) differs from {first.path}: "
                f"{h - e + 1}x{i - g + 1} (display window {display})")
        for p in plan.passes:
            try:
                (a, b), (c, d) = head.locate(p.name)[0].data_window
            except BadInputError:
                continue  # an absent pass is reported when the frame is read
            x0, y0, x1, y1 = min(x0, a), min(y0, b), max(x1, c), max(y1, d)
            if p.aovs:  # every frame has them, as the first: before any frame is written
                from quieten.aovs import check_frame
                check_frame(head, p, first.path)
    return (x0, y0), (x1, y1)


def _placed_pass(image, layer, canvas) -> np.ndarray:
    part = image.locate(layer)[0]
    return place(image.get_pass(layer), part.data_window, canvas)


def load_frame(plan: Plan, settings: Settings, pattern: FramePattern, frame: int,
               image=None) -> FrameInputs:
    path = pattern.path(frame)
    image = exr.read_exr(path) if image is None else image
    canvas = plan.data_window
    passes, full, reports = {}, {}, {}
    for p in plan.passes:
        window = image.locate(p.name)[0].data_window
        if not _inside(window, canvas):
            h, w = image.data_window_shape(p.name)
            raise BadInputError(f"{path}: pass {p.name!r} is {w}x{h} with data window {window}, "
                                f"outside the shot's window {canvas} (of the frames read "
                                "when the run started)")
        raw = image.get_pass(p.name)
        own = raw[:p.weighting]
        if p.aovs:  # light AOVs: their channels after the pass's own (same data window)
            own = np.concatenate([own] + [_aov_values(image, a, window) for a in p.aovs])
        # per channel: a non-finite value is filled from its channel's finite neighbours, in its
        # own frame and data window, so that the pixel's finite channels stay a sample
        filled, reports[p.name] = fill_nonfinite(own)
        full[p.name] = place(raw, window, canvas)
        passes[p.name] = np.ascontiguousarray(place(filled, window, canvas))
    ident, id_integer = None, False
    if plan.ident is not None:
        ident = np.ascontiguousarray(_placed_pass(image, plan.ident, canvas)[:plan.id_channels],
                                     np.float32)
        if plan.id_auto:  # judged on the frame's own pixels, not the canvas's missing ones
            whole = image.get_pass(plan.ident)
            id_integer = whole.shape[0] == 1 and bool(
                np.all(np.isfinite(whole) & (whole == np.round(whole))))
    fwd = fv = bwd = bv = None
    bad_vectors = 0
    if plan.motion is not None:
        raw = image.get_pass(plan.motion)
        conv = motion.convention(settings.motion_convention)
        with np.errstate(invalid="ignore", over="ignore"):
            usable = np.isfinite(raw[:conv.channels]).all(axis=0) & (
                np.abs(raw[:conv.channels]).max(axis=0) <= motion.DEFAULT_BOUND_FACTOR
                * max(plan.height, plan.width))
        bad_vectors = int(usable.size - usable.sum())  # inside the layer's own data window
        if bad_vectors == usable.size:
            raise BadInputError(f"{path}: motion layer {plan.motion!r} has no usable vector "
                                f"(every one is NaN, Inf or longer than "
                                f"{motion.DEFAULT_BOUND_FACTOR:g}x the frame size)")
        # vectors are display-window pixel offsets: placing them moves no vector
        layer = place(raw, image.locate(plan.motion)[0].data_window, canvas)
        m = motion.to_internal(conv.name, layer[:conv.channels], zero_vectors=settings.zero_vectors)
        fwd, fv, bwd, bv = m.forward, m.forward_valid, m.backward, m.backward_valid
    g = None
    if plan.guides:
        g = qguides.load_guides(image, plan.guides) if all(
            image.locate(f.layer)[0].data_window == canvas for f in plan.guides) else \
            np.ascontiguousarray(np.concatenate(
                [_placed_pass(image, f.layer, canvas)[:f.channels] for f in plan.guides]),
                np.float32)
    spreads = qguides.feature_spreads(g, plan.guides) if plan.guide_ring else None
    factors = None
    if plan.demodulate is not None:
        albedo = _placed_pass(image, plan.demodulate, canvas)
        factors = {}
        for p in plan.passes:
            factors[p.name] = qguides.demodulation_factor(albedo, p.weighting)
            if p.aovs:  # an AOV channel: the albedo of its pass channel (the same division)
                factors[p.name] = factors[p.name][list(range(p.weighting)) + list(p.aov_map)]
            passes[p.name] = qguides.demodulate(passes[p.name], factors[p.name])
    nonfinite = {name: r for name, r in reports.items() if r.total}  # inside the data window
    return FrameInputs(frame, image, passes, full, ident, fwd, fv, bwd, bv, nonfinite,
                       bad_vectors, guides=g, factors=factors, guide_spreads=spreads,
                       id_integer=id_integer)


def _aov_values(image, aov, window) -> np.ndarray:
    """A light AOV's denoised channels (C, h, w) float32, checked against its pass's window."""
    part = image.locate(aov.name)[0]
    if part.data_window != window:
        raise BadInputError(f"{image.path}: light AOV {aov.name!r} has data window "
                            f"{part.data_window}, its pass {window}")
    return image.get_channels(aov.channels, part.index)


# ------------------------------------------------------------------------ memory and bands
def device_bytes(plan: Plan, rows: int | None = None) -> int:
    """Device memory a shot needs for frames of ``rows`` rows (default: whole frames): the
    ring of 2r+1 frames and what every stage declares (quieten.stages.Needs)."""
    from quieten.stages.stage_set import bytes_per_pixel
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
        import ctypes
        ctypes.CDLL("libc.so.6").mallopt(-3, 2 ** 20)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


def resident_bytes() -> int:
    """This process's resident memory now (VmRSS; 0 where /proc is absent)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


@dataclass
class MemoryBudget:
    """Every buffer of a run, counted so that the logged peak is the measured one (issue 28):
    the process's baseline (Python, OpenCL, programs), each decoded frame in flight (the whole
    file as read), each frame's float32 planes while they live on the host (whole frames: from
    the read until the ring holds them; bands: the window's frames for every band), the output
    (the denoised planes and their stored copy) and the device ring and scratch, which are host
    memory too where the device's memory is the host's (``unified``)."""
    baseline: int
    decoded: int          # one frame's file, decoded
    planes: int           # one frame's float32 planes (quieten.pipeline.FrameInputs.plane_bytes)
    output: int           # the denoised planes of one frame and their stored copy
    device_row: int       # device bytes per row of a band (ring + scratch)
    height: int
    size: int             # frames of the window (2r+1)
    unified: bool
    reads: int = 1 << 30  # frames the run reads: no more than these are ever in flight
    rows: int = 0
    prefetch: int = 0     # decoded frames read ahead
    pending: int = 0      # written frames waiting on the writer

    @property
    def banded(self) -> bool:
        return self.rows < self.height

    def host(self, rows: int | None = None, prefetch: int | None = None,
             pending: int | None = None) -> int:
        rows = self.rows if rows is None else rows
        p = self.prefetch if prefetch is None else prefetch
        w = self.pending if pending is None else pending
        held = min(self.size + p if rows < self.height else p + 1, self.reads)  # with planes
        # the band's copy of the window's planes (uploads in flight hold them) and its results
        band = ((self.size * self.planes + self.output) * rows // self.height
                if rows < self.height else 0)
        # + 1 decoded frame: the encoder's copy of the frame being written
        return (self.baseline + (self.in_flight(p, w) + 1) * self.decoded + held * self.planes
                + band + self.output)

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
        parts = (f"baseline {self.baseline / mib:.0f} MiB, "
                 f"{self.in_flight()} decoded frames (+ the encoder's copy) of "
                 f"{self.decoded / mib:.1f} MiB, float32 "
                 "planes of "
                 f"{min(self.size + self.prefetch if self.banded else self.prefetch + 1, self.reads)}"
                 " frames of "
                 f"{self.planes / mib:.1f} MiB, output {self.output / mib:.1f} MiB")
        if self.unified:
            return (f"memory bound: peak {self.peak() / mib:.1f} MiB resident ({parts}, device "
                    f"ring and scratch {self.device() / mib:.1f} MiB: the device's memory is "
                    "the host's)")
        return (f"memory bound: peak {self.host() / mib:.1f} MiB resident on the host ({parts}); "
                f"device memory bound {self.device() / mib:.1f} MiB")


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
    rows = device_cap // max(budget.device_row, 1)
    if cap is not None:
        band = budget.size * budget.planes + budget.output  # host bytes of a whole-frame band
        fixed = budget.host(h - 1, p, w) - band * (h - 1) // h
        per_row = band / h + (budget.device_row if budget.unified else 0)
        rows = min(rows, int((cap - fixed) // per_row))
        if not budget.unified and fixed > cap:
            rows = 0
    rows = min(rows, h)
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
    from quieten.stages.stage_set import halo_rows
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
        self.guide_scale = plan.guide_scale if plan.guide_ring else None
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


# ----------------------------------------------------------------------------------- the run
@dataclass
class RunResult:
    written: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    requested: list[int] = field(default_factory=list)
    launches: dict[str, int] = field(default_factory=dict)
    plan: Plan | None = None
    seconds: float = 0.0

    @property
    def complete(self) -> bool:
        return set(self.written) | set(self.skipped) >= set(self.requested)


def _sequence_step(frames: list[int]) -> int:
    if len(frames) < 2:
        return 1
    return math.gcd(*[b - a for a, b in zip(frames, frames[1:])]) or 1


def _check_output(settings: Settings, inp: FramePattern, out: FramePattern, existing: list[int],
                  writes: list[int]) -> bool:
    """Refuse (exit 2, naming the file) an output frame that is an input frame on disk, whatever
    the spelling: same resolved path or same file (device and inode; symlinks, hard links).
    With --overwrite-input a frame may replace its own input (True: the run overwrites its
    inputs, and ``_check_overwrite_input``'s rules apply), never another frame's."""
    hits = coinciding({g: inp.path(g) for g in existing}, {f: out.path(f) for f in writes})
    for f, g in hits:
        if not settings.overwrite_input or f != g:
            same = "is" if f == g else f"is input frame {g},"
            allow = ("pass --overwrite-input to allow it" if f == g else
                     "--overwrite-input allows a frame to replace only its own input")
            raise BadInputError(
                f"{printable(out.path(f))}: output frame {f} {same} the same file as "
                f"{printable(inp.path(g))} (output pattern {printable(out)}): refusing to "
                f"overwrite the input frames ({allow})")
    folder = out.directory if str(out.directory) else "."
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{printable(folder)}: cannot create the output folder "
                          f"({exc.strerror})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{printable(folder)}: output folder is not writable")
    return bool(hits)


def check_output_is_not_input(settings: Settings, writes: list[int]) -> None:
    """``quieten farm``, before any chunk runs: no output frame of ``writes`` is an input frame
    on disk (the check each chunk's run makes, for the whole shot at once)."""
    inp, out = FramePattern(settings.input), FramePattern(settings.output)
    _check_output(settings, inp, out, inp.existing_frames(), writes)


@dataclass
class Job:
    """What one run is asked to do: the shot's frames and step, the frames requested, the ones
    to denoise and the ones whose complete output is kept."""
    inp: FramePattern
    out: FramePattern
    existing: list[int]
    shot: list[int]
    step: int
    requested: list[int]
    todo: list[int]
    skipped: list[int]
    overwrites_input: bool = False  # an output frame is its own input (--overwrite-input)


class ShotDenoiser:
    """Owns the device, the stage programs, the ring and the order of work for one shot."""

    def __init__(self, settings: Settings, device: Device | None = None):
        self.settings = settings.validate()
        self.device = device
        self.launches: dict[str, int] = {"backward_vectors": 0, "temporal_gather": 0,
                                         "acceptance": 0, "temporal_blend": 0,
                                         "spatial_filter": 0}

    def run(self, progress: Progress | None = None) -> RunResult:
        t_start = time.perf_counter()
        exr.use_cpus()   # EXR chunks decoded and encoded on every CPU the job may use
        return_freed_memory()
        job = self._job()
        result = self.result = RunResult(requested=job.requested, skipped=job.skipped)
        if not job.todo:
            result.seconds = time.perf_counter() - t_start
            return result
        plan, first = self._plan(job)
        result.plan = plan
        budget = self._budget(plan, job, first)
        del first  # the loop reads it again: held here it would be one more decoded frame
        rows = budget.rows
        window = Window(self.device, dataclasses.replace(plan, height=rows), self.launches)
        log.info("device memory %.1f MiB (ring of %d frames %.1f MiB)%s",
                 device_bytes(window.plan) / 2 ** 20, window.size, window.ring.nbytes() / 2 ** 20,
                 f"; frames processed in bands of {rows} rows" if rows < plan.height else "")
        log.info("%s", budget.describe())
        self._denoise_frames(job, plan, window, result, progress or Progress(len(job.todo)),
                             budget)
        result.launches = dict(self.launches)
        result.seconds = time.perf_counter() - t_start
        log.info("%d frame(s) written in %.2f s", len(result.written), result.seconds)
        return result

    # ------------------------------------------------------------------ what the run is to do
    def _job(self) -> Job:
        """The frames: the shot's range and step, the requested ones (each on disk and in the
        shot), and which of them a --skip-existing run keeps (complete, same settings)."""
        s = self.settings
        inp, out = FramePattern(s.input), FramePattern(s.output)
        existing = inp.existing_frames()
        for g in existing:  # a FIFO named like a frame would block the header scan forever
            exr.check_regular_file(inp.path(g))
        have = set(existing)
        shot, step = shot_frames(s, inp, existing)
        requested = parse_frames(s.frames) if s.frames else list(shot)
        missing = [f for f in requested if f not in have]
        if missing:
            on_disk = f"{existing[0]}-{existing[-1]}" if existing else "none"
            raise BadInputError(f"{inp.path(missing[0])}: requested frame {missing[0]} does not "
                                f"exist (frames on disk: {on_disk})")
        outside = [f for f in requested if f not in set(shot)]
        if outside:
            raise BadInputError(f"{inp.path(outside[0])}: requested frame {outside[0]} is not a "
                                f"frame of the shot range {frames_text(shot)}")
        overwrites = _check_output(s, inp, out, existing, requested)
        record = json.loads(s.record())
        todo, skipped = [], []
        for f in requested:
            why = _existing_output_problem(out.path(f), record, inp) if s.skip_existing else "-"
            if why is None:
                skipped.append(f)
            else:
                if why not in ("-", "absent"):
                    log.warning("frame %d: existing output %s is redone: %s", f,
                                printable(out.path(f)), printable(why))
                todo.append(f)
        if skipped:
            log.info("skipping %d frame(s) whose output exists: %s", len(skipped),
                     frames_text(skipped))
        _remove_stale_temps(out, todo)
        return Job(inp, out, existing, shot, step, requested, todo, skipped, overwrites)

    def _plan(self, job: Job) -> tuple[Plan, "exr.ExrImage"]:
        """The plan from the first frame to denoise, placed on the canvas of every frame on
        disk (a chunk of a farm job places its frames as the whole shot would), logged; the
        device opened."""
        s = self.settings
        check_windows(exr.read_header(job.inp.path(job.todo[0])))  # before its pixels are read
        first = exr.read_exr(job.inp.path(job.todo[0]))
        plan = make_plan(s, first, job.inp.path(job.todo[0]))
        canvas = shot_canvas(plan, job.inp, job.existing, first)   # headers only, ~1 ms a frame
        if canvas != plan.data_window:
            (x0, y0), (x1, y1) = canvas
            plan = dataclasses.replace(plan, data_window=canvas, height=y1 - y0 + 1,
                                       width=x1 - x0 + 1)
            log.info("data windows differ between frames: each frame is placed on their union "
                     "%s (display-window pixels; outside its own data window a frame has no "
                     "samples) and written back with its own data window", canvas)
        for line in plan.describe():
            log.info("%s", line)
        _log_compression(first, s.compression)
        if plan.motion is None and plan.radius > 0:
            from quieten.recognise import unused_motion_warning
            unused_motion_warning(s, first, log)
        if self.device is None:
            self.device = Device(s.device, vector_width=s.vector_width)
        elif s.vector_width is not None:
            self.device.set_vector_width(s.vector_width)
        log.info("device %s", self.device.info.describe())
        log.info("device shape: %s", self.device.shape.describe())
        from quieten.stages.nlm_filter import CPU_TILES
        plan = dataclasses.replace(plan, nlm_tiles=CPU_TILES and self.device.shape.group is None)
        return plan, first

    def _windows(self, job: Job, plan: Plan) -> tuple[dict, list[int], dict]:
        """Each frame to denoise -> the frames of its window on disk (the frames of the shot
        range within r steps, each of which must be on disk unless --allow-missing-handles),
        the order frames are first needed in, and each frame's missing handles."""
        s, have, in_shot, step = self.settings, set(job.existing), set(job.shot), job.step
        span = {f: [f + k * step for k in range(-plan.radius, plan.radius + 1)
                    if f + k * step in in_shot] for f in job.todo}
        absent = {f: [g for g in span[f] if g not in have] for f in job.todo}
        absent = {f: a for f, a in absent.items() if a}
        if absent:
            f0 = min(absent)
            g0 = absent[f0][0]
            if not s.allow_missing_handles:
                raise BadInputError(
                    f"{job.inp.path(g0)}: handle frame {g0} of frame {f0} is missing (shot range "
                    f"{frames_text(job.shot)}); render it first, or pass --allow-missing-handles "
                    "to denoise without it (the output then differs from a run that has it)")
            gone = sorted({g for a in absent.values() for g in a})
            log.warning("--allow-missing-handles: handle frame(s) %s of the shot range are not "
                        "on disk; frame(s) %s are denoised without them (recorded in their "
                        "header as %s)", frames_text(gone), frames_text(sorted(absent)),
                        MISSING_HANDLES_ATTRIBUTE)
        needed = {f: [g for g in span[f] if g in have] for f in job.todo}
        load_order: list[int] = []
        for f in job.todo:
            load_order += [g for g in needed[f] if g not in load_order]
        if job.overwrites_input:
            _check_overwrite_input(job.inp, job.requested, load_order)
        return needed, load_order, absent

    # ------------------------------------------------------------------ the frames
    def _denoise_frames(self, job: Job, plan: Plan, window: Window, result: RunResult,
                        progress: Progress, budget: MemoryBudget) -> None:
        """Each frame in turn: its window loaded (each frame read once, prefetched), stages
        1-4 on the device (whole or in bands), the steps after them, written on a thread."""
        s, step = self.settings, job.step
        needed, load_order, absent = self._windows(job, plan)
        sizes = provenance.input_sizes(job.inp, load_order)  # before any write (docs/farm.md)
        banded = window.plan.height < plan.height
        reader = ThreadPoolExecutor(1, thread_name_prefix="quieten-read")
        writer = ThreadPoolExecutor(1, thread_name_prefix="quieten-write")
        pending_reads, pending_writes, frames = {}, [], {}
        # with overlap, the next frames decode and the last result encodes while the device
        # works; as many as the memory budget allows (fit_memory)
        prefetch, max_pending_writes = budget.prefetch, budget.pending
        keep_guides = s.finish != "none"   # the finisher reads the centre frame's guides
        next_read = 0  # load_order[:next_read] are read or being read: each frame once per run
        try:
            for f in job.todo:
                window.evict_before(needed[f][0])
                frames = {g: fi for g, fi in frames.items() if g >= needed[f][0]}
                upto = min(max(load_order.index(g) for g in needed[f]) + 1 + prefetch,
                           len(load_order))
                while next_read < upto:
                    g = load_order[next_read]
                    pending_reads[g] = reader.submit(load_frame, plan, s, job.inp, g)
                    next_read += 1
                for g in needed[f]:
                    if g not in frames:
                        frames[g] = pending_reads.pop(g).result()
                        _log_input_defects(frames[g], plan)
                        if not banded:  # whole frames: each is uploaded once, as it enters
                            window.insert(frames[g], step, frames.get(g - step))
                            frames[g].release_planes(keep_guides)  # the ring holds them now
                t0 = time.perf_counter()
                window.choose([frames[g] for g in needed[f]])  # from its own window (farm.md)
                if banded:
                    denoised, confidence = denoise_in_bands(window, plan, frames, needed[f], f,
                                                            step)
                else:
                    denoised, confidence = window.denoise(f, step)
                finish_frame(plan, s, frames[f], denoised, confidence)
                pending_writes.append(writer.submit(
                    self._write, frames[f].image, job.out.path(f), f, time.perf_counter() - t0,
                    absent.get(f), provenance.inputs_attribute(job.inp, needed[f], sizes)))
                # a bounded number of frames wait on the writer: memory stays O(window)
                while len(pending_writes) > max_pending_writes:
                    result.written.append(pending_writes.pop(0).result())
                    progress.update(len(result.written))
            while pending_writes:
                result.written.append(pending_writes.pop(0).result())
                progress.update(len(result.written))
        except cl.Error as exc:
            raise DeviceError(f"device failure on {self.device.info.name}: {exc}") from exc
        finally:
            for fut in pending_reads.values():
                fut.cancel()
            reader.shutdown(wait=True, cancel_futures=True)
            writer.shutdown(wait=True)
            # a run that fails still reports the frames it did write (farm.run_chunk)
            for fut in pending_writes:
                if not fut.cancelled() and fut.exception() is None:
                    result.written.append(fut.result())
        progress.done()

    def _budget(self, plan: Plan, job: Job, first) -> MemoryBudget:
        """The run's memory: every buffer counted (MemoryBudget), then the frames in flight and
        the band rows that fit --max-memory (the process), --max-device-memory, the device's
        memory and its largest allocation; decided before the ring or any frame is allocated."""
        s, info = self.settings, self.device.info
        decoded = first_bytes(first)
        baseline = max(resident_bytes() - decoded, 0)
        fi = load_frame(plan, s, job.inp, job.todo[0], image=first)  # its planes, measured
        planes = fi.plane_bytes()
        del fi
        px = plan.height * plan.width
        output = 2 * 4 * px * sum(len(p.channels) + 1 for p in plan.passes)
        reads = len({f + k * job.step for f in job.todo for k in range(-plan.radius,
                                                                          plan.radius + 1)}
                    & set(job.existing))
        budget = MemoryBudget(baseline, decoded, planes, output, device_bytes(plan, 1),
                              plan.height, 2 * plan.radius + 1, info.host_unified, reads)
        device_cap = int(0.8 * info.global_mem)
        if s.max_device_memory:
            device_cap = min(device_cap, parse_bytes(s.max_device_memory))
        cap = parse_bytes(s.max_memory) if s.max_memory else None
        # bands need their halo (the still shot's; motion widens it per frame, denoise_in_bands)
        min_rows = min(max(16, 2 * band_halo(plan, 0.0) + 1), plan.height)
        budget = fit_memory(budget, cap, device_cap, s.io_overlap, min_rows)
        rows = budget.rows
        while rows > 16 and largest_buffer(plan, rows) > info.max_alloc:
            rows -= max(rows // 16, 1)
        if largest_buffer(plan, rows) > info.max_alloc:
            raise BadInputError(f"the device's largest allocation {info.max_alloc / 2 ** 20:.1f} "
                                "MiB is too small for bands of 16 rows of this shot")
        return dataclasses.replace(budget, rows=rows)

    def _write(self, image, path, frame, seconds, missing_handles=None, inputs=None) -> int:
        t0 = time.perf_counter()
        extra = {provenance.INPUTS_ATTRIBUTE: inputs} if inputs else {}
        if missing_handles:
            extra[MISSING_HANDLES_ATTRIBUTE] = ",".join(map(str, missing_handles))
        if self.settings.record_timing:  # off by default: reruns and chunks write equal bytes
            extra[TIMING_ATTRIBUTE] = json.dumps({"denoise_seconds": round(seconds, 4),
                                                  "device": self.device.info.name})
        exr.write_exr_atomic(image, path, extra or None,
                             settings=json.loads(self.settings.record()),
                             compression=self.settings.compression)
        log.info("frame %d written to %s (denoise %.2f s, write %.2f s)", frame, printable(path),
                 seconds, time.perf_counter() - t0)
        return frame


def confidence_channel(pass_name: str) -> str:
    """The output channel ``--confidence-aov`` writes for a pass (read back by quieten.report)."""
    return f"{pass_name}.quieten_confidence" if pass_name else "quieten.confidence"


# Each output frame's header: the seconds its denoising took on the device (JSON, read back by
# quieten.report); the settings are in the ``quieten`` attribute (quieten.exr).
TIMING_ATTRIBUTE = "quieten.timing"


def _log_input_defects(fi: FrameInputs, plan: Plan) -> None:
    """Say per frame what the NaN policy did (quieten.nonfinite: each non-finite value filled
    from its channel's finite neighbours, or left as a missing sample, never spread)."""
    for p in plan.passes:
        report = fi.nonfinite.get(p.name)
        if report is not None and report.total:
            log.warning("frame %d: pass %r: %s", fi.frame, p.name,
                        describe_nonfinite(report, p.channels))
    if fi.bad_vectors:
        log.warning("frame %d: %d motion vector(s) in %r are NaN, Inf or absurd: those pixels "
                    "are not traced", fi.frame, fi.bad_vectors, plan.motion)


def first_bytes(image) -> int:
    """Decoded size of one frame's file (all parts and channels), for the memory statement."""
    return sum(part.pixels(name).nbytes for part in image.parts for name in part.channel_types)


def _remove_stale_temps(out: FramePattern, frames: list[int]) -> None:
    """Delete temp files a killed run left beside the frames this run is about to write: only
    those whose writer is gone (``exr.remove_stale_temp``: the lock its writer held can be
    taken; the age rule, STALE_TEMP_S, where there are no locks: docs/farm.md). A live
    writer's temp is never touched, whatever PID namespace or container it runs in."""
    folder = out.directory if str(out.directory) else None
    names = {out.path(f).name for f in frames}
    try:
        entries = os.listdir(folder or ".")
    except OSError:
        return
    for entry in entries:
        if not entry.startswith(exr.TEMP_PREFIX):
            continue
        for n in names:
            if entry.startswith(f"{exr.TEMP_PREFIX}{n}."):
                if exr.remove_stale_temp(folder or ".", entry, n, STALE_TEMP_S):
                    log.info("removed %s, left by an interrupted run", printable(entry))
                break


# ----------------------------------------------------------------- the farm contract (docs/farm.md)
MISSING_HANDLES_ATTRIBUTE = "quieten.missing_handles"  # frames a --allow-missing-handles run lacked
STALE_TEMP_S = 3600.0  # a temp whose lock cannot tell (no locks, another host) is stale after this


def shot_frames(s: Settings, inp: FramePattern, existing: list[int]) -> tuple[list[int], int]:
    """(the shot's frames, its step): from ``--shot-range`` / ``[shot] range`` when given, else
    the frames on disk (said in the log: a handle frame not rendered yet is then invisible)."""
    if s.shot_range is not None:
        shot = parse_frames(s.shot_range)
        step = _sequence_step(shot)
        log.info("shot range %s (step %d) from the settings", frames_text(shot), step)
        return shot, step
    if not existing:
        raise BadInputError(f"{inp}: no frames found")
    step = _sequence_step(existing)
    for a, b in zip(existing, existing[1:]):
        if b - a > step:
            raise BadInputError(f"{inp.path(a + step)}: frame missing in the middle of the "
                                f"sequence ({existing[0]}-{existing[-1]}x{step})")
    log.info("shot range %d-%dx%d from the frames on disk (no --shot-range or [shot] range: "
             "a frame whose handles are not rendered yet is denoised without them)",
             existing[0], existing[-1], step)
    return existing, step


def _existing_output_problem(path, record: dict, inp: FramePattern) -> str | None:
    """None when ``--skip-existing`` may keep ``path``; else why it is redone ('absent' when
    there is no file): it must decode whole and carry this version's and these settings'
    record, and no handle frame it was denoised without may exist now."""
    from quieten.version import __version__
    if not path.is_file():
        return "absent"
    problem = exr.output_problem(path)
    if problem is not None:
        return f"incomplete or unreadable ({problem})"
    attr = exr.recorded_attribute(path)
    if attr is None:
        return "it carries no quieten record (not written by quieten)"
    if attr.get("version") != __version__:
        return f"written by quieten {attr.get('version')}, this is {__version__}"
    if attr.get("settings") != record:
        theirs = attr.get("settings") or {}
        diff = sorted(k for k in set(theirs) | set(record) if theirs.get(k) != record.get(k))
        return f"written with other settings ({', '.join(diff)})"
    lacked = exr.read_header(path).parts[0].header.get(MISSING_HANDLES_ATTRIBUTE)
    if lacked:
        lacked = lacked.decode() if isinstance(lacked, bytes) else str(lacked)
        now = [int(g) for g in lacked.split(",") if g.strip() and inp.path(int(g)).is_file()]
        if now:
            return f"denoised without handle frame(s) {frames_text(now)}, which exist now"
    return None


def _check_overwrite_input(inp: FramePattern, requested: list[int], reads: list[int]) -> None:
    """--overwrite-input is safe only when every frame read is read before this run replaces
    it: no handle frame outside the run (another run may have replaced it already) and no
    input that a quieten run has already replaced."""
    outside = sorted(set(reads) - set(requested))
    if outside:
        raise BadInputError(
            f"--overwrite-input: frame(s) {frames_text(outside)} are read as handles but not "
            "written by this run, and another run over them may already have replaced them "
            "with denoised frames; denoise the whole shot in one run, or write to another "
            "output pattern")
    for g in reads:
        path = inp.path(g)
        if exr.QUIETEN_ATTRIBUTE in exr.read_header(path).parts[0].header:
            raise BadInputError(
                f"{path}: --overwrite-input, but this input was written by quieten (header "
                f"attribute {exr.QUIETEN_ATTRIBUTE!r}): it is already denoised (an earlier "
                "overwrite run); restore the renders first")


def denoise(settings: Settings, device: Device | None = None,
            progress: Progress | None = None) -> RunResult:
    """Denoise a shot as ``quieten denoise`` does; returns what was written."""
    return ShotDenoiser(settings, device).run(progress)
