"""The review page's view transform (``quieten report``, docs/report.md): OpenColorIO when
PyOpenColorIO is installed (``--ocio CONFIG --display D --view V``; by default ``$OCIO``, else
the built-in :data:`BUILTIN_CONFIG`), else the sRGB curve of IEC 61966-2-1. Every transform
names itself (:attr:`ViewTransform.name`), and the page states the one it used.

The input colour space of an OCIO transform is ``--colorspace``, else the frame's
``colorInteropID`` header when the config knows it, else its ``chromaticities`` when they are
Rec.709, ACES AP1 or AP0 primaries, else Rec.709 linear (OpenEXR's meaning of a file without
chromaticities), else the config's ``scene_linear`` role.
"""
from __future__ import annotations

import html
import os
from dataclasses import dataclass, field

import numpy as np

from quieten.errors import BadInputError

NAN_COLOUR = (255, 0, 255)  # non-finite pixels on the sheet, crops and flipbooks
BUILTIN_CONFIG = "ocio://cg-config-latest"   # shipped inside OpenColorIO 2.2+

SRGB_NAME = ("display = sRGB(clip(2^EV &times; linear, 0, 1)) with the sRGB transfer curve "
             "of IEC 61966-2-1 (12.92&nbsp;x below 0.0031308, 1.055&nbsp;x<sup>1/2.4</sup>"
             "&nbsp;&minus;&nbsp;0.055 above), 8 bits")
COMMON = ("the first three channels of the pass (a one-channel pass as grey); NaN/Inf pixels "
          "in magenta")

# Primaries (red, green, blue xy) and white (D65, or ACES' ~D60) -> the interop ID of the
# linear colour space they define (OCIO 2.5 colour interop IDs, the cg-config's aliases).
_PRIMARIES = (
    ((0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290), "lin_rec709_scene"),
    ((0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767), "lin_ap1_scene"),
    ((0.7347, 0.2653, 0.0, 1.0, 0.0001, -0.077, 0.32168, 0.33767), "lin_ap0_scene"),
)
REC709_LINEAR = "lin_rec709_scene"


def srgb_oetf(x: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve on [0, 1] (IEC 61966-2-1)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def _rgb(img: np.ndarray, exposure: float):
    """(C, H, W) -> (H, W, 3) float64 finite linear x 2^EV, and the mask of non-finite pixels."""
    a = np.asarray(img, np.float64)
    a = np.repeat(a[:1], 3, axis=0) if a.shape[0] < 3 else a[:3]
    bad = ~np.isfinite(a).all(axis=0)
    with np.errstate(invalid="ignore", over="ignore"):
        a = np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0) * 2.0 ** exposure
    return a.transpose(1, 2, 0), bad


def _to_uint8(display: np.ndarray, bad: np.ndarray) -> np.ndarray:
    out = np.rint(np.clip(np.nan_to_num(display, nan=0.0), 0.0, 1.0) * 255.0).astype(np.uint8)
    out[bad] = NAN_COLOUR
    return out


@dataclass
class ViewTransform:
    """Linear scene pixels -> 8-bit display pixels. ``name``: HTML naming the transform;
    ``record``: the same facts for the page's JSON."""
    name: str
    record: dict
    _cpu: object = field(default=None, repr=False)

    def apply(self, img: np.ndarray, exposure: float = 0.0) -> np.ndarray:
        """(C, H, W) linear -> (H, W, 3) uint8."""
        rgb, bad = _rgb(img, exposure)
        if self._cpu is None:
            return _to_uint8(srgb_oetf(rgb), bad)
        flat = np.ascontiguousarray(rgb.reshape(-1, 3), np.float32)
        self._cpu.applyRGB(flat)  # in place, float32
        return _to_uint8(flat.reshape(rgb.shape), bad)


SRGB = ViewTransform(f"{SRGB_NAME}; {COMMON}", {"kind": "srgb"})


def _ocio_module():
    try:
        import PyOpenColorIO
    except ImportError:
        return None
    return PyOpenColorIO


def _known_space(config, name: str | None):
    return config.getColorSpace(name) if name else None


