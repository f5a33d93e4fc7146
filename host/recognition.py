"""Recognising a shot's layers from its first frame's headers: the renderer (Blender Cycles,
Arnold, Karma, ...), the beauty and light passes, the identifier, the motion vectors and their
convention. ``quieten config --init`` writes what :func:`recognise` finds; ``quieten denoise``
without a config uses it (:func:`auto_settings`), so both share this one source.
"""
from __future__ import annotations

import dataclasses
import logging
import os
import re
import sys
import types
from pathlib import Path
from typing import Any

from quieten import channels as chan
from quieten.errors import BadInputError, printable
from quieten.exr import read_header
from quieten.frames import FramePattern
from quieten.guides import find_guides
from quieten.settings import Settings

log = logging.getLogger(__name__)

# Renderer recognition: (name, header-key prefixes, Software substrings, channel-name hints).
# Evidence is heuristic; it only picks comments and conventions that are stated in the file.
_RENDERERS = (
    ("Arnold", ("arnold/",), ("arnold", "mtoa", "htoa", "ktoa", "c4dtoa"),
     ("diffuse_direct", "diffuse_indirect", "specular_direct", "specular_indirect",
      "sss_direct", "transmission_direct", "crypto_object")),
    ("RenderMan", ("renderman", "prman"), ("renderman", "prman"),
     ("ci", "directdiffuse", "indirectdiffuse", "directspecular", "__pworld", "__nworld")),
    ("Karma", ("karma",), ("karma", "houdini", "husk"),
     ("combineddiffuse", "directdiffuse", "combinedglossyreflection", "combinedemission")),
    ("V-Ray", ("vrayinfo/", "vray"), ("v-ray", "vray"),
     ("vraylighting", "vrayglobalillumination", "vrayreflection", "vrayselfillumination",
      "vrayvelocity", "vrayrenderid")),
)


def recognise_renderer(headers: list[dict], layer_names: list[str]) -> tuple[str, str]:
    """(renderer, why) from the part headers and the layer names; ``('unknown', ...)``."""
    keys = {k for h in headers for k in h}
    software = " ".join(str(h.get("Software", h.get("software", ""))) for h in headers[:1])
    if "BlenderMultiChannel" in keys or software.lower().startswith("blender") \
            or any(n.startswith("ViewLayer.") for n in layer_names):
        why = [w for w, hit in (("BlenderMultiChannel header", "BlenderMultiChannel" in keys),
                                (f"Software {software!r}", bool(software)),
                                ("ViewLayer. channel names",
                                 any(n.startswith("ViewLayer.") for n in layer_names))) if hit]
        samples = [str(h[k]) for h in headers[:1] for k in h
                   if k.startswith("cycles.") and k.endswith(".samples")]
        if any(k.startswith("cycles.") for k in keys):
            why.append(f"cycles.* attributes ({samples[0]} samples)" if samples
                       else "cycles.* attributes")
            return "Blender Cycles", ", ".join(why)
        return "Blender", ", ".join(why) + " (no cycles.* attributes: Eevee or Workbench?)"
    if any(k == "quieten.synthetic" for k in keys):
        return "quieten.synthetic", "quieten.synthetic header"
    lowered = {base_name(n) for n in layer_names}
    for name, prefixes, soft, hints in _RENDERERS:
        why = []
        hk = sorted(k for k in keys if k.lower().startswith(prefixes))
        if hk:
            why.append(f"header {hk[0]}")
        if any(s in software.lower() for s in soft):
            why.append(f"Software {software!r}")
        hit = sorted(h for h in hints if h in lowered)
        if hit:
            why.append("channel names " + ", ".join(hit[:3]))
        if why:
            return name, ", ".join(why)
    return "unknown", "no renderer-specific header attribute or channel name"


def base_name(layer: str) -> str:
    """Base pass name, lower case, no separators: ``ViewLayer.Diffuse Direct`` -> ``diffusedirect``."""
    base = layer.rsplit(".", 1)[-1] if "." in layer else layer
    return re.sub(r"[\s_\-]+", "", base).lower()


