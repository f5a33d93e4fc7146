"""``quieten report``: one self-contained HTML page a supervisor looks at before approving a
denoised shot (docs/report.md).

The page holds, for the frames of DENOISED (or ``--frames``):

* a sheet of a few frames, noisy / denoised (/ reference), through one view transform
  (:mod:`quieten.colour`: OpenColorIO when installed, else the sRGB curve; named on the page);
* crops at 4x where the denoiser changed the image most and where its confidence is lowest,
  each with a flipbook (an animated PNG: noisy, denoised and reference side by side, so they
  play in sync, over the frames around the crop's; the page stays script-free);
* flicker over time: per frame pair, the change along the motion vectors of the noisy and of
  the denoised sequence (:func:`quieten.metrics.temporal_change_pair`), and with a reference
  the flicker against the reference's own change (:func:`quieten.metrics.flicker_pair`) and
  the relMSE per frame (:func:`quieten.metrics.relmse`);
* the confidence map (effective temporal samples, written by ``--confidence-aov``) and where
  samples were rejected (the frames of the window minus the effective samples);
* the settings and the per-frame timings recorded in DENOISED's headers.

Every image is embedded as base64 PNG: the page needs no network and no other file. The page is
written atomically (temp file + rename): a failure leaves no page, or the previous one.

The pass is recognised from IN's first frame by :func:`quieten.recognition.auto_settings`, the
function ``quieten denoise`` runs without a config (its ``auto:`` lines; ``--pass`` overrides,
``--no-auto`` turns it off).

Motion: ``--motion``, else the layer and convention recorded in DENOISED's ``quieten`` header
(what the denoiser used), else the recognised ones, read from IN through
:func:`quieten.motion.to_internal`. With backward vectors frame t-1 is warped onto t along
``B_t``; with forward vectors only, frame t onto t-1 along ``F_{t-1}`` (the same pixels matched,
measured on frame t-1's grid); with none the shot is taken as static.
"""
from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from quieten import atomic, errors, exr, metrics, motion, plots
from quieten.colour import (BUILTIN_CONFIG, NAN_COLOUR, SRGB, ViewTransform,  # noqa: F401
                            choose_view, srgb_oetf)
from quieten.errors import BadInputError, OutputError, printable
from quieten.frames import FramePattern, frames_text, parse_frames, sequence_step
from quieten.recognition import auto_settings
from quieten.settings import MOTION_CONVENTIONS, Settings
from quieten.shot.outputs import TIMING_ATTRIBUTE, confidence_channel
from quieten.shot.plan import denoised_channels

log = logging.getLogger(__name__)

SHEET_FRAMES = 3     # frames on the before/after sheet: first, middle, last
SHEET_WIDTH = 960    # wider frames are shown on the sheet as every k-th pixel (the crops are 1:1)
CROP = 40            # crop side in pixels (smaller frames: the frame's shorter side)
ZOOM = 4             # crops are shown at 4x, each pixel a 4x4 block
CROPS_EACH = 2       # crops per criterion (largest change, lowest confidence)
FLIPBOOK_FRAMES = 24  # frames of a crop's flipbook: the report's frames nearest the crop's
FLIPBOOK_FPS = 8      # slow enough to follow one frame's noise, fast enough to see flicker
FLIPBOOK_GAP = 4      # pixels between the panels of a flipbook