def input_colorspace(config, header: dict | None) -> tuple[str, str]:
    """(colour space name in ``config``, why) for pixels whose EXR header is ``header``."""
    header = header or {}
    interop = header.get("colorInteropID")
    if isinstance(interop, bytes):
        interop = interop.decode("utf-8", "replace")
    if isinstance(interop, str) and _known_space(config, interop) is not None:
        return config.getColorSpace(interop).getName(), f"the input's colorInteropID {interop!r}"
    chroma = header.get("chromaticities")
    if chroma is not None:
        values = tuple(float(v) for v in np.ravel(chroma))
        for primaries, ident in _PRIMARIES:
            if len(values) == 8 and np.allclose(values, primaries, atol=2e-3):
                space = _known_space(config, ident)
                if space is not None:
                    return space.getName(), f"the input's chromaticities ({ident})"
        why = "the input's chromaticities are not Rec.709, AP1 or AP0"
    else:
        why = "no chromaticities in the input: Rec.709 primaries (the OpenEXR default)"
    space = _known_space(config, REC709_LINEAR) if chroma is None else None
    if space is not None:
        return space.getName(), why
    role = config.getColorSpace("scene_linear")
    if role is None:
        raise BadInputError("the OCIO config has no scene_linear role and the input's colour "
                            "space is not recognised: give --colorspace NAME")
    return role.getName(), why + ": the config's scene_linear role"


def choose_view(ocio: str | None = None, display: str | None = None, view: str | None = None,
                colorspace: str | None = None, header: dict | None = None,
                use_ocio: bool = True) -> ViewTransform:
    """The report's transform: OCIO (``ocio``, else ``$OCIO``, else :data:`BUILTIN_CONFIG`) when
    PyOpenColorIO is installed and ``use_ocio``, else :data:`SRGB`. ``BadInputError`` for an
    unloadable config, an unknown display, view or colour space, or OCIO options without
    PyOpenColorIO."""
    asked = [f for f, v in (("--ocio", ocio), ("--display", display), ("--view", view),
                            ("--colorspace", colorspace)) if v]
    if not use_ocio:
        if asked:
            raise BadInputError(f"{', '.join(asked)} and --no-ocio contradict each other")
        return SRGB
    OCIO = _ocio_module()
    if OCIO is None:
        if asked:
            raise BadInputError(f"{', '.join(asked)} need PyOpenColorIO, an optional extra: "
                                "pip install 'quieten[report]'")
        return SRGB
    source = ocio or os.environ.get("OCIO") or BUILTIN_CONFIG
    from_what = "--ocio" if ocio else ("$OCIO" if os.environ.get("OCIO") else "built in")
    try:
        config = OCIO.Config.CreateFromFile(source)
    except Exception as exc:  # OCIO raises its own Exception type for every load failure
        raise BadInputError(f"OCIO config {source!r} ({from_what}): cannot load it "
                            f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    displays = list(config.getDisplays())
    display = display or config.getDefaultDisplay()
    if display not in displays:
        raise BadInputError(f"--display {display!r}: not a display of {source} (displays: "
                            f"{', '.join(displays)})")
    views = list(config.getViews(display))
    view = view or config.getDefaultView(display)
    if view not in views:
        raise BadInputError(f"--view {view!r}: not a view of display {display!r} in {source} "
                            f"(views: {', '.join(views)})")
    if colorspace:
        if config.getColorSpace(colorspace) is None:
            raise BadInputError(f"--colorspace {colorspace!r}: not a colour space of {source}")
        space, why = config.getColorSpace(colorspace).getName(), "--colorspace"
    else:
        space, why = input_colorspace(config, header)
    try:
        cpu = config.getProcessor(OCIO.DisplayViewTransform(src=space, display=display,
                                                            view=view)).getDefaultCPUProcessor()
    except Exception as exc:
        raise BadInputError(f"OCIO {source}: no transform from {space!r} to {display!r} / "
                            f"{view!r} ({str(exc).splitlines()[0]})") from None
    e = html.escape
    name = (f"OpenColorIO {e(OCIO.__version__)}, config <code>{e(source)}</code> ({e(from_what)}; "
            f"{e(config.getName() or 'unnamed')}): colour space <code>{e(space)}</code> "
            f"({e(why)}) &rarr; display <code>{e(display)}</code>, view <code>{e(view)}</code>, "
            f"applied to 2^EV &times; linear, clipped to [0, 1], 8 bits; {COMMON}")
    record = {"kind": "ocio", "ocio_version": OCIO.__version__, "config": source,
              "config_from": from_what, "config_name": config.getName(), "colorspace": space,
              "colorspace_from": why, "display": display, "view": view}
    return ViewTransform(name, record, cpu)
