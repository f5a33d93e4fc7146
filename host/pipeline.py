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

from quieten import exr, motion
from quieten import guides as qguides
from quieten.finish import check_finish, finish, split_guides
from quieten.device import Device
from quieten.errors import BadInputError, DeviceError, OutputError
from quieten.frames import FramePattern, parse_frames
from quieten.progress import Progress
from quieten.settings import Settings, parse_bytes

log = logging.getLogger("quieten")


# ----------------------------------------------------------------------------------------- plan
@dataclass
class PassPlan:
    name: str                 # layer as the user named it
    channels: list[str]       # the channels denoised (colour without alpha)
    settings: Settings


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
    guide_scale: np.ndarray | None = None         # (G,) 1 / (sqrt(2) h_f), from the first frame
    guide_ring: bool = False                      # stage 4 reads guides (normal-mode spatial pass)
    demodulate: str | None = None                 # albedo layer dividing the passes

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
            lines.append(f"pass {p.name or '(default layer)'}: {', '.join(p.channels)}; radius "
                         f"{s.radius}, window {s.window}, alpha {s.alpha}, beta {s.beta}, "
                         f"{s.blur_mode}, spatial {'on' if s.spatial else 'off'}")
        if self.motion is None:
            lines.append("no motion layer: the shot is taken as static, no tracing")
        else:
            how = "given by the renderer" if self.backward_given else "derived (stage 1)"
            lines.append(f"motion {self.motion!r}; backward vectors {how}")
        lines.append(f"identifier {self.ident!r}, {self.id_mode} match" if self.ident
                     else "no identifier layer: no rejection")
        lines.append("guides " + ", ".join(f"{f.layer!r} ({f.kind})" for f in self.guides)
                     if self.guides else "no guide layers: stage 4 on colour alone")
        if self.demodulate:
            lines.append(f"passes demodulated by {self.demodulate!r}")
        return lines


def _denoised_channels(image: "exr.ExrImage", layer: str) -> list[str]:
    channels = image.locate(layer)[1]
    # Alpha is coverage, not light: it passes through untouched.
    if len(channels) == 4 and channels[3].rsplit(".", 1)[-1] in ("A", "a"):
        channels = channels[:3]
    return channels


def make_plan(settings: Settings, first: "exr.ExrImage", path) -> Plan:
    passes = []
    for name in settings.passes:
        ps = settings.for_pass(name)
        if ps.pass_overrides.get(name) is not None and ps.pass_overrides[name].skip:
            continue
        passes.append(PassPlan(name, _denoised_channels(first, name), ps))
    if not passes:
        raise BadInputError("every requested pass is marked skip: nothing to denoise")
    radius = max(p.settings.radius for p in passes) if settings.temporal else 0
    if not settings.temporal:
        for p in passes:
            p.settings = _replace(p.settings, radius=0)
    h, w = first.data_window_shape(passes[0].name)
    window = first.locate(passes[0].name)[0].data_window
    ident, id_mode, id_ch = settings.ident, None, 0
    if ident is not None:
        ids = first.get_pass(ident)
        id_ch = min(ids.shape[0], 3)
        id_mode = settings.id_mode
        if id_mode == "auto":
            integer = ids.shape[0] == 1 and bool(np.all(np.isfinite(ids) & (ids == np.round(ids))))
            id_mode = "exact" if integer else "distance"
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
    scale = qguides.guide_scales(qguides.load_guides(first, feats), feats) if feats else None
    guide_ring = bool(feats) and any(p.settings.spatial and p.settings.stats_mode == "normal"
                                     for p in passes)
    if settings.finish == "oidn" and not any(f.kind == "albedo" for f in feats):
        log.warning("--finish oidn without an albedo guide: OIDN sees colour alone")
    if settings.demodulate is not None:
        first.get_pass(settings.demodulate)  # a missing layer fails here, not on frame 1
    return Plan(passes, radius, ident, id_mode, id_ch, settings.motion, fwd_given, bwd_given, h, w,
                window, feats, scale, guide_ring, settings.demodulate)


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
    nonfinite: dict = field(default_factory=dict)  # pass -> pixels with a NaN/Inf channel
    bad_vectors: int = 0                           # NaN, Inf or absurd motion vectors
    guides: np.ndarray | None = None     # (G, H, W) guide planes (quieten.guides.load_guides)
    factors: dict | None = None          # pass -> demodulation factor (C, H, W)

    def band(self, y0: int, rows: int) -> "FrameInputs":
        """Rows y0..y0+rows of every per-pixel array (for a frame processed in bands)."""
        cut = lambda a: None if a is None else np.ascontiguousarray(a[..., y0:y0 + rows, :])
        return FrameInputs(self.frame, self.image, {k: cut(v) for k, v in self.passes.items()},
                           {}, cut(self.ident), cut(self.forward), cut(self.forward_valid),
                           cut(self.backward), cut(self.backward_valid), self.nonfinite,
                           self.bad_vectors, cut(self.guides))

    def max_motion_y(self) -> float:
        """Largest vertical motion of a valid vector, in pixels (what a band's halo must cover)."""
        m = 0.0
        for vec, ok in ((self.forward, self.forward_valid), (self.backward, self.backward_valid)):
            if vec is not None and ok is not None and ok.any():
                m = max(m, float(np.abs(vec[1][ok.astype(bool)]).max()))
        return m


