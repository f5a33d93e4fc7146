"""Frames in memory: one frame read from disk as the stages need it (``FrameInputs``,
``load_frame``), placed on the shot's canvas (``place``, ``crop``, ``shot_canvas``)."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from quieten import camera, exr, motion
from quieten import guides as qguides
from quieten.aovs import check_frame
from quieten.errors import BadInputError, printable
from quieten.frames import FramePattern
from quieten.nonfinite import describe as describe_nonfinite, fill_nonfinite
from quieten.settings import Settings
from quieten.shot.cameras import Estimate, estimated_motion
from quieten.shot.plan import Plan

log = logging.getLogger(__name__)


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
    fills: dict = field(default_factory=dict)  # pass -> the non-finite fill (c, y, x, value)
    motion_y: float | None = None        # max_motion_y, kept when the planes are released
    source: "exr.ExrImage | None" = None  # the image as read, for bands (release_planes)
    seen: np.ndarray | None = None       # (H, W) seen-through share in [0, 1] (seen_through_share)
    camera: "camera.CameraFit | None" = None  # the background's motion (--zero-motion camera)
    estimate: Estimate | None = None     # motion estimated from the cameras (all-zero layer)

    def band(self, y0: int, rows: int) -> "FrameInputs":
        """Rows y0..y0+rows of every per-pixel array (for a frame processed in bands)."""
        cut = lambda a: None if a is None else np.ascontiguousarray(a[..., y0:y0 + rows, :])
        return FrameInputs(self.frame, self.image, {k: cut(v) for k, v in self.passes.items()},
                           {}, cut(self.ident), cut(self.forward), cut(self.forward_valid),
                           cut(self.backward), cut(self.backward_valid), self.nonfinite,
                           self.bad_vectors, cut(self.guides), guide_spreads=self.guide_spreads,
                           id_integer=self.id_integer, seen=cut(self.seen), camera=self.camera,
                           estimate=self.estimate)

    def release_planes(self, keep_guides: bool, bands: bool = False) -> None:
        """Drop the float32 planes once the ring holds them (whole frames), or once the frame's
        whole-frame statistics are taken (bands: band_inputs makes each band's rows from the
        image): what the steps after stage 4 read (the image, the demodulation factors, the
        guides for --finish) and what bands read (the fill, the motion's reach) stays."""
        if bands:
            self.motion_y = self.max_motion_y()
            self.source = self.image.as_read()  # the inputs, whatever the output stores
        self.passes, self.full = {}, {}
        self.ident = self.forward = self.forward_valid = self.backward = None
        self.backward_valid = self.seen = None
        if not keep_guides:
            self.guides = None

    def plane_bytes(self) -> int:
        """Bytes of the per-pixel arrays this frame holds (each underlying buffer once)."""
        arrays = list(self.passes.values()) + list(self.full.values()) + [
            self.ident, self.forward, self.forward_valid, self.backward, self.backward_valid,
            self.guides, self.seen] + list((self.factors or {}).values())
        bases = {}
        for a in arrays:
            if a is not None:
                while a.base is not None and isinstance(a.base, np.ndarray):
                    a = a.base
                bases[id(a)] = a.nbytes
        return sum(bases.values())

    def max_motion_y(self) -> float:
        """Largest vertical motion of a valid vector, in pixels (what a band's halo must cover)."""
        if self.motion_y is not None:
            return self.motion_y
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
                check_frame(head, p, first.path)
    return (x0, y0), (x1, y1)


def _placed_pass(image, layer, canvas) -> np.ndarray:
    """A pass on ``canvas`` (the shot's, or a band's rows of it), only its rows converted."""
    rows, cut = _rows_in(image.locate(layer)[0].data_window, canvas)
    return place(image.get_pass(layer, rows), cut, canvas)


def check_motion_recorded(path, plan: Plan, settings: Settings, vectors: np.ndarray) -> None:
    """Refuse a frame whose motion layer is exactly zero at every pixel where zero means "not
    recorded" (the cycles convention: Blender writes an all-zero Vector pass when motion blur is
    on): nothing could be traced, and denoising it as if it were traced would be a silent
    single-frame run. The user says what to do instead (docs/robustness.md, "Motion blur")."""
    if plan.radius == 0 or settings.zero_vectors != "invalid" or np.any(vectors != 0):
        return
    raise BadInputError(
        f"{printable(path)}: motion layer {printable(plan.motion)!r} is exactly zero at every "
        "pixel, which its convention reads as motion not recorded (Blender writes it so when "
        "motion blur is on, and for a shot where nothing moves), so no pixel can be followed to "
        "the other frames. Render the Vector pass without motion blur, or say what to do: "
        "--zero-motion trust (nothing moves: the frames are aligned), --radius 0 (each frame "
        "denoised from itself alone) or --zero-motion camera (with a Position pass: the motion "
        "of every surface as if it stood still and of the background, from the camera fitted "
        "to each frame's Position; moving objects are left to the identifier's rejection)")


def load_frame(plan: Plan, settings: Settings, pattern: FramePattern, frame: int,
               image=None) -> FrameInputs:
    """Frame ``frame`` read from its file (or ``image``, already read) as the stages need it."""
    return frame_inputs(plan, settings, exr.read_exr(pattern.path(frame)) if image is None
                        else image, frame)


def frame_inputs(plan: Plan, settings: Settings, image, frame: int,
                 band: tuple[int, int] | None = None,
                 whole: FrameInputs | None = None) -> FrameInputs:
    """Frame ``frame``'s image (read from its file, or made in memory by quieten.arrays) as the
    stages need it, the NaN policy applied. ``band`` (first canvas row, rows): only those rows,
    made from the image with what is decided per whole frame (the non-finite fill, the vector
    statistics, the id and guide statistics) taken from ``whole``, that frame's whole-frame
    FrameInputs (its planes may be released): the same values as the whole frame's rows."""
    canvas = plan.data_window
    if band is not None:
        (cx0, cy0), (cx1, _) = canvas
        canvas = ((cx0, cy0 + band[0]), (cx1, cy0 + band[0] + band[1] - 1))
    passes, full, reports, fills = _pass_planes(plan, image, canvas, band, whole)
    ident, id_integer = None, False
    if plan.ident is not None:
        ident = np.ascontiguousarray(_placed_pass(image, plan.ident, canvas)[:plan.id_channels],
                                     np.float32)
        if band is not None:
            id_integer = whole.id_integer
        elif plan.id_auto:  # judged on the frame's own pixels, not the canvas's missing ones
            whole_id = image.get_pass(plan.ident)
            id_integer = whole_id.shape[0] == 1 and bool(
                np.all(np.isfinite(whole_id) & (whole_id == np.round(whole_id))))
    fwd = fv = bwd = bv = fit = est = None
    bad_vectors = 0 if band is None else whole.bad_vectors
    if plan.motion is not None:
        fwd, fv, bwd, bv, bad_vectors, fit, est = _vectors(plan, settings, image, canvas, band,
                                                           whole, frame)
    g = None
    if plan.guides:
        g = qguides.load_guides(image, plan.guides) if band is None and all(
            image.locate(f.layer)[0].data_window == canvas for f in plan.guides) else \
            np.ascontiguousarray(np.concatenate(
                [_placed_pass(image, f.layer, canvas)[:f.channels] for f in plan.guides]),
                np.float32)
    spreads = None
    if plan.guide_ring:
        spreads = qguides.feature_spreads(g, plan.guides) if band is None else whole.guide_spreads
    factors = None
    if plan.demodulate is not None:
        albedo = _placed_pass(image, plan.demodulate, canvas)
        factors = {}
        for p in plan.passes:
            factors[p.name] = qguides.demodulation_factor(albedo, p.weighting)
            if p.aovs:  # an AOV channel: the albedo of its pass channel (the same division)
                factors[p.name] = factors[p.name][list(range(p.weighting)) + list(p.aov_map)]
            passes[p.name] = qguides.demodulate(passes[p.name], factors[p.name])
    nonfinite = ({name: r for name, r in reports.items() if r.total} if band is None
                 else whole.nonfinite)  # inside the data window
    seen = None if plan.seen_through is None else seen_through_share(
        _placed_pass(image, plan.seen_through, canvas))
    return FrameInputs(frame, image, passes, full, ident, fwd, fv, bwd, bv, nonfinite,
                       bad_vectors, guides=g, factors=factors, guide_spreads=spreads,
                       id_integer=id_integer, fills=fills, seen=seen, camera=fit,
                       estimate=est)


def seen_through_share(layer: np.ndarray) -> np.ndarray:
    """(H, W) float32 share of a pixel seen through glass from a transmission-colour layer
    (C, H, W): its largest colour channel (the first three), clamped to [0, 1]; not finite: 0
    (the layer then says nothing, so the samples keep their acceptance)."""
    a = np.asarray(layer, np.float32)[:3]
    with np.errstate(invalid="ignore"):
        m = np.where(np.isfinite(a), a, 0.0).max(0)
    return np.ascontiguousarray(np.clip(m, 0.0, 1.0), np.float32)


def _pass_planes(plan: Plan, image, canvas, band, whole) -> tuple[dict, dict, dict, dict]:
    """Each pass's planes on ``canvas`` (frame_inputs): the denoised channels with the NaN
    policy's fill (made here for a whole frame, taken from ``whole`` for a band), the whole
    pass as read (whole frames), the fill's reports and the fill kept sparse for the bands."""
    path = image.path
    passes, full, reports, fills = {}, {}, {}, {}
    for p in plan.passes:
        window = image.locate(p.name)[0].data_window
        if band is None and not _inside(window, canvas):
            h, w = image.data_window_shape(p.name)
            raise BadInputError(f"{path}: pass {p.name!r} is {w}x{h} with data window {window}, "
                                f"outside the shot's window {canvas} (of the frames read "
                                "when the run started)")
        rows, cut = _rows_in(window, canvas)
        raw = image.get_pass(p.name, rows)
        own = raw[:p.weighting]
        if p.aovs:  # light AOVs: their channels after the pass's own (same data window)
            own = np.concatenate([own] + [_aov_values(image, a, window, rows) for a in p.aovs])
        # per channel: a non-finite value is filled from its channel's finite neighbours, in its
        # own frame and data window, so that the pixel's finite channels stay a sample
        if band is None:
            filled, reports[p.name] = fill_nonfinite(own)
            if filled is not own:  # kept sparse for the bands: where the fill changed a value
                c, ys, xs = np.nonzero(~np.isfinite(own))
                fills[p.name] = (c, ys, xs, filled[c, ys, xs])
        else:
            filled = _refill(own, whole.fills.get(p.name), rows)
        if band is None:
            full[p.name] = place(raw, cut, canvas)
        passes[p.name] = np.ascontiguousarray(place(filled, cut, canvas))
    return passes, full, reports, fills


def _vectors(plan: Plan, settings: Settings, image, canvas, band, whole, frame: int) -> tuple:
    """The motion layer on ``canvas`` as internal vectors and masks (frame_inputs), with the
    count of unusable vectors and the refusals, decided on the whole frame (a band: ``band``
    set, ``whole`` its whole frame's inputs), the background's camera fit (or None) and, for
    an all-zero layer under --zero-motion camera, the cameras the motion is estimated from."""
    path = image.path
    conv = motion.convention(settings.motion_convention)
    bound = motion.DEFAULT_BOUND_FACTOR * max(plan.height, plan.width)
    bad_vectors = 0 if band is None else whole.bad_vectors
    if band is None:
        raw = image.get_pass(plan.motion)
        with np.errstate(invalid="ignore", over="ignore"):
            usable = np.isfinite(raw[:conv.channels]).all(axis=0) & (
                np.abs(raw[:conv.channels]).max(axis=0) <= bound)
        bad_vectors = int(usable.size - usable.sum())  # inside the layer's own data window
        if bad_vectors == usable.size:
            raise BadInputError(f"{path}: motion layer {plan.motion!r} has no usable vector "
                                f"(every one is NaN, Inf or longer than "
                                f"{motion.DEFAULT_BOUND_FACTOR:g}x the frame size)")
        if estimates_motion(plan, settings, raw[:conv.channels]):
            est = plan.cameras.estimate(frame, image)
            return _estimated(plan, image, canvas, est, bound) + (bad_vectors, None, est)
        check_motion_recorded(path, plan, settings, raw[:conv.channels])
        del usable
    elif whole.estimate is not None:
        return _estimated(plan, image, canvas, whole.estimate, bound) + (
            bad_vectors, None, whole.estimate)
    # vectors are display-window pixel offsets: placing them moves no vector
    layer = _placed_pass(image, plan.motion, canvas) if band is not None else place(
        raw, image.locate(plan.motion)[0].data_window, canvas)
    m = motion.to_internal(conv.name, layer[:conv.channels], bound=bound,
                           zero_vectors=settings.zero_vectors)
    fit = None
    if plan.position is not None:
        m, fit = _camera_background(plan, image, canvas, layer[:conv.channels], m, bound,
                                    whole.camera if band is not None else None, band is None)
    return m.forward, m.forward_valid, m.backward, m.backward_valid, bad_vectors, fit, None


def estimates_motion(plan: Plan, settings: Settings, vectors: np.ndarray) -> bool:
    """Whether a frame's motion is estimated from the cameras (quieten.shot.cameras): asked for
    (--zero-motion camera, never auto), a Position layer and a motion layer exactly zero."""
    return (settings.zero_motion == "camera" and plan.cameras is not None and plan.radius > 0
            and not np.any(vectors != 0))


def _estimated(plan: Plan, image, canvas, est: Estimate, bound: float) -> tuple:
    """(forward, forward_valid, backward, backward_valid) estimated from ``est``'s cameras on
    ``canvas`` (a band's rows or the whole frame's: the same values per pixel), absurd
    vectors (quieten.motion's bound) invalid."""
    fwd, fv, bwd, bv = estimated_motion(est, _placed_pass(image, plan.position, canvas), canvas[0])
    fv &= motion.validity(fwd, bound)
    bv &= motion.validity(bwd, bound)
    return fwd, fv, bwd, bv


def _camera_background(plan: Plan, image, canvas, layer: np.ndarray, m: "motion.Motion",
                       bound: float, fit, whole: bool) -> tuple:
    """``m`` with the world background's vectors (0 in the motion layer and in the Position
    layer) moved by the camera fitted to the whole frame (quieten.camera; ``fit``: the whole
    frame's, for a band), where the fit is good; elsewhere ``m`` as it was (unknown there)."""
    position = _placed_pass(image, plan.position, canvas)
    background = camera.background(position) & (layer == 0).all(axis=0)
    if whole:
        if not background.any():
            return m, None   # nothing to move: no fit (the frame's outputs cannot change)
        fit = camera.fit_camera(position, m.backward, m.backward_valid, m.forward,
                                m.forward_valid, origin=canvas[0])
        if fit.why is not None:   # the frame keeps today's behaviour (--zero-motion invalid)
            log.info("%s: the world background's zero vectors stay unknown: %s",
                     printable(image.path), fit.describe())
    if fit is None or fit.why is not None or not background.any():
        return m, fit
    out = []
    for vec, ok, hom in ((m.forward, m.forward_valid, fit.forward),
                         (m.backward, m.backward_valid, fit.backward)):
        if vec is None:
            out += [None, None]
            continue
        v, good = camera.background_vectors(hom, background.shape, origin=canvas[0])
        good &= motion.validity(v, bound).astype(bool) & background
        out += [np.where(good[None], v, vec).astype(np.float32) + np.float32(0.0),
                np.where(good, np.uint8(1), ok).astype(np.uint8)]
    return motion.Motion(out[0], out[2], out[1], out[3]), fit


def band_inputs(plan: Plan, settings: Settings, fi: FrameInputs, y0: int,
                rows: int) -> FrameInputs:
    """Rows y0..y0+rows of frame ``fi`` for a band: cut from its planes while it holds them,
    else made from its decoded image (frame_inputs with ``band``: the same values)."""
    if fi.passes:
        return fi.band(y0, rows)
    return frame_inputs(plan, settings, fi.source, fi.frame, band=(y0, rows), whole=fi)


def _rows_in(window, canvas) -> tuple[tuple[int, int], tuple]:
    """The data-window rows of ``window`` that lie in ``canvas``'s rows (a slice, possibly
    empty) and the window of those rows (for :func:`place`)."""
    (x0, y0), (x1, y1) = window
    (_, cy0), (_, cy1) = canvas
    a = min(max(cy0 - y0, 0), y1 - y0 + 1)
    b = max(min(cy1 - y0 + 1, y1 - y0 + 1), a)
    return (a, b), ((x0, y0 + a), (x1, y0 + b - 1))


def _refill(own: np.ndarray, fill, rows: tuple[int, int]) -> np.ndarray:
    """A band's rows ``rows`` of a pass with its whole frame's non-finite fill (sparse) applied."""
    if fill is None:
        return own
    c, ys, xs, vals = fill
    sel = (ys >= rows[0]) & (ys < rows[1])
    out = own.copy()
    out[c[sel], ys[sel] - rows[0], xs[sel]] = vals[sel]
    return out


def own_pass(plan: Plan, fi: FrameInputs, p) -> np.ndarray:
    """Pass ``p``'s own channels of frame ``fi`` as stage 1 read them (the non-finite fill
    applied) on the shot's canvas, from its image (the planes may be released): (cw, H, W)."""
    image = fi.source if fi.source is not None else fi.image
    canvas = plan.data_window
    rows, cut = _rows_in(image.locate(p.name)[0].data_window, canvas)
    own = image.get_pass(p.name, rows)[:p.weighting]
    fill = fi.fills.get(p.name)
    if fill is not None:   # the fill's channels beyond the pass's own are its light AOVs'
        keep = fill[0] < p.weighting
        fill = tuple(a[keep] for a in fill)
    return np.asarray(place(_refill(own, fill, rows), cut, canvas), np.float32)


def _aov_values(image, aov, window, rows=None) -> np.ndarray:
    """A light AOV's denoised channels (C, h, w) float32, checked against its pass's window."""
    part = image.locate(aov.name)[0]
    if part.data_window != window:
        raise BadInputError(f"{image.path}: light AOV {aov.name!r} has data window "
                            f"{part.data_window}, its pass {window}")
    return image.get_channels(aov.channels, part.index, rows)



def log_input_defects(fi: FrameInputs, plan: Plan) -> None:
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