# ----------------------------------------------------------------------------- view transform
def view(img: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """(C, H, W) linear -> (H, W, 3) uint8 through the sRGB curve (:data:`quieten.colour.SRGB`,
    the transform without OpenColorIO)."""
    return SRGB.apply(img, exposure)


def png_data_uri(rgb: np.ndarray) -> str:
    """(H, W, 3|4) uint8 -> a ``data:image/png;base64,`` URI."""
    plt = plots.pyplot()
    buf = io.BytesIO()
    plt.imsave(buf, np.ascontiguousarray(rgb), format="png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def apng_data_uri(frames: list[np.ndarray], fps: float = FLIPBOOK_FPS) -> str:
    """(H, W, 3) uint8 frames -> an animated PNG (looping) ``data:`` URI, written by Pillow
    (a dependency of matplotlib)."""
    from PIL import Image
    images = [Image.fromarray(np.ascontiguousarray(f)) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, format="PNG", save_all=True, append_images=images[1:],
                   duration=round(1000 / fps), loop=0, disposal=0, blend=0)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def flipbook_frames(frames: list[int], centre: int, n: int = FLIPBOOK_FRAMES) -> list[int]:
    """The ``n`` frames of ``frames`` nearest ``centre`` (a crop's own frame), in order."""
    i = frames.index(centre)
    lo = max(0, min(i - n // 2, len(frames) - n))
    return frames[lo:lo + n]


def flipbook_strip(panels: list[np.ndarray], k: int = ZOOM) -> np.ndarray:
    """Panels (each (c, c, 3) uint8) side by side at k x, FLIPBOOK_GAP white pixels apart."""
    zoomed = [zoom(p, k) for p in panels]
    gap = np.full((zoomed[0].shape[0], FLIPBOOK_GAP, 3), 255, np.uint8)
    out = [zoomed[0]]
    for z in zoomed[1:]:
        out += [gap, z]
    return np.concatenate(out, axis=1)


def figure_data_uri(fig) -> str:
    plt = plots.pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=fig.dpi)
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def sheet_step(width: int) -> int:
    """Every k-th pixel on the sheet: 1 up to SHEET_WIDTH pixels wide (subsampled, not
    averaged, so that the noise looks as it does at 1:1)."""
    return max(1, math.ceil(width / SHEET_WIDTH))


def zoom(rgb: np.ndarray, k: int = ZOOM) -> np.ndarray:
    """Each pixel as a k x k block (no resampling: what the pixels are is what is seen)."""
    return np.repeat(np.repeat(rgb, k, axis=0), k, axis=1)


# ----------------------------------------------------------------------------- windows
def box_means(plane: np.ndarray, c: int) -> np.ndarray:
    """Mean of every c x c window of ``plane`` (H, W): (H-c+1, W-c+1), window at its top-left."""
    p = np.pad(np.asarray(plane, np.float64), ((1, 0), (1, 0))).cumsum(0).cumsum(1)
    return (p[c:, c:] - p[:-c, c:] - p[c:, :-c] + p[:-c, :-c]) / (c * c)


def best_windows(plane: np.ndarray, c: int, n: int, largest: bool = True) -> list:
    """Up to ``n`` non-overlapping c x c windows with the largest (or smallest) mean of
    ``plane``: [(mean, y, x)] in order, non-finite values counted as 0."""
    m = box_means(np.nan_to_num(plane, nan=0.0, posinf=0.0, neginf=0.0), c)
    score = m.copy() if largest else -m
    out = []
    for _ in range(n):
        k = int(np.argmax(score))
        y, x = divmod(k, score.shape[1])
        if not np.isfinite(score[y, x]):
            break
        out.append((float(m[y, x]), y, x))
        score[max(0, y - c + 1):y + c, max(0, x - c + 1):x + c] = -np.inf
    return out


# ----------------------------------------------------------------------------- inputs
@dataclass
class Inputs:
    inp: FramePattern
    den: FramePattern
    ref: FramePattern | None
    frames: list[int]
    pass_name: str
    step: int
    in_frames: list[int]
    ref_missing: list[int] = field(default_factory=list)


def _attr_text(header: dict, name: str):
    v = header.get(name)
    if isinstance(v, bytes):
        v = v.decode("utf-8", "replace")
    return v if isinstance(v, str) else None


def _json_attr(header: dict, name: str):
    text = _attr_text(header, name)
    if text is None:
        return None
    try:
        return json.loads(text)
    except ValueError:
        return None


def resolve_inputs(inp, denoised, reference=None, frames=None, pass_name="") -> Inputs:
    """Patterns, frames and the checks that need no pixels; ``BadInputError`` naming what does
    not match."""
    ip, dp = FramePattern(inp), FramePattern(denoised)
    rp = FramePattern(reference) if reference else None
    in_frames = ip.existing_frames()
    if not in_frames:
        raise BadInputError(f"{ip}: no input frames found")
    if frames:
        wanted = parse_frames(frames)
        have = set(dp.existing_frames())
        missing = [f for f in wanted if f not in have]
        if missing:
            raise BadInputError(f"{dp.path(missing[0])}: denoised frame {missing[0]} does not exist "
                                f"({len(missing)} of the {len(wanted)} frames asked for are missing)")
    else:
        wanted = dp.existing_frames()
        if not wanted:
            raise BadInputError(f"{dp}: no denoised frames found")
    have_in = set(in_frames)
    missing = [f for f in wanted if f not in have_in]
    if missing:
        raise BadInputError(f"{ip.path(missing[0])}: input frame {missing[0]} of the denoised "
                            f"sequence does not exist (input frames on disk: {in_frames[0]}-"
                            f"{in_frames[-1]}; {len(missing)} denoised frame(s) without input)")
    ref_missing = []
    if rp is not None:
        have_ref = set(rp.existing_frames())
        ref_missing = [f for f in wanted if f not in have_ref]
        if len(ref_missing) == len(wanted):
            raise BadInputError(f"{rp.path(wanted[0])}: no reference frame of the report's "
                                f"frames exists ({wanted[0]}-{wanted[-1]})")
    return Inputs(ip, dp, rp, wanted, pass_name or "", sequence_step(in_frames), in_frames,
                  ref_missing)


def _pass(image: exr.ExrImage, layer: str, what: str, channels: int | None = None) -> np.ndarray:
    a = image.get_pass(layer)
    if channels is not None:
        if a.shape[0] < channels:
            raise BadInputError(f"{image.path}: {what} pass {layer or 'default layer'!r} has "
                                f"{a.shape[0]} channels, the input's has {channels}")
        a = a[:channels]
    return a


# ----------------------------------------------------------------------------- the report
@dataclass
class Report:
    path: Path
    data: dict


def _finite(v):
    return None if v is None or not math.isfinite(v) else float(v)


def _denoised_record(den: FramePattern, frame: int) -> dict:
    """The ``quieten`` attribute of a denoised frame (any part: the first that has one)."""
    for part in exr.read_header(den.path(frame)).parts:
        rec = _json_attr(part.header, exr.QUIETEN_ATTRIBUTE)
        if rec:
            return rec
    return {}


def recognised_layout(inp: str, record_settings: dict, pass_name: str | None = None,
                      motion_layer: str | None = None, convention: str | None = None,
                      auto: bool = True):
    """(pass, motion layer, convention) the report reads: the flags given, else (motion) what
    the denoised frames' settings record, else what :func:`quieten.recognition.auto_settings`
    recognises in IN's first frame, as ``quieten denoise`` without a config does (its
    ``auto:`` lines)."""
    changes, explicit = {}, {"input", "ident", "id_mode", "guides"}  # the report uses neither
    if pass_name is not None:
        changes["passes"] = [pass_name]
        explicit.add("passes")
    if motion_layer is None and "motion" in record_settings:
        motion_layer = record_settings["motion"]
        if convention is None:
            convention = record_settings.get("motion_convention")
        if motion_layer:
            log.info("motion %r, convention %s: what the denoised frames' settings record "
                     "(--motion NAME and --motion-convention override)", motion_layer,
                     convention or "forward")
        explicit.add("motion")
    elif motion_layer is not None:
        explicit.add("motion")
    changes["motion"] = motion_layer
    if convention is not None:
        changes["motion_convention"] = convention
        explicit.add("motion_convention")
    settings = dataclasses.replace(Settings(input=str(inp)), **changes).validate()
    if auto:
        settings = auto_settings(settings, explicit, log)
    return settings.passes[0], settings.motion, settings.motion_convention


@dataclass
class _Shot:
    """What the report knows of the shot before reading its pixels: the inputs, the recorded
    settings, the pass, motion and view it reads, and the notes gathered so far."""
    io: Inputs
    record: dict
    settings: dict
    layer: str
    motion_layer: str | None
    conv: str | None
    channels: list[str]
    first_in: exr.ExrImage
    transform: ViewTransform
    zero: str             # how exactly-zero vectors are read (Settings.zero_vectors)
    radius: int
    conf_name: str
    exposure: float
    notes: list[str]
    motion_note: str | None = None


@dataclass
class _Frame:
    """One frame's pixels as the report measures them (float planes, (C, H, W))."""
    frame: int
    noisy: np.ndarray
    den: np.ndarray
    ref: np.ndarray | None
    conf: np.ndarray | None
    timing: dict
    mot: motion.Motion | None


def _open_shot(inp, denoised, reference, frames, pass_name, exposure, motion_layer,
               motion_convention, auto, view_options) -> _Shot:
    """The checks that need no pixels, the recognised layout and the view transform."""
    io_ = resolve_inputs(inp, denoised, reference, frames)
    record = _denoised_record(io_.den, io_.frames[0])
    settings = record.get("settings") if isinstance(record.get("settings"), dict) else {}
    layer, motion_layer, conv = recognised_layout(inp, settings, pass_name, motion_layer,
                                                  motion_convention, auto)
    io_.pass_name = layer
    first_in = exr.read_header(io_.inp.path(io_.frames[0]))
    channels = denoised_channels(first_in, layer)  # what the pipeline denoises (alpha kept out)
    first_den = exr.read_header(io_.den.path(io_.frames[0]))
    _locate_denoised(first_den, layer)
    transform = choose_view(header=first_in.locate(layer)[0].header, **(view_options or {}))
    notes: list[str] = []
    if not record:
        notes.append(f"{io_.den.path(io_.frames[0])} has no '{exr.QUIETEN_ATTRIBUTE}' header: "
                     "no settings recorded (not written by quieten denoise?)")
    zero = Settings(motion=motion_layer, motion_convention=conv,
                    zero_motion=settings.get("zero_motion", "auto")).zero_vectors
    radius = int(settings.get("radius", 0) or 0) if settings.get("temporal", True) else 0
    if io_.ref_missing:
        notes.append(f"reference frame(s) missing: {frames_text(io_.ref_missing)} "
                     f"(e.g. {io_.ref.path(io_.ref_missing[0])}); relMSE and flicker against the "
                     "reference are left out there")
    return _Shot(io_, record, settings, layer, motion_layer, conv, channels, first_in, transform,
                 zero, radius, confidence_channel(layer), exposure, notes)


def _read_reference(shot: _Shot, f: int, shape) -> np.ndarray | None:
    io_ = shot.io
    if io_.ref is None or f in io_.ref_missing:
        return None
    im_ref = exr.read_exr(io_.ref.path(f))
    rl = shot.layer if _has_pass(im_ref, shot.layer) else ""
    if im_ref.data_window_shape(rl) != shape:
        raise BadInputError(f"{im_ref.path}: reference size {im_ref.data_window_shape(rl)[1]}"
                            f"x{im_ref.data_window_shape(rl)[0]} differs from the input's "
                            f"{shape[1]}x{shape[0]}")
    return _pass(im_ref, rl, "reference", len(shot.channels))


def _read_motion(shot: _Shot, im_in: exr.ExrImage):
    """The frame's vectors (quieten.motion), or None: no motion layer, or not in this frame
    (noted once: flicker measured as for a static shot)."""
    if not shot.motion_layer:
        return None
    if _has_pass(im_in, shot.motion_layer):
        c = motion.convention(shot.conv)
        return motion.to_internal(shot.conv, im_in.get_pass(shot.motion_layer)[:c.channels],
                                  zero_vectors=shot.zero)
    if shot.motion_note is None:
        shot.motion_note = (f"{im_in.path}: motion layer {shot.motion_layer!r} (from the "
                            "settings header) is not in the input: flicker is measured as for a "
                            "static shot")
        shot.notes.append(shot.motion_note)
    return None


def _read_frame(shot: _Shot, f: int) -> _Frame:
    """Frame ``f`` of the input, the denoised sequence and the reference, checked against each
    other; the confidence channel, the timing record and the motion vectors."""
    io_, layer, channels = shot.io, shot.layer, shot.channels
    im_in = exr.read_exr(io_.inp.path(f))
    im_den = exr.read_exr(io_.den.path(f))
    dpart = _locate_denoised(im_den, layer)
    den_channels = im_den.pass_channels(layer)
    exr.require_same_size(shot.first_in, im_in, layer)
    exr.require_same_size(im_in, im_den, layer)
    if [c for c in channels if c not in den_channels]:
        raise BadInputError(f"{im_den.path}: pass {layer or 'default layer'!r} has channels "
                            f"{', '.join(den_channels)}, the input's {', '.join(channels)}")
    noisy = im_in.get_channels(channels, im_in.locate(layer)[0].index)
    den = im_den.get_channels(channels, im_den.locate(layer)[0].index)
    ref = _read_reference(shot, f, noisy.shape[1:])
    conf = None
    if shot.conf_name in dpart.channel_types:
        conf = im_den.get_channels([shot.conf_name], dpart.index)[0].astype(np.float64)
    timing = _json_attr(dpart.header, TIMING_ATTRIBUTE) or {}
    return _Frame(f, noisy, den, ref, conf, timing, _read_motion(shot, im_in))


def _frame_row(shot: _Shot, fr: _Frame) -> tuple[dict, np.ndarray | None, int | None]:
    """The frame's numbers; with a confidence channel also its rejected samples and window."""
    timing = fr.timing
    row = {"frame": fr.frame,
           "relmse_noisy": _finite(metrics.relmse(fr.noisy, fr.ref)) if fr.ref is not None else None,
           "relmse_denoised": _finite(metrics.relmse(fr.den, fr.ref)) if fr.ref is not None else None,
           "denoise_seconds": _finite(timing.get("denoise_seconds"))
           if isinstance(timing.get("denoise_seconds"), (int, float)) else None,
           "device": timing.get("device")}
    if fr.conf is None:
        return row, None, None
    have_in = set(shot.io.in_frames)
    window = sum(1 for k in range(-shot.radius, shot.radius + 1)
                 if fr.frame + k * shot.io.step in have_in)
    rejected = np.maximum(window - fr.conf, 0.0)
    row |= {"confidence_mean": _finite(float(np.nanmean(fr.conf))),
            "no_history_share": float(np.mean(fr.conf < 1.5)), "window_frames": window,
            "rejected_mean": _finite(float(np.nanmean(rejected)))}
    return row, rejected, window


@dataclass
class _Scan:
    """What one pass over the frames gathers: per-frame rows, frame pairs, the sheet, the crop
    candidates (the best CROPS_EACH kept as it goes) and the confidence maps."""
    sheet_frames: list[int]
    per_frame: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    sheet: list = field(default_factory=list)
    change_cands: list = field(default_factory=list)
    conf_cands: list = field(default_factory=list)
    conf_maps: list = field(default_factory=list)
    shape: tuple | None = None
    prev: dict | None = None

    def add(self, shot: _Shot, fr: _Frame) -> None:
        self.shape = fr.noisy.shape[1:]
        row, rejected, window = _frame_row(shot, fr)
        self.per_frame.append(row)
        views = (shot.transform.apply(fr.noisy, shot.exposure),
                 shot.transform.apply(fr.den, shot.exposure),
                 shot.transform.apply(fr.ref, shot.exposure) if fr.ref is not None else None)
        if fr.frame in self.sheet_frames:
            k = sheet_step(self.shape[1])
            self.sheet.append((fr.frame,) + tuple(None if v is None else v[::k, ::k].copy()
                                                  for v in views))
            if fr.conf is not None:
                self.conf_maps.append((fr.frame, fr.conf, rejected, window))
        self._add_crop_candidates(fr, *views)
        self._add_pair(shot, fr)

    def _add_crop_candidates(self, fr: _Frame, v_noisy, v_den, v_ref) -> None:
        c = min(CROP, *self.shape)
        f, conf = fr.frame, fr.conf
        change = np.abs(v_den.astype(np.float64) - v_noisy.astype(np.float64)).mean(axis=2)
        for score, y, x in best_windows(change, c, CROPS_EACH, largest=True):
            self.change_cands.append((score, f, y, x, _crops(v_noisy, v_den, v_ref, conf, y, x, c)))
        if conf is not None:
            for score, y, x in best_windows(conf, c, CROPS_EACH, largest=False):
                self.conf_cands.append((score, f, y, x, _crops(v_noisy, v_den, v_ref, conf, y, x, c)))
        self.change_cands = sorted(self.change_cands, key=lambda t: -t[0])[:CROPS_EACH]
        self.conf_cands = sorted(self.conf_cands, key=lambda t: t[0])[:CROPS_EACH]

    def _add_pair(self, shot: _Shot, fr: _Frame) -> None:
        cur = {"frame": fr.frame, "noisy": fr.noisy, "den": fr.den, "ref": fr.ref, "motion": fr.mot}
        if self.prev is not None and fr.frame - self.prev["frame"] == shot.io.step:
            self.pairs.append(_pair(self.prev, cur))
        self.prev = cur

    def crops(self) -> dict:
        self.change_cands.sort(key=lambda t: -t[0])
        self.conf_cands.sort(key=lambda t: t[0])
        return {"change": self.change_cands[:CROPS_EACH],
                "confidence": self.conf_cands[:CROPS_EACH]}


def _sheet_frames(frames: list[int]) -> list[int]:
    """First, middle and last (every frame of a shorter shot)."""
    n = len(frames)
    idx = sorted({0, n // 2, n - 1}) if n >= SHEET_FRAMES else list(range(n))
    return [frames[i] for i in idx]


def _report_data(shot: _Shot, scan: _Scan, crops: dict, books: dict) -> dict:
    """Every number the page shows (embedded in it as JSON)."""
    io_, shape, mnote = shot.io, scan.shape, shot.motion_note
    return {"input": str(io_.inp), "denoised": str(io_.den),
            "reference": str(io_.ref) if io_.ref else None, "pass": shot.layer,
            "channels": shot.channels, "frames": io_.frames, "size": [int(shape[1]), int(shape[0])],
            "exposure": shot.exposure, "settings": shot.settings,
            "version": shot.record.get("version"),
            "view_transform": shot.transform.record, "reference_missing": io_.ref_missing,
            "motion": {"layer": shot.motion_layer if mnote is None else None,
                       "convention": shot.conv if shot.motion_layer and mnote is None else None},
            "per_frame": scan.per_frame, "pairs": scan.pairs, "notes": shot.notes,
            "crops": {k: [{"frame": f, "x": x, "y": y, "size": min(CROP, *shape), "mean": s,
                           "flipbook": books[(f, y, x)][0]}
                          for s, f, y, x, _ in v] for k, v in crops.items()}}


def build_report(inp, denoised, output, reference=None, frames=None, pass_name=None,
                 exposure: float = 0.0, *, motion_layer=None, motion_convention=None,
                 auto: bool = True, view_options: dict | None = None) -> Report:
    """Read the shot, measure it, write the page to ``output`` atomically; returns its path and
    every number it shows (``data``, also embedded in the page as JSON). ``pass_name=None``:
    the pass ``quieten denoise`` recognises; ``view_options``: :func:`quieten.colour.choose_view`'s
    (``ocio``, ``display``, ``view``, ``colorspace``, ``use_ocio``)."""
    plt = plots.pyplot()  # first: no matplotlib, no work done
    shot = _open_shot(inp, denoised, reference, frames, pass_name, exposure, motion_layer,
                      motion_convention, auto, view_options)
    scan = _Scan(_sheet_frames(shot.io.frames))
    for f in shot.io.frames:
        scan.add(shot, _read_frame(shot, f))
    crops = scan.crops()
    books = _flipbooks(shot.io, shot.channels, shot.layer, crops, shot.transform, exposure,
                       min(CROP, *scan.shape))
    if not any(r.get("confidence_mean") is not None for r in scan.per_frame):
        shot.notes.append(f"no confidence channel '{shot.conf_name}' in the denoised frames "
                          "(denoise with --confidence-aov to see where the denoiser was unsure)")
    data = _report_data(shot, scan, crops, books)
    page = _html(data, scan.sheet, crops, scan.conf_maps, plt, shot.transform, books)
    path = write_text_atomic(output, page)
    return Report(path, data)


def _flipbooks(io_: Inputs, channels, layer, crops, transform: ViewTransform, exposure: float,
               c: int) -> dict:
    """Each crop's flipbook: {(frame, y, x): (frames shown, [(H, W, 3) uint8 per frame])}, the
    panels noisy | denoised (| reference, where that frame has one). A second pass over the
    frames the flipbooks show, each read once (memory: the crops, not the frames)."""
    wins = {(f, y, x): flipbook_frames(io_.frames, f) for key in crops
            for _, f, y, x, _ in crops[key]}
    strips: dict = {w: {} for w in wins}
    has_ref = io_.ref is not None
    for g in sorted({g for fs in wins.values() for g in fs}):
        users = [w for w, fs in wins.items() if g in fs]
        im_in, im_den = exr.read_exr(io_.inp.path(g)), exr.read_exr(io_.den.path(g))
        imgs = [im_in.get_channels(channels, im_in.locate(layer)[0].index),
                im_den.get_channels(channels, im_den.locate(layer)[0].index)]
        if has_ref:
            if g in io_.ref_missing:
                imgs.append(None)
            else:
                im_ref = exr.read_exr(io_.ref.path(g))
                imgs.append(_pass(im_ref, layer if _has_pass(im_ref, layer) else "",
                                  "reference", len(channels)))
        for (f, y, x) in users:
            panels = []
            for a in imgs:
                if a is None:  # no reference frame here: a grey panel in its place
                    panels.append(np.full((c, c, 3), 128, np.uint8))
                else:
                    panels.append(transform.apply(a[:, y:y + c, x:x + c], exposure))
            strips[(f, y, x)][g] = flipbook_strip(panels)
    return {w: (fs, [strips[w][g] for g in fs]) for w, fs in wins.items()}


def _locate_denoised(image: exr.ExrImage, layer: str):
    try:
        return image.locate(layer)[0]
    except BadInputError as exc:
        raise BadInputError(f"{exc} (the input has it: denoised with another --pass?)") from None


def _has_pass(image: exr.ExrImage, layer: str) -> bool:
    try:
        image.locate(layer)
        return True
    except BadInputError:
        return False


def _crops(v_noisy, v_den, v_ref, conf, y, x, c):
    sl = (slice(y, y + c), slice(x, x + c))
    return {"noisy": v_noisy[sl].copy(), "denoised": v_den[sl].copy(),  # not views: the
            "reference": v_ref[sl].copy() if v_ref is not None else None,  # frames are let go
            "confidence": conf[sl].copy() if conf is not None else None}


def _pair(a: dict, b: dict) -> dict:
    """The numbers of one frame pair (a = t-1, b = t), on the grid the motion allows."""
    fwd_only = False
    mb = b["motion"]
    ma = a["motion"]
    if mb is not None and mb.backward is not None:
        prev, cur, vec, valid = a, b, mb.backward, mb.backward_valid
    elif ma is not None and ma.forward is not None:  # frame t onto t-1 along F_{t-1}
        prev, cur, vec, valid, fwd_only = b, a, ma.forward, ma.forward_valid, True
    else:
        prev, cur, vec, valid = a, b, None, None
    norm_p = prev["ref"] if prev["ref"] is not None and cur["ref"] is not None else prev["den"]
    norm_c = cur["ref"] if prev["ref"] is not None and cur["ref"] is not None else cur["den"]
    out = {"from": a["frame"], "to": b["frame"],
           "motion": "none" if vec is None else ("forward" if fwd_only else "backward"),
           "change_noisy": _finite(metrics.temporal_change_pair(prev["noisy"], cur["noisy"], vec,
                                                                valid, norm_p, norm_c)),
           "change_denoised": _finite(metrics.temporal_change_pair(prev["den"], cur["den"], vec,
                                                                   valid, norm_p, norm_c)),
           "change_normaliser": "reference" if norm_p is prev["ref"] and prev["ref"] is not None
           else "denoised",
           "flicker_noisy": None, "flicker_denoised": None}
    if prev["ref"] is not None and cur["ref"] is not None:
        for key, name in (("noisy", "flicker_noisy"), ("den", "flicker_denoised")):
            out[name] = _finite(metrics.flicker_pair(prev[key], cur[key], prev["ref"], cur["ref"],
                                                     vec, valid))
    return out


# ----------------------------------------------------------------------------- figures
def _series(ax, xs, ys, label, **kw):
    pts = [(x, y) for x, y in zip(xs, ys) if y is not None and y > 0]
    if pts:
        ax.plot(*zip(*pts), marker="o", ms=3.5, lw=1.2, label=label, **kw)
    return len(pts)


def flicker_figure(data: dict, plt):
    """Flicker over time (and relMSE per frame with a reference); None when there is nothing
    to plot."""
    from matplotlib import ticker
    pairs, rows = data["pairs"], data["per_frame"]
    has_ref = data["reference"] is not None
    panels = []
    if pairs:
        panels.append("change")
        if has_ref and any(p["flicker_denoised"] is not None for p in pairs):
            panels.append("flicker")
    if has_ref and any(r["relmse_denoised"] is not None for r in rows):
        panels.append("relmse")
    if not panels:
        return None
    fig, axes = plt.subplots(len(panels), 1, figsize=(7.2, 2.3 * len(panels)), dpi=100,
                             squeeze=False, layout="constrained")
    to = [p["to"] for p in pairs]
    for ax, kind in zip(axes[:, 0], panels):
        if kind == "change":
            _series(ax, to, [p["change_noisy"] for p in pairs], "noisy", color="tab:gray")
            _series(ax, to, [p["change_denoised"] for p in pairs], "denoised", color="tab:red")
            ax.set_title("temporal change along the motion vectors, pair (t-1, t) at t",
                         fontsize=8)
            ax.set_ylabel("relative squared\nchange", fontsize=7)
        elif kind == "flicker":
            _series(ax, to, [p["flicker_noisy"] for p in pairs], "noisy", color="tab:gray")
            _series(ax, to, [p["flicker_denoised"] for p in pairs], "denoised", color="tab:red")
            ax.set_title("flicker against the reference's change, pair (t-1, t) at t", fontsize=8)
            ax.set_ylabel("flicker\n(relMSE of change)", fontsize=7)
        else:
            xs = [r["frame"] for r in rows]
            _series(ax, xs, [r["relmse_noisy"] for r in rows], "noisy", color="tab:gray")
            _series(ax, xs, [r["relmse_denoised"] for r in rows], "denoised", color="tab:red")
            ax.set_title("relMSE against the reference, per frame", fontsize=8)
            ax.set_ylabel("relMSE", fontsize=7)
        if ax.lines:
            plots.readable_log_axis(ax, "y", fontsize=7)
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        ax.xaxis.set_major_locator(ticker.MaxNLocator(nbins=10, integer=True))
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(True, which="major", lw=0.3, alpha=0.6)
        ax.set_xlabel("frame", fontsize=7)
    return fig


def confidence_figure(conf_maps, plt):
    """Per sheet frame: effective temporal samples, and samples rejected from the window."""
    n = len(conf_maps)
    h, w = conf_maps[0][1].shape
    width = 7.2
    fig, axes = plt.subplots(n, 2, figsize=(width, 0.25 + n * (width / 2 * h / w + 0.45)),
                             dpi=100, squeeze=False, layout="constrained")
    vmax = max(cm[3] for cm in conf_maps)
    for (f, conf, rejected, window), row in zip(conf_maps, axes):
        for ax, plane, title, cmap in (
                (row[0], conf, f"frame {f}: effective samples (of {window})", "viridis"),
                (row[1], rejected, f"frame {f}: samples rejected", "magma")):
            im = ax.imshow(np.nan_to_num(plane), cmap=cmap, vmin=0, vmax=max(vmax, 1),
                           interpolation="nearest")
            ax.set_title(title, fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
            cb = fig.colorbar(im, ax=ax, shrink=0.9, pad=0.02)
            cb.ax.tick_params(labelsize=7)
    return fig


def _colour_conf(conf, vmax, plt):
    cmap = plt.get_cmap("viridis")
    return (cmap(np.clip(np.nan_to_num(conf) / max(vmax, 1), 0, 1))[..., :3] * 255).astype(np.uint8)


# ----------------------------------------------------------------------------- HTML
CSS = """
body{font:14px/1.45 system-ui,sans-serif;margin:24px;color:#222;background:#fafafa;max-width:1400px}
h1{font-size:22px;margin:0 0 4px} h2{font-size:17px;margin:28px 0 8px;border-bottom:1px solid #ccc}
.meta{color:#555} .note{background:#fff4d6;border-left:4px solid #e0a800;padding:6px 10px;margin:6px 0}
.row{display:flex;flex-wrap:wrap;gap:12px;align-items:flex-start;margin:8px 0}
figure{margin:0;background:#fff;border:1px solid #ddd;padding:6px}
figcaption{font-size:12px;color:#444;margin-top:4px;max-width:100%}
img{display:block;image-rendering:pixelated}
table{border-collapse:collapse;font-size:12px;background:#fff;margin:6px 0}
td,th{border:1px solid #ddd;padding:3px 8px;text-align:right} th{background:#f0f0f0}
td.k,th.k{text-align:left} code{font-size:12px}
"""


def _fmt(v, digits=4):
    if v is None:
        return "&ndash;"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return html.escape(str(v))


def _img(uri, alt, width=None, attrs=""):
    w = f' width="{width}"' if width else ""
    return f'<img src="{uri}" alt="{html.escape(alt)}"{w}{attrs}>'


def _html(data, sheet, crops, conf_maps, plt, transform: ViewTransform, books: dict) -> str:
    """The page: its sections in reading order, each written by its own function."""
    parts = [*_html_head(data, transform), *_html_sheet(data, sheet),
             *_html_crops(data, crops, conf_maps, plt, books), *_html_flicker(data, plt),
             *_html_confidence(conf_maps, plt), *_html_numbers(data), *_html_settings(data)]
    blob = json.dumps(data, sort_keys=True).replace("</", "<\\/")
    parts.append(f"<script type='application/json' id='quieten-report-data'>{blob}</script>")
    parts.append("</body></html>\n")
    return "".join(parts)


def _html_head(data, transform: ViewTransform) -> list[str]:
    e = html.escape
    w, h = data["size"]
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<title>quieten report: {e(data['denoised'])}</title><style>{CSS}</style></head><body>"]
    parts.append(f"<h1>Shot review: {e(Path(data['denoised']).name)}</h1>")
    parts.append(f"<p class='meta'>input <code>{e(data['input'])}</code><br>denoised "
                 f"<code>{e(data['denoised'])}</code>"
                 + (f"<br>reference <code>{e(data['reference'])}</code>" if data["reference"] else "")
                 + f"<br>pass {e(repr(data['pass']) if data['pass'] else 'default layer')} "
                 f"({e(', '.join(data['channels']))}), {len(data['frames'])} frame(s) "
                 f"{e(frames_text(data['frames']))}, {w}x{h}</p>")
    for note in data["notes"]:
        parts.append(f"<p class='note'>{e(note)}</p>")
    parts.append("<p class='meta' id='view-transform'>View transform (every picture on this "
                 f"page): {transform.name}; EV = {data['exposure']:g}.</p>")
    return parts


def _html_sheet(data, sheet) -> list[str]:
    cols = ["noisy", "denoised"] + (["reference"] if data["reference"] else [])
    k = sheet_step(data["size"][0])
    parts = ["<h2>Before / after</h2>" + (
        "" if k == 1 else f"<p class='meta'>Shown as every {k}th pixel (subsampled, not "
                          "averaged: the noise looks as at 1:1); the crops below are 1:1 at "
                          f"{ZOOM}x.</p>")]
    for f, vn, vd, vr in sheet:
        parts.append("<div class='row'>")
        for name, v in zip(cols, (vn, vd, vr)):
            if v is None:
                parts.append(f"<figure><figcaption>frame {f}: {name} missing</figcaption></figure>")
                continue
            parts.append(f"<figure>{_img(png_data_uri(v), f'frame {f} {name}')}"
                         f"<figcaption>frame {f}: {name}</figcaption></figure>")
        parts.append("</div>")
    return parts


def _html_crops(data, crops, conf_maps, plt, books: dict) -> list[str]:
    parts = []
    vmax = max([cm[3] for cm in conf_maps] or [1])
    for key, title, what in (("change", "Where the denoiser changed the image most",
                              "mean display change"),
                             ("confidence", "Where the denoiser was least sure",
                              "mean effective samples")):
        parts.append(f"<h2>{title} (crops at {ZOOM}x)</h2>")
        if not crops[key]:
            parts.append("<p class='meta'>No confidence channel: nothing to show "
                         "(denoise with <code>--confidence-aov</code>).</p>" if key == "confidence"
                         else "<p class='meta'>No crop.</p>")
            continue
        for score, f, y, x, cr in crops[key]:
            parts += _html_crop(data, what, score, f, y, x, cr, vmax, plt, books[(f, y, x)])
    return parts


def _html_crop(data, what, score, f, y, x, cr, vmax, plt, book) -> list[str]:
    """One crop: its panels at ZOOM x, then its flipbook."""
    e = html.escape
    c = cr["noisy"].shape[0]
    label = (f"frame {f}, x {x}-{x + c - 1}, y {y}-{y + c - 1} (EXR rows from the top "
             f"of the data window); {what} {score:.3g}")
    parts = [f"<p class='meta'>{e(label)}</p><div class='row'>"]
    shown = [("noisy", cr["noisy"]), ("denoised", cr["denoised"])]
    if cr["reference"] is not None:
        shown.append(("reference", cr["reference"]))
    if cr["confidence"] is not None:
        shown.append((f"effective samples (0 dark .. {vmax} yellow)",
                      _colour_conf(cr["confidence"], vmax, plt)))
    for name, v in shown:
        parts.append(f"<figure>{_img(png_data_uri(zoom(v)), f'crop frame {f} {name}')}"
                     f"<figcaption>{e(name)}</figcaption></figure>")
    fs, strips = book
    panels = "noisy | denoised" + (" | reference" if data["reference"] else "")
    img = _img(apng_data_uri(strips), f"flipbook frame {f}",
               attrs=f' data-panels="{3 if data["reference"] else 2}"')
    parts.append(f"<figure>{img}"
                 f"<figcaption>flipbook, frames {e(frames_text(fs))} at "
                 f"{FLIPBOOK_FPS} frames/s, looping: {panels}"
                 + (" (grey: no reference frame)"
                    if set(fs) & set(data["reference_missing"]) else "")
                 + "</figcaption></figure>")
    parts.append("</div>")
    return parts


def _html_flicker(data, plt) -> list[str]:
    e = html.escape
    parts = ["<h2>Flicker over time</h2>"]
    fig = flicker_figure(data, plt)
    if fig is None:
        parts.append("<p class='meta'>Needs two consecutive frames (or a reference for relMSE)."
                     "</p>")
        return parts
    mo = data["motion"]
    how = (f"along the motion layer {mo['layer']!r} ({mo['convention']} convention)"
           if mo["layer"] else "with no motion vectors (as a static shot)")
    norm = data["pairs"][0]["change_normaliser"] if data["pairs"] else "denoised"
    parts.append(f"<figure>{_img(figure_data_uri(fig), 'flicker over time')}<figcaption>"
                 f"Temporal change: frame t-1 warped onto t {e(how)}, mean of d<sup>2</sup> / "
                 f"(brightness<sup>2</sup> + 0.01) with d = frame t &minus; warped t-1 and the "
                 f"{e(norm)} frames' brightness (quieten.metrics.temporal_change_pair). "
                 "Flicker: the relMSE of that change against the reference's change "
                 "(quieten.metrics.flicker_pair). relMSE: quieten.metrics.relmse."
                 "</figcaption></figure>")
    return parts


def _html_confidence(conf_maps, plt) -> list[str]:
    parts = ["<h2>Confidence and rejected samples</h2>"]
    if conf_maps:
        parts.append(f"<figure>{_img(figure_data_uri(confidence_figure(conf_maps, plt)), 'confidence maps')}"
                     "<figcaption>Effective number of temporal samples each pixel used "
                     "(Kish: (&Sigma;w)<sup>2</sup>/&Sigma;w<sup>2</sup>, the "
                     "<code>--confidence-aov</code> channel), and the frames of its window that "
                     "did not count (window frames &minus; effective samples).</figcaption></figure>")
    else:
        parts.append("<p class='meta'>No confidence channel in the denoised frames (denoise with "
                     "<code>--confidence-aov</code>).</p>")
    return parts


def _html_numbers(data) -> list[str]:
    e = html.escape
    parts = ["<h2>Numbers</h2><table><tr><th>frame</th><th>relMSE noisy</th>"
             "<th>relMSE denoised</th><th>mean effective samples</th>"
             "<th>no history (&lt; 1.5)</th><th>denoise s</th></tr>"]
    for r in data["per_frame"]:
        nh = r.get("no_history_share")
        parts.append(f"<tr><td>{r['frame']}</td><td>{_fmt(r['relmse_noisy'])}</td>"
                     f"<td>{_fmt(r['relmse_denoised'])}</td><td>{_fmt(r.get('confidence_mean'), 3)}</td>"
                     f"<td>{'&ndash;' if nh is None else f'{100 * nh:.1f} %'}</td>"
                     f"<td>{_fmt(r['denoise_seconds'], 3)}</td></tr>")
    parts.append("</table>")
    if data["pairs"]:
        parts.append("<table><tr><th>pair</th><th>motion</th><th>change noisy</th>"
                     "<th>change denoised</th><th>flicker noisy</th><th>flicker denoised</th></tr>")
        for p in data["pairs"]:
            parts.append(f"<tr><td>{p['from']}&rarr;{p['to']}</td><td>{e(p['motion'])}</td>"
                         f"<td>{_fmt(p['change_noisy'])}</td><td>{_fmt(p['change_denoised'])}</td>"
                         f"<td>{_fmt(p['flicker_noisy'])}</td><td>{_fmt(p['flicker_denoised'])}</td></tr>")
        parts.append("</table>")
    return parts


def _html_settings(data) -> list[str]:
    e = html.escape
    parts = ["<h2>Settings and timings (from the denoised frames' headers)</h2>"]
    if data["settings"]:
        parts.append(f"<p class='meta'>quieten {e(str(data['version']))}</p><table>"
                     "<tr><th class='k'>setting</th><th class='k'>value</th></tr>")
        for k in sorted(data["settings"]):
            parts.append(f"<tr><td class='k'>{e(k)}</td><td class='k'><code>"
                         f"{e(json.dumps(data['settings'][k]))}</code></td></tr>")
        parts.append("</table>")
    else:
        parts.append("<p class='meta'>No settings recorded.</p>")
    secs = [r["denoise_seconds"] for r in data["per_frame"] if r["denoise_seconds"] is not None]
    devices = sorted({r["device"] for r in data["per_frame"] if r.get("device")})
    if secs:
        parts.append(f"<p>Denoising took {sum(secs):.2f} s over {len(secs)} frame(s) "
                     f"(median {float(np.median(secs)):.3f} s a frame) on "
                     f"{e(', '.join(devices) or 'an unrecorded device')}; reading and writing "
                     "the files are not included.</p>")
    else:
        parts.append("<p class='meta'>No timings recorded (denoise with --record-timing to "
                     "record them in each frame's header).</p>")
    return parts


# ----------------------------------------------------------------------------- writing
def write_text_atomic(path, text: str) -> Path:
    """Write ``text`` to ``path`` (quieten.atomic): the page is whole or absent (an existing
    page stays as it was on failure)."""
    path = Path(path)
    try:
        (path.parent if str(path.parent) else Path(".")).mkdir(parents=True, exist_ok=True)
        return atomic.write_text(path, text)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the report ({exc.strerror or exc})") from None


# ----------------------------------------------------------------------------- CLI
def add_report_parser(sub) -> None:
    p = sub.add_parser(
        "report",
        help="write an HTML review page of a denoised shot",
        description="One self-contained HTML page for approving a denoised shot: before/after "
                    "sheet, 4x crops where the change is largest and the confidence lowest, "
                    "flicker over time, relMSE with a reference, the confidence map, the "
                    "settings and timings from the headers (docs/report.md). Needs "
                    "pip install 'quieten[report]'.")
    p.add_argument("input", metavar="IN", help="the noisy input frame pattern")
    p.add_argument("-d", "--denoised", metavar="DENOISED", required=True,
                   help="the denoised frame pattern (quieten denoise -o)")
    p.add_argument("-o", "--output", metavar="HTML", required=True, help="the page to write")
    p.add_argument("--reference", metavar="REF",
                   help="clean reference frame pattern: adds relMSE and flicker against it")
    p.add_argument("--frames", metavar="SPEC", help="frames (default: every denoised frame)")
    p.add_argument("--pass", dest="pass_name", metavar="NAME",
                   help="the pass to review (default: the beauty recognised in IN's first "
                        "frame, as quieten denoise recognises it; '' = the default layer)")
    p.add_argument("--motion", dest="motion_layer", metavar="NAME",
                   help="motion layer for the flicker (default: the one the denoised frames' "
                        "settings record, else the recognised one)")
    p.add_argument("--motion-convention", metavar="CONV", choices=MOTION_CONVENTIONS,
                   help="its convention (default: recorded, else recognised)")
    p.add_argument("--no-auto", dest="auto", action="store_false",
                   help="do not recognise the layout of IN (the default layer, and the "
                        "recorded motion)")
    p.add_argument("--exposure", type=float, default=0.0, metavar="EV",
                   help="exposure of the view transform in stops (default 0)")
    g = p.add_argument_group("colour (OpenColorIO: pip install 'quieten[report]')")
    g.add_argument("--ocio", metavar="CONFIG",
                   help=f"OCIO config file or URI (default $OCIO, else {BUILTIN_CONFIG}; without "
                        "PyOpenColorIO the sRGB curve)")
    g.add_argument("--display", metavar="D", help="OCIO display (default: the config's)")
    g.add_argument("--view", dest="view_name", metavar="V",
                   help="OCIO view (default: the display's default view)")
    g.add_argument("--colorspace", metavar="NAME",
                   help="colour space of the input's pixels (default: its colorInteropID or "
                        "chromaticities header, else Rec.709 linear)")
    g.add_argument("--no-ocio", dest="use_ocio", action="store_false",
                   help="the plain sRGB curve even when PyOpenColorIO is installed")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def cmd_report(ns) -> int:
    if not math.isfinite(ns.exposure):
        raise BadInputError(f"option --exposure: {ns.exposure} is not a finite number")
    rep = build_report(ns.input, ns.denoised, ns.output, ns.reference, ns.frames, ns.pass_name,
                       ns.exposure, motion_layer=ns.motion_layer,
                       motion_convention=ns.motion_convention, auto=ns.auto,
                       view_options={"ocio": ns.ocio, "display": ns.display,
                                     "view": ns.view_name, "colorspace": ns.colorspace,
                                     "use_ocio": ns.use_ocio})
    for note in rep.data["notes"]:
        log.warning("%s", printable(note))
    print(rep.path)
    return errors.EXIT_OK