def load_frame(plan: Plan, settings: Settings, pattern: FramePattern, frame: int) -> FrameInputs:
    path = pattern.path(frame)
    image = exr.read_exr(path)
    passes, full = {}, {}
    for p in plan.passes:
        window = image.locate(p.name)[0].data_window
        if window != plan.data_window:
            h, w = image.data_window_shape(p.name)
            raise BadInputError(f"{path}: pass {p.name!r} is {w}x{h} with data window {window}, "
                                f"the shot's first frame is {plan.width}x{plan.height} with "
                                f"{plan.data_window}")
        full[p.name] = image.get_pass(p.name)
        passes[p.name] = np.ascontiguousarray(full[p.name][:len(p.channels)])
    ident = None
    if plan.ident is not None:
        ident = np.ascontiguousarray(image.get_pass(plan.ident)[:plan.id_channels], np.float32)
    fwd = fv = bwd = bv = None
    bad_vectors = 0
    if plan.motion is not None:
        layer = image.get_pass(plan.motion)
        conv = motion.convention(settings.motion_convention)
        with np.errstate(invalid="ignore", over="ignore"):
            usable = np.isfinite(layer[:conv.channels]).all(axis=0) & (
                np.abs(layer[:conv.channels]).max(axis=0) <= motion.DEFAULT_BOUND_FACTOR
                * max(plan.height, plan.width))
        bad_vectors = int(usable.size - usable.sum())
        if bad_vectors == usable.size:
            raise BadInputError(f"{path}: motion layer {plan.motion!r} has no usable vector "
                                f"(every one is NaN, Inf or longer than "
                                f"{motion.DEFAULT_BOUND_FACTOR:g}x the frame size)")
        m = motion.to_internal(conv.name, layer[:conv.channels], zero_vectors=settings.zero_vectors)
        fwd, fv, bwd, bv = m.forward, m.forward_valid, m.backward, m.backward_valid
    g = qguides.load_guides(image, plan.guides) if plan.guides else None
    factors = None
    if plan.demodulate is not None:
        albedo = image.get_pass(plan.demodulate)
        factors = {}
        for p in plan.passes:
            factors[p.name] = qguides.demodulation_factor(albedo, len(p.channels))
            passes[p.name] = qguides.demodulate(passes[p.name], factors[p.name])
    nonfinite = {name: int((~np.isfinite(a)).any(axis=0).sum()) for name, a in passes.items()}
    return FrameInputs(frame, image, passes, full, ident, fwd, fv, bwd, bv, nonfinite,
                       bad_vectors, guides=g, factors=factors)


