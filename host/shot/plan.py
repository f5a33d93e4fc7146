"""What a shot needs, decided from its first frame: the passes, tracing, rejection, guides
(``Plan``, ``PassPlan``, ``make_plan``); nothing else is modelled or run."""
from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field

from quieten import aovs as qaovs
from quieten import camera, exr, motion
from quieten import guides as qguides
from quieten.errors import BadInputError, printable
from quieten.finish import check_finish
from quieten.settings import Settings, stage4

log = logging.getLogger(__name__)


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
    guide_ring: bool = False                      # stage 4 reads guides (normal-mode spatial pass)
    demodulate: str | None = None                 # albedo layer dividing the passes
    id_auto: bool = False                         # --id-mode auto: decided per frame's window
    nlm_tiles: bool | None = None                 # stage 4 in tiles (a CPU device); None: unknown
    seen_through: str | None = None               # --seen-through layer (stage 2b reads it)
    position: str | None = None                   # --position layer: the background's camera
    cameras: object | None = None                 # quieten.shot.cameras.ShotCameras (run's)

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
        if self.position:
            lines.append(f"world background's zero vectors moved by the camera fitted to "
                         f"{self.position!r} in each frame (else unknown)")
        if self.cameras is not None:
            lines.append("a frame whose motion layer is exactly zero: motion ESTIMATED from the "
                         f"cameras fitted to {self.position!r} of frames t-1, t, t+1 (surfaces "
                         "as if static, the background at infinity; --zero-motion camera)")
        if self.seen_through:
            lines.append(f"temporal samples scaled down where {self.seen_through!r} says the "
                         "pixel is seen through glass")
        return lines


def denoised_channels(image: "exr.ExrImage", layer: str) -> list[str]:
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


def log_compression(first: "exr.ExrImage", policy: str) -> None:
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
        passes.append(PassPlan(name, denoised_channels(first, name), ps))
    if not passes:
        raise BadInputError("every requested pass is marked skip: nothing to denoise")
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
    seen = seen_through_layer(settings.seen_through, first, passes[0].name)
    # only the acceptance (stage 2b) reads it: without temporal samples nothing changes
    if radius == 0 or not any(p.settings.rules == "normal" and p.settings.accept != "off"
                              for p in passes):
        seen = None
    position = position_layer(settings, first, passes[0].name) if fwd_given and radius else None
    return Plan(passes, radius, ident, id_mode, id_ch, settings.motion, fwd_given, bwd_given, h, w,
                window, feats, guide_ring, settings.demodulate, id_auto, seen_through=seen,
                position=position)


SEEN_THROUGH_AUTO = "Transmission Color"   # Cycles' pass: the colour light keeps through glass


def seen_through_layer(value: str, first: "exr.ExrImage", pass_name: str) -> str | None:
    """--seen-through's layer: 'none' (or None) -> None; 'auto' -> the Transmission Color layer
    of the first pass's view layer (its name's prefix) where the frame has one, else None; a
    name -> that layer, which must exist (refused here, not on frame 1)."""
    if value is None or value == "none":
        return None
    if value != "auto":
        first.get_pass(value)
        return value
    prefix = pass_name.rpartition(".")[0]
    want = f"{prefix}.{SEEN_THROUGH_AUTO}" if prefix else SEEN_THROUGH_AUTO
    return want if want in first.layers() else None


POSITION_AUTO = "Position"   # Cycles' pass: each pixel's world position, 0 on the background


def position_layer(settings: Settings, first: "exr.ExrImage", pass_name: str) -> str | None:
    """The layer the background's camera is fitted to (--zero-motion camera, --position), or
    None: the background's zero vectors stay unknown. auto takes the first pass's view layer's
    Position where the frame has one; --zero-motion camera needs the layer (refused here). One
    line gives the first frame's fit; each frame is fitted and judged on its own."""
    if not settings.camera_background or settings.position == "none":
        return None
    if settings.position != "auto":
        first.get_pass(settings.position)   # a missing layer fails here, not on frame 1
        layer = settings.position
    else:
        prefix = pass_name.rpartition(".")[0]
        layer = f"{prefix}.{POSITION_AUTO}" if prefix else POSITION_AUTO
        if layer not in first.layers():
            if settings.zero_motion == "camera":
                raise BadInputError(f"{printable(first.path)}: --zero-motion camera needs a "
                                    f"world-position layer ({layer!r} is not in the frame): "
                                    "name it with --position")
            return None
    position = first.get_pass(layer)
    if position.shape[0] < 3:
        raise BadInputError(f"{printable(first.path)}: position layer {printable(layer)!r} has "
                            f"{position.shape[0]} channel(s), a world position needs 3 (X, Y, Z)")
    conv = motion.convention(settings.motion_convention)
    raw = first.get_pass(settings.motion)[:conv.channels]
    if settings.zero_motion == "camera" and not (raw != 0).any():
        log.info("motion layer %r exactly zero: motion estimated (not rendered) from the cameras "
                 "fitted to %r of frames t-1, t, t+1, every surface taken as static (moving "
                 "objects left to the identifier), in each frame whose layer is zero",
                 settings.motion, layer)
        return layer
    m = motion.to_internal(conv.name, raw, zero_vectors=settings.zero_vectors)
    if first.locate(layer)[0].data_window != first.locate(settings.motion)[0].data_window:
        log.info("world background's zero vectors moved by the camera fitted to %r in each "
                 "frame where the fit is good", layer)
        return layer
    fit = camera.fit_camera(position, m.backward, m.backward_valid, m.forward,
                            m.forward_valid, origin=first.locate(layer)[0].data_window[0])
    # decided per frame (quieten.shot.inputs), so that any chunk of the shot gives the same bits
    log.info("world background's zero vectors moved by the camera fitted to %r in each frame "
             "where the fit is good; the first frame: %s", layer, fit.describe())
    return layer


def _replace(s: Settings, **kw) -> Settings:
    return dataclasses.replace(s, **kw)