# Pass classes, tested in this order on the normalised base name.
_DATA_FIRST = ("denoising", "albedo", "color", "colour", "filter")  # colours, not light
_SKIP = ("emit", "emission", "emissive", "selfillum", "incandescence", "environment", "env",
         "background")
_LIGHT = ("diffuse", "glossy", "specular", "reflect", "refract", "transmission", "transmit",
          "sss", "subsurface", "coat", "sheen", "volume", "direct", "indirect", "lighting",
          "globalillumination", "caustic")
_BEAUTY = ("", "combined", "beauty", "rgba", "rgb", "c", "ci")
_PREF = ("pref", "__pref", "prest", "rest")
_POSITION = ("p", "position", "pworld", "__pworld", "worldposition", "vrayworldposition")
_OBJECT_ID = ("objectindex", "indexob", "id", "objectid", "objid", "vrayobjectid",
              "vrayrenderid", "renderid")
_FORWARD = ("motion", "forward", "motionvector", "motionvectors", "mv", "fwd")
_OTHER_MOTION = ("vector", "velocity", "vrayvelocity", "dpdtime", "motionvector", "motionvectors")


def _classify(name: str) -> str:
    n = base_name(name)
    if any(w in n for w in _DATA_FIRST):
        return "data"
    if n in _SKIP or any(n.startswith(w) for w in ("emit", "emission", "emissive", "selfillum",
                                                   "vrayselfillum", "environment")):
        return "skip"
    if n in _BEAUTY:
        return "beauty"
    if any(w in n for w in _LIGHT):
        return "light"
    return "data"


def _candidates(image) -> list[tuple[str, list[str]]]:
    """(name as quieten addresses it, pass channels) for every layer, plus every channel that
    belongs to no layer group (``id`` beside ``R,G,B,A``) by its full name."""
    out = []
    for name, names in image.layers().items():
        try:
            _, group = image.locate(name)
        except BadInputError:
            group = []
        if group:
            out.append((name, group))
        out += [(c, [c]) for c in names if c not in group]
    return out


@dataclasses.dataclass
class Layout:
    """What :func:`recognise` finds in a shot's first frame (headers only): the one source of
    ``config --init``'s proposals and of ``quieten denoise``'s choices without a config."""
    renderer: str
    why: str
    ident: tuple | None            # (layer, mode, note)
    motion: tuple | None           # (layer, convention, note)
    other_motion: list             # vector-like layers in no known convention
    denoise: list                  # (layer, channels, kind): kind beauty | light | colour
    skips: list                    # (layer, channels): emission / environment
    data: list                     # layers copied untouched

    @property
    def beauty(self) -> str | None:
        """The beauty pass, else the first colour layer; None when neither was found."""
        for kind in ("beauty", "colour"):
            hit = next((n for n, _, k in self.denoise if k == kind), None)
            if hit is not None:
                return hit
        return None