# ------------------------------------------------------------------------ memory and bands
def device_bytes(plan: Plan, rows: int | None = None) -> int:
    """Device memory a shot needs for frames of ``rows`` rows (default: whole frames): the
    ring of 2r+1 frames, each pass's work buffers and stage 1's scratch."""
    px = (plan.height if rows is None else rows) * plan.width
    s = 2 * plan.radius + 1
    per_frame = sum(4 * len(p.channels) for p in plan.passes)
    if plan.reject:
        per_frame += 4 * plan.id_channels
    if plan.guide_ring:
        per_frame += 4 * plan.guide_channels
    if plan.gather:
        per_frame += 2 * (8 + 1)
    total = s * per_frame * px
    for p in plan.passes:
        sp, c = 2 * p.settings.radius + 1, len(p.channels)
        total += (sp * c * 4 + sp + c * 4 * 7) * px
        if plan.gather or plan.radius > 0:  # stage 2b: scores, weights, centre, noise, confidence
            total += (sp * 4 * 2 + c * 4 * 2 + 4 + sp * 5) * px   # + its luminance pre-pass
    if plan.derive_backward:
        total += (2 * 8 + 2 + 8 * max(plan.id_channels, 1) + 48) * px
    return total


def largest_buffer(plan: Plan, rows: int | None = None) -> int:
    px = (plan.height if rows is None else rows) * plan.width
    s = 2 * plan.radius + 1
    return max(max(s, 2 * p.settings.radius + 1) * len(p.channels) * 4 * px for p in plan.passes)


def band_halo(plan: Plan, max_motion_y: float) -> int:
    """Rows a band needs beyond the rows it owns so that they come out exactly as in a whole
    frame: the spatial window, each neighbour's traced path (r steps of at most the largest
    motion, plus a bilinear tap), stage 1's scatter reach (motion + its radius) and the
    identifier footprint's one-pixel neighbours, with two rows to spare."""
    from quieten.reference.sample_weights import BOX
    k = max(p.settings.window for p in plan.passes) // 2
    m = int(math.ceil(max_motion_y)) if plan.trace else 0
    # stage 2b's acceptance statistics are box sums of radius BOX, plus one row of noise pairs
    accept = BOX + 1 if plan.gather or plan.radius > 0 else 0
    return k + accept + plan.radius * (m + 2) + (m + 2 if plan.derive_backward else 0) + 3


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
class FrameRing:
    """2r+1 frame slots on the device, allocated once; a frame is uploaded when it enters."""

    def __init__(self, device: Device, plan: Plan):
        self.device, self.plan = device, plan
        self.size = 2 * plan.radius + 1
        h, w, s = plan.height, plan.width, self.size
        px = h * w
        self.values = {p.name: device.empty(s * len(p.channels) * px * 4) for p in plan.passes}
        self.ident = device.empty(s * plan.id_channels * px * 4) if plan.reject else None
        # stage 4's guides: (s, G, H, W), read at the centre frame's slot (quieten.stages.shot)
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

    def _upload(self, buf, slot: int, array: np.ndarray) -> None:
        a = np.ascontiguousarray(array)
        self.device.write(buf, a, slot * a.nbytes)  # Device.write: tracked on Oclgrind too

    def insert(self, fi: FrameInputs) -> int:
        if not self.free:
            raise RuntimeError("frame ring overflow (a scheduling bug)")
        slot = self.free.pop(0)
        self.slot_of[fi.frame] = slot
        for name, arr in fi.passes.items():
            self._upload(self.values[name], slot, arr)
        if self.ident is not None:
            self._upload(self.ident, slot, fi.ident)
        if self.guides is not None:
            self._upload(self.guides, slot, fi.guides)
        if self.plan.trace:
            self._upload(self.forward, slot, fi.forward)
            self._upload(self.forward_valid, slot, fi.forward_valid)
            if fi.backward is not None:
                self._upload(self.backward, slot, fi.backward)
                self._upload(self.backward_valid, slot, fi.backward_valid)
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