def recognise(image) -> Layout:
    """The renderer and the roles of a frame's layers (``image`` from ``read_header``)."""
    path = image.path
    headers = [p.header for p in image.parts]
    cands = _candidates(image)
    layer_names = [n for n, _ in cands]
    renderer, why = recognise_renderer(
        headers, layer_names + [c for p in image.parts for c in p.channel_types])
    by_norm = [(name, chs, base_name(name)) for name, chs in cands]
    blender = renderer.startswith("Blender")
    uint = {c for p in image.parts for c, t in p.channel_types.items()
            if t is not None and getattr(t, "name", str(t)).endswith("UINT")}

    def find(names, *, min_ch=1, max_ch=99):
        for wanted in names:  # preference order of the list, then file order
            for name, chs, n in by_norm:
                if n == wanted and min_ch <= len(chs) <= max_ch:
                    yield name, chs

    # Identifier: Pref (constant on a rigid object) > world position > integer object id.
    ident = None
    for names, mode, note in (
            (_PREF, "distance", "object-space position: constant for a point on a rigid object, "
                                "so samples of other surfaces are rejected at sub-pixel scale"),
            (_POSITION, "distance", "world position (no Pref found): points on objects that move "
                                    "change P, so their samples are rejected; a Pref AOV is better"),
            (_OBJECT_ID, "exact", "integer object id (no Pref or P found): rejects samples of "
                                  "other objects, not of other points on the same one")):
        hit = next(find(names, min_ch=3) if mode == "distance" else find(names, max_ch=1), None)
        if hit:
            ident = (hit[0], mode, note)
            break
    if ident is None:
        crypto = next(((n, c) for n, c, k in by_norm if "crypto" in k and k.endswith("00")), None)
        if crypto:
            ch = crypto[1][0]  # rank-0 id: the hash of the frontmost object, equal values match
            ident = (ch, "exact", "Cryptomatte rank-0 id (no Pref, P or object id found)")

    # Motion: Blender's 4-channel Vector -> cycles; a 2-channel forward layer -> forward.
    motion = None
    if blender:
        hit = next(find(("vector",), min_ch=4, max_ch=4), None)
        if hit:
            motion = (hit[0], "cycles", "Blender's Vector pass (XYZW: to the previous and from "
                                        "the next frame, y up), read in its own convention")
    if motion is None:
        hit = next(find(_FORWARD, min_ch=2, max_ch=2), None)
        if hit:
            motion = (hit[0], "forward", "2-channel forward vectors, read as pixels, x right, "
                                         "y down in EXR rows: check the sign convention")
    others = [n for n, _, k in by_norm if k in _OTHER_MOTION and (motion is None or n != motion[0])]

    denoise = [(n, chs, _classify(n)) for n, chs in cands if len(chs) >= 3]
    denoise = [(n, chs, c) for n, chs, c in denoise if c in ("beauty", "light")
               and not set(chs[:3]) & uint]
    if blender and any(base_name(n) == "combined" for n, _, _ in denoise):
        denoise = [(n, chs, c) for n, chs, c in denoise if n != ""]  # no stray default layer
    skips = [(n, chs) for n, chs in cands if len(chs) >= 3 and _classify(n) == "skip"]
    used = {ident[0] if ident else None, motion[0] if motion else None}
    data = [n for n, chs in cands if n not in used and n not in {d[0] for d in denoise}
            and n not in {s[0] for s in skips}]
    if not denoise:
        # Nothing looks like light: propose the first colour layer rather than an empty list.
        colour = next(((n, chs) for n, chs in cands
                       if [chan.split_channel(c)[1].upper() for c in chs[:3]] == ["R", "G", "B"]
                       and not set(chs[:3]) & uint), None)
        if colour is None:
            raise BadInputError(f"{path}: no colour pass (R,G,B) to denoise; passes: "
                                f"{image.describe_passes()}")
        denoise = [(colour[0], colour[1], "colour")]
        data = [n for n in data if n != colour[0]]
    return Layout(renderer, why, ident, motion, others, denoise, skips, data)


def auto_settings(settings: Settings, explicit: set[str], log=None) -> Settings:
    """``quieten denoise`` without ``--config``: the roles :func:`recognise` finds in the first
    frame fill the settings no flag gave (the beauty pass, identifier, motion layer and its
    convention), each logged in one line with the flag that overrides it. A vector-like layer
    left unused is said so (a moving shot is never taken as static silently). Where nothing is
    recognised the settings are returned unchanged (the default layer, and its clear error)."""
    log = log or logging.getLogger("quieten")
    try:
        frames = FramePattern(settings.input).existing_frames()
    except BadInputError:
        return settings  # the run reports the pattern's problem
    if not frames:
        return settings
    try:
        image = read_header(FramePattern(settings.input).path(frames[0]))
        found = recognise(image)
    except BadInputError:
        return settings  # unreadable or no colour pass: the run gives today's clear error
    return apply_layout(settings, explicit, image, found, log)


def apply_layout(settings: Settings, explicit: set[str], image, found: Layout, log) -> Settings:
    """:func:`auto_settings`' choices from the layout ``found`` in ``image``, each logged."""
    changes: dict[str, Any] = {}
    note = "layout of %s (%s)" % (found.renderer, image.path.name)
    if "passes" not in explicit and found.beauty is not None:
        if found.beauty != "" or "" not in image.layers():
            changes["passes"] = [found.beauty]
        log.info("auto: pass %r, the beauty of the %s (--pass NAME overrides; --no-auto "
                 "turns recognition off)", found.beauty, note)
    if "ident" not in explicit and found.ident is not None:
        changes["ident"] = found.ident[0]
        if "id_mode" not in explicit:
            changes["id_mode"] = found.ident[1]
        log.info("auto: identifier %r, %s match: %s (--id NAME overrides)",
                 found.ident[0], changes.get("id_mode", settings.id_mode), found.ident[2])
    if "motion" not in explicit:
        if found.motion is not None:
            changes["motion"] = found.motion[0]
            if "motion_convention" not in explicit:
                changes["motion_convention"] = found.motion[1]
            log.info("auto: motion %r, convention %s: %s (--motion NAME and "
                     "--motion-convention override)", found.motion[0],
                     changes.get("motion_convention", settings.motion_convention), found.motion[2])
        elif found.other_motion:
            log.warning("auto: %s look like motion vectors in no known convention and are NOT "
                        "used: the shot is taken as static (convert to forward pixels and give "
                        "--motion NAME)", ", ".join(map(repr, found.other_motion)))
    if "guides" not in explicit and settings.guides is None:
        log.info("auto: stage 4 guides: the frame's albedo and normal layers when present "
                 "(--guide LAYER or --no-guides override)")
    return dataclasses.replace(settings, **changes).validate() if changes else settings


def unused_motion_warning(settings: Settings, image, log) -> None:
    """Say so when a shot is run static while its frame holds a vector layer (with --no-auto or
    a config without [motion])."""
    if settings.motion is not None:
        return
    try:
        found = recognise(image)
    except BadInputError:
        return
    layers = ([found.motion[0]] if found.motion else []) + found.other_motion
    if layers:
        log.warning("%s holds vector layer(s) %s but no --motion was given: the shot is taken "
                    "as static (no tracing)", printable(image.path.name),
                    ", ".join(map(repr, layers)))


@dataclasses.dataclass(frozen=True)
class Recognised:
    """What ``quieten denoise IN`` without a config would choose for a shot (``quieten.recognition``,
    docs/api.md): the passes, the identifier and its match, the motion layer and its convention,
    stage 4's guides; with the light passes found (``config --init`` proposes them as light
    AOVs; denoise co-denoises them only when asked: ``light_aovs=``)."""
    path: Path                    # the frame whose headers were read
    renderer: str
    why: str
    passes: tuple[str, ...]       # '' is the default layer
    identifier: str | None
    id_mode: str | None           # 'distance' | 'exact' | None
    motion: str | None
    motion_convention: str | None
    guides: tuple[str, ...]
    light_aovs: tuple[str, ...]
    unused_motion: tuple[str, ...]   # vector-like layers in no known convention: not used
    layout: Layout                # everything recognise() found (config --init's proposals)


def first_frame(path: str | os.PathLike) -> Path:
    """The file a shot's layout is read from: ``path`` itself when it is a file, else the
    first frame of the pattern on disk."""
    text = os.fspath(path)
    if Path(text).is_file():
        return Path(text)
    frames = FramePattern(text).existing_frames()
    if not frames:
        raise BadInputError(f"{text}: no frame of this pattern exists")
    return Path(FramePattern(text).path(frames[0]))


def recognise_shot(path: str | os.PathLike) -> Recognised:
    """The layout ``quieten denoise`` recognises in the shot ``path`` (a frame pattern or one
    frame), by the same functions (:func:`recognise`, :func:`apply_layout`, the guides'
    ``find_guides``); ``BadInputError`` when its first frame cannot be read or holds no colour."""
    frame = first_frame(path)
    image = read_header(frame)
    found = recognise(image)
    s = apply_layout(Settings(input=os.fspath(path)), set(), image, found, log)
    return Recognised(frame, found.renderer, found.why, tuple(s.passes), s.ident,
                      s.id_mode if s.ident else None, s.motion,
                      s.motion_convention if s.motion else None,
                      tuple(find_guides(image.layers())),
                      tuple(n for n, _, kind in found.denoise if kind == "light"),
                      tuple(found.other_motion) if s.motion is None else (), found)