def _check_output(settings: Settings, inp: FramePattern, out: FramePattern) -> None:
    if inp.same_as(out) and not settings.overwrite_input:
        raise BadInputError(f"output pattern {out} is the input pattern: refusing to overwrite "
                            "the input frames (pass --overwrite-input to allow it)")
    folder = out.directory if str(out.directory) else "."
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot create the output folder ({exc.strerror})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: output folder is not writable")


class ShotDenoiser:
    """Owns the device, the stage programs, the ring and the order of work for one shot."""

    def __init__(self, settings: Settings, device: Device | None = None):
        self.settings = settings.validate()
        self.device = device
        self.launches: dict[str, int] = {"backward_vectors": 0, "temporal_gather": 0,
                                         "sample_weights": 0, "temporal_blend": 0,
                                         "spatial_filter": 0}

    def run(self, progress: Progress | None = None) -> RunResult:
        t_start = time.perf_counter()
        s = self.settings
        inp, out = FramePattern(s.input), FramePattern(s.output)
        existing = inp.existing_frames()
        if not existing:
            raise BadInputError(f"{inp}: no frames found")
        step = _sequence_step(existing)
        for a, b in zip(existing, existing[1:]):
            if b - a > step:
                raise BadInputError(f"{inp.path(a + step)}: frame missing in the middle of the "
                                    f"sequence ({existing[0]}-{existing[-1]}x{step})")
        requested = parse_frames(s.frames) if s.frames else list(existing)
        missing = [f for f in requested if f not in set(existing)]
        if missing:
            raise BadInputError(f"{inp.path(missing[0])}: requested frame {missing[0]} does not "
                                f"exist (frames on disk: {existing[0]}-{existing[-1]})")
        _check_output(s, inp, out)
        result = RunResult(requested=requested)
        todo = []
        for f in requested:
            if s.skip_existing and out.path(f).is_file():
                result.skipped.append(f)
            else:
                todo.append(f)
        if result.skipped:
            log.info("skipping %d frame(s) whose output exists: %s", len(result.skipped),
                     _frames_text(result.skipped))
        _remove_stale_temps(out, todo)
        if not todo:
            result.seconds = time.perf_counter() - t_start
            return result

        first = exr.read_exr(inp.path(todo[0]))
        plan = make_plan(s, first, inp.path(todo[0]))
        result.plan = plan
        for line in plan.describe():
            log.info("%s", line)
        if self.device is None:
            self.device = Device(s.device, vector_width=s.vector_width)
        elif s.vector_width is not None:
            self.device.set_vector_width(s.vector_width)
        log.info("device %s", self.device.info.describe())
        log.info("device shape: %s", self.device.shape.describe())
        rows = self._band_rows(plan)
        work_plan = dataclasses.replace(plan, height=rows)  # what the device holds at once
        from quieten.stages.shot import StageSet
        stages = StageSet(self.device, work_plan, self.launches)
        ring = FrameRing(self.device, work_plan)
        banded = rows < plan.height
        log.info("device memory %.1f MiB (ring of %d frames %.1f MiB)%s",
                 device_bytes(work_plan) / 2 ** 20, ring.size, ring.nbytes() / 2 ** 20,
                 f"; frames processed in bands of {rows} rows" if banded else "")
        # host: the window's decoded frames, two prefetched, two waiting on the writer
        host_frames_max = ring.size + (4 if s.io_overlap else 0)
        log.info("host memory bound: %d decoded frames of %.1f MiB (whole file as read)",
                 host_frames_max, first_bytes(first) / 2 ** 20)

        # The frames each written frame needs, in the order they are first needed.
        have = set(existing)
        window = lambda f: [f + k * step for k in range(-plan.radius, plan.radius + 1)
                            if f + k * step in have]
        load_order: list[int] = []
        for f in todo:
            for g in window(f):
                if g not in load_order:
                    load_order.append(g)
        progress = progress or Progress(len(todo))
        reader = ThreadPoolExecutor(1, thread_name_prefix="quieten-read")
        writer = ThreadPoolExecutor(1, thread_name_prefix="quieten-write")
        pending_reads = {}
        pending_writes = []
        host_frames: dict[int, FrameInputs] = {}
        # with overlap, the next frames decode and the last result encodes while the device works
        prefetch = 2 if s.io_overlap else 0
        max_pending_writes = 2 if s.io_overlap else 0

        next_read = 0  # load_order[:next_read] are read or being read: each frame once per run

        def schedule_reads(upto: int):
            nonlocal next_read
            while next_read < min(upto, len(load_order)):
                g = load_order[next_read]
                pending_reads[g] = reader.submit(load_frame, plan, s, inp, g)
                next_read += 1

        try:
            loaded = 0
            for f in todo:
                needed = window(f)
                ring.evict_before(needed[0])
                for g in list(host_frames):
                    if g < needed[0]:
                        del host_frames[g]
                # prefetch the frames of this and the next windows while the device works
                upto = max(load_order.index(g) for g in needed) + 1 + prefetch
                schedule_reads(upto)
                for g in needed:
                    if g in host_frames:
                        continue
                    fi = pending_reads.pop(g).result()
                    host_frames[g] = fi
                    _log_input_defects(fi, plan)
                    loaded += 1
                    if not banded:  # whole frames: each is uploaded once, as it enters
                        slot = ring.insert(fi)
                        if plan.derive_backward:
                            stages.backward_vectors(ring, slot, ring.slot_of.get(g - step))
                schedule_reads(upto)
                t0 = time.perf_counter()
                fi = host_frames[f]
                if banded:
                    denoised, confidence = self._denoise_in_bands(plan, rows, ring, stages,
                                                                  host_frames, needed, f, step)
                else:
                    denoised, confidence = {}, {}
                    for p in plan.passes:
                        denoised[p.name] = stages.denoise_pass(ring, p, ring.slots(
                            f, p.settings.radius, step))
                        confidence[p.name] = stages.confidence(p.name)
                for p in plan.passes:
                    d = denoised[p.name]
                    if fi.factors is not None:  # albedo demodulation: multiply back
                        d = qguides.remodulate(d, fi.factors[p.name])
                    if s.finish != "none":
                        albedo, normal = split_guides(fi.guides, plan.guides)
                        d = finish(s.finish, d, albedo, normal, s.finish_quality)
                    rest = fi.full[p.name][len(p.channels):]  # alpha: written back as read
                    fi.image.set_pass(p.name, np.concatenate([d, rest]))
                    if s.confidence_aov:
                        self._add_confidence(fi.image, p, confidence.get(p.name), plan)
                seconds = time.perf_counter() - t0
                pending_writes.append(writer.submit(self._write, fi.image, out.path(f), f,
                                                    seconds))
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
        result.launches = dict(self.launches)
        result.seconds = time.perf_counter() - t_start
        progress.done()
        log.info("%d frame(s) written in %.2f s", len(result.written), result.seconds)
        return result

    def _band_rows(self, plan: Plan) -> int:
        """Rows of a frame the device holds at once: all of them unless --max-memory or the
        device's memory or largest allocation says otherwise."""
        info = self.device.info
        limit = int(0.8 * info.global_mem)
        if self.settings.max_memory:
            limit = min(limit, parse_bytes(self.settings.max_memory))
        if device_bytes(plan) <= limit and largest_buffer(plan) <= info.max_alloc:
            return plan.height
        rows = limit // max(device_bytes(plan, 1), 1)
        while rows > 1 and largest_buffer(plan, rows) > info.max_alloc:
            rows -= max(rows // 16, 1)
        if rows < 16:
            raise BadInputError(f"memory limit {limit / 2 ** 20:.1f} MiB is too small: one row "
                                f"of this shot needs {device_bytes(plan, 1) / 2 ** 20:.2f} MiB")
        return int(min(rows, plan.height))

    def _denoise_in_bands(self, plan, rows, ring, stages, host_frames, needed, f, step):
        """One frame in horizontal bands: each band's frames are uploaded, traced and filtered
        with a halo wide enough that the rows it owns equal a whole-frame run bit for bit."""
        motion_y = max(host_frames[g].max_motion_y() for g in needed)
        halo = band_halo(plan, motion_y)
        if 2 * halo + 1 > rows:
            raise BadInputError(
                f"frame {f}: motion of {motion_y:.0f} px needs bands of at least {2 * halo + 1} "
                f"rows ({device_bytes(plan, 2 * halo + 1) / 2 ** 20:.0f} MiB); raise --max-memory")
        out = {p.name: np.empty((len(p.channels), plan.height, plan.width), np.float32)
               for p in plan.passes}
        conf = {p.name: np.zeros((plan.height, plan.width), np.float32) for p in plan.passes}
        for start, own0, own1 in band_layout(plan.height, rows, halo):
            ring.reset()
            for g in needed:
                slot = ring.insert(host_frames[g].band(start, rows))
                if plan.derive_backward:
                    stages.backward_vectors(ring, slot, ring.slot_of.get(g - step))
            for p in plan.passes:
                res = stages.denoise_pass(ring, p, ring.slots(f, p.settings.radius, step))
                out[p.name][:, own0:own1] = res[:, own0 - start:own1 - start]
                c = stages.confidence(p.name)
                if c is not None:
                    conf[p.name][own0:own1] = c[own0 - start:own1 - start]
        return out, conf

    def _add_confidence(self, image, p, conf, plan) -> None:
        """The effective number of temporal samples each pixel used, as an output channel
        beside the pass (``<pass>.quieten_confidence``; ``quieten.confidence`` for the default
        layer), so a lighter can see where the temporal stages helped."""
        if conf is None:  # no acceptance ran: every pixel used only its own sample
            conf = np.ones((plan.height, plan.width), np.float32)
        name = f"{p.name}.quieten_confidence" if p.name else "quieten.confidence"
        part = image.locate(p.name)[0].index
        image.add_channel(name, conf, part=part)

    def _write(self, image, path, frame, seconds) -> int:
        t0 = time.perf_counter()
        exr.write_exr_atomic(image, path, settings=json.loads(self.settings.record()))
        log.info("frame %d written to %s (denoise %.2f s, write %.2f s)", frame, path, seconds,
                 time.perf_counter() - t0)
        return frame


def _log_input_defects(fi: FrameInputs, plan: Plan) -> None:
    """Say per frame what the NaN policy did: non-finite pixels are missing samples (never
    spread; a non-finite centre is rebuilt from its temporal samples)."""
    for name, count in fi.nonfinite.items():
        if count:
            log.warning("frame %d: %d non-finite input pixel(s) in pass %r, treated as missing "
                        "samples", fi.frame, count, name)
    if fi.bad_vectors:
        log.warning("frame %d: %d motion vector(s) in %r are NaN, Inf or absurd: those pixels "
                    "are not traced", fi.frame, fi.bad_vectors, plan.motion)


def first_bytes(image) -> int:
    """Decoded size of one frame's file (all parts and channels), for the memory statement."""
    return sum(part.pixels(name).nbytes for part in image.parts for name in part.channel_types)


def _remove_stale_temps(out: FramePattern, frames: list[int]) -> None:
    """Delete temp files a killed run left beside the frames this run is about to write."""
    folder = out.directory if str(out.directory) else None
    names = {out.path(f).name for f in frames}
    try:
        entries = os.listdir(folder or ".")
    except OSError:
        return
    for entry in entries:
        if entry.startswith(exr.TEMP_PREFIX) and any(
                entry.startswith(f"{exr.TEMP_PREFIX}{n}.") for n in names):
            try:
                os.unlink(os.path.join(folder or ".", entry))
                log.info("removed %s, left by an interrupted run", entry)
            except OSError:
                pass


def _frames_text(frames: list[int]) -> str:
    try:
        import fileseq
        return str(fileseq.FrameSet(frames))
    except Exception:  # pragma: no cover - formatting only
        return ",".join(map(str, frames))


def denoise(settings: Settings, device: Device | None = None,
            progress: Progress | None = None) -> RunResult:
    """Denoise a shot as ``quieten denoise`` does; returns what was written."""
    return ShotDenoiser(settings, device).run(progress)
