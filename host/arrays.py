"""The Python API's in-memory form: ``quieten.Denoiser(**knobs).denoise(window)`` for a
compositor or a pipeline that holds a window of frames as numpy arrays (docs/api.md).

Each frame's arrays become an image in memory (quieten.exr.in_memory, each array's float16 or
float32 kept as HALF or FLOAT), read as a file's frame is (quieten.shot.inputs.frame_inputs),
planned, run on the window (quieten.shot.window) and finished (quieten.shot.outputs) by the
file path's own code, so the same window gives the same pixels. The device, its programs and
the ring stay between calls while the frames keep their size and layers.
"""
from __future__ import annotations

import difflib
import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pyopencl as cl

from quieten import exr
from quieten.api import KNOBS, replace_settings, settings_from_keywords, unknown_keyword
from quieten.device import Device
from quieten.errors import BadInputError, DeviceError
from quieten.settings import Settings
from quieten.shot.inputs import frame_inputs, log_input_defects
from quieten.shot.outputs import finish_frame
from quieten.shot.plan import make_plan
from quieten.shot.window import Window

log = logging.getLogger(__name__)

# a frame's keys -> the layer made of it and its channels' names (in the order given)
LAYERS = {"beauty": "RGBA", "ident": "RGBA", "motion": "XYZW", "albedo": "RGBA",
          "normal": "XYZ"}
FRAME_KEYS = (*LAYERS, "aovs")
GUIDES = ("albedo", "normal")   # stage 4's guides, in the order the file path finds them
MEMORY = "memory.####.exr"      # the settings' patterns: no file is read or written
# knobs that name files or layers: in memory the frame's keys give them
NOT_IN_MEMORY = {
    "output": "no file is written", "skip_existing": "no file is written",
    "overwrite_input": "no file is read", "shot_range": "the window is given",
    "allow_missing_handles": "the window is given (None for an absent frame)",
    "compression": "no file is written", "record_timing": "no file is written",
    "io_overlap": "no file is read", "max_memory": "frames are denoised whole",
    "passes": "the frame's 'beauty' is denoised", "ident": "give the frame's 'ident'",
    "motion": "give the frame's 'motion'", "guides": "give the frame's 'albedo', 'normal'",
    "light_aovs": "give the frame's 'aovs'", "demodulate": "quieten.denoise takes it",
    "seen_through": "quieten.denoise takes it",
    "confidence_aov": "the confidence is returned", "frames": "the window is given",
    "input": "the window is given",
}


@dataclass(frozen=True)
class DenoisedFrame:
    """The centre frame denoised: arrays in the layout the window's beauty was given in."""
    beauty: np.ndarray                 # float32, its alpha (4th channel) as given
    aovs: dict[str, np.ndarray]        # each light AOV, co-denoised with the beauty's weights
    confidence: np.ndarray | None      # (H, W) effective temporal samples; None: none gathered


def _layout(beauty, layout: str) -> str:
    a = np.asarray(beauty)
    if layout in ("chw", "hwc"):
        return layout
    if layout != "auto":
        raise BadInputError(f"layout {layout!r} is not one of auto, chw, hwc")
    if a.ndim != 3:
        raise BadInputError(f"beauty of shape {a.shape}: (C, H, W) or (H, W, C) with 3 or 4 "
                            "channels")
    if a.shape[0] in (3, 4) and a.shape[2] not in (3, 4):
        return "chw"
    if a.shape[2] in (3, 4) and a.shape[0] not in (3, 4):
        return "hwc"
    raise BadInputError(f"beauty of shape {a.shape} reads as (C, H, W) and (H, W, C): give "
                        "layout='chw' or layout='hwc'")


def _planar(key: str, value, layout: str, size) -> np.ndarray:
    """(C, H, W) float16 or float32 of a frame's array (other dtypes become float32)."""
    a = np.asarray(value)
    if a.dtype not in (np.float16, np.float32):
        a = a.astype(np.float32)
    if a.ndim == 2:
        a = a[None]
    elif a.ndim == 3 and layout == "hwc":
        a = a.transpose(2, 0, 1)
    elif a.ndim != 3:
        raise BadInputError(f"{key!r} of shape {np.shape(value)}: (C, H, W), (H, W, C) or (H, W)")
    if size is not None and a.shape[1:] != size:
        raise BadInputError(f"{key!r} is {a.shape[2]}x{a.shape[1]} pixels, the beauty "
                            f"{size[1]}x{size[0]}")
    return a


def check_keys(frame: Mapping) -> None:
    """A frame's keys are FRAME_KEYS, its beauty among them."""
    unknown = [k for k in frame if k not in FRAME_KEYS]
    if unknown:
        close = difflib.get_close_matches(unknown[0], FRAME_KEYS, n=1)
        raise BadInputError(f"frame key {unknown[0]!r} is not one of {', '.join(FRAME_KEYS)}"
                            + (f" (did you mean {close[0]!r}?)" if close else ""))
    if "beauty" not in frame:
        raise BadInputError("a frame needs its 'beauty'")


def frame_image(frame: Mapping, layout: str, size=None) -> "exr.ExrImage":
    """One frame's arrays as an image in memory: layer ``key`` holds channels ``key.R`` ...
    (``key.X`` ... for motion and normal); each light AOV its own layer."""
    check_keys(frame)
    beauty = _planar("beauty", frame["beauty"], layout, size)
    if beauty.shape[0] not in (3, 4):
        raise BadInputError(f"beauty has {beauty.shape[0]} channels: 3 (RGB) or 4 (RGBA)")
    layers = {"beauty": beauty}
    layers |= {k: _planar(k, frame[k], layout, beauty.shape[1:]) for k in LAYERS
               if k != "beauty" and frame.get(k) is not None}
    for name, value in (frame.get("aovs") or {}).items():
        if name in LAYERS:
            raise BadInputError(f"light AOV {name!r}: the name of a frame key; name it otherwise")
        layers[name] = _planar(f"aovs[{name!r}]", value, layout, beauty.shape[1:])
    channels = {}
    for name, a in layers.items():
        names = LAYERS.get(name, "RGBA")
        if a.shape[0] > len(names):
            raise BadInputError(f"{name!r} has {a.shape[0]} channels, at most {len(names)}")
        channels |= {f"{name}.{c}": a[i] for i, c in enumerate(names[:a.shape[0]])}
    return exr.in_memory(channels)


def window_frames(window, centre: int | None) -> tuple[list, int]:
    """(per-frame dicts or None, the centre's index) of a list of frames or a dict of arrays
    stacked along a first axis of frames."""
    if isinstance(window, Mapping):
        if np.ndim(window.get("beauty")) != 4:
            return [window], 0 if centre is None else centre
        n = len(window["beauty"])
        frames = [{k: (v[i] if k != "aovs" else {a: x[i] for a, x in v.items()})
                   for k, v in window.items() if v is not None} for i in range(n)]
    else:
        frames = list(window)
    if centre is None:
        if len(frames) % 2 == 0:
            raise BadInputError(f"a window of {len(frames)} frames has no centre: give centre=")
        centre = len(frames) // 2
    if not 0 <= centre < len(frames) or frames[centre] is None:
        raise BadInputError(f"centre {centre}: no frame there in a window of {len(frames)}")
    return frames, centre


def _structure(image) -> tuple:
    """What the plan and the ring depend on: the size and every layer's channels."""
    return image.shape, tuple((k, tuple(v)) for k, v in image.layers().items())


class Denoiser:
    """Denoises the centre frame of a window of frames held in memory; keeps the device, its
    programs and the frame ring between calls (docs/api.md)."""

    def __init__(self, device=None, **knob_values):
        for name in knob_values:
            if name in NOT_IN_MEMORY:
                raise TypeError(f"Denoiser() takes no {name!r}: {NOT_IN_MEMORY[name]}")
            if name not in KNOBS:
                raise unknown_keyword(name, [k for k in KNOBS if k not in NOT_IN_MEMORY],
                                      "Denoiser")
        opened = device if isinstance(device, Device) else None
        self.settings = settings_from_keywords(
            MEMORY, MEMORY, device=None if opened else device, auto=False,
            knob_values=knob_values, caller="Denoiser")
        self.device = opened or Device(self.settings.device,
                                       vector_width=self.settings.vector_width)
        if opened is not None and self.settings.vector_width is not None:
            self.device.set_vector_width(self.settings.vector_width)
        self.launches: dict[str, int] = {}
        self.plan = self.window = None
        self._shape_key = None

    @property
    def radius(self) -> int:
        """Frames used on each side of the centre."""
        return self.settings.radius if self.settings.temporal else 0

    def _prepare(self, image) -> Settings:
        """The settings, plan and window for frames shaped as ``image`` (kept while they are)."""
        layers = image.layers()
        s = replace_settings(self.settings, passes=["beauty"],
                             ident="ident" if "ident" in layers else None,
                             motion="motion" if "motion" in layers else None,
                             guides=[g for g in GUIDES if g in layers],
                             light_aovs=[n for n in layers if n not in LAYERS])
        if _structure(image) != self._shape_key:
            self.plan = make_plan(s, image, image.path)
            self.window = Window(self.device, self.plan, self.launches)
            self._shape_key = _structure(image)
            for line in self.plan.describe():
                log.debug("%s", line)
        return s

    def denoise(self, window, centre: int | None = None, *, layout: str = "auto") -> DenoisedFrame:
        """The centre frame of ``window`` denoised. ``window``: a list of per-frame dicts (None
        for a frame that does not exist, at a shot's ends), frames in order, the centre in the
        middle unless ``centre`` gives its index; or a dict of the same keys whose arrays are
        stacked along a first axis of frames. Keys: 'beauty' (3 or 4 channels), 'ident',
        'motion' (in the ``motion_convention`` knob's convention), 'albedo', 'normal', 'aovs'
        (name -> array). ``layout``: 'chw', 'hwc' or 'auto' (from the beauty's shape)."""
        frames, centre = window_frames(window, centre)
        check_keys(frames[centre])
        layout = _layout(frames[centre].get("beauty"), layout)
        r = self.radius
        first = frame_image(frames[centre], layout)
        size = first.shape
        images = {i: (first if i == centre else frame_image(frames[i], layout, size))
                  for i in range(max(centre - r, 0), min(centre + r + 1, len(frames)))
                  if frames[i] is not None}
        for i, image in images.items():
            if _structure(image) != _structure(first):
                raise BadInputError(f"frame {i} of the window has layers "
                                    f"{sorted(image.layers())}, the centre {sorted(first.layers())}")
        s = self._prepare(first)
        try:
            return self._run(s, images, centre, layout)
        except cl.Error as exc:
            raise DeviceError(f"device failure on {self.device.info.name}: {exc}") from exc

    def _run(self, s: Settings, images: dict, centre: int, layout: str) -> DenoisedFrame:
        """The file path's steps on the window: inputs, ring, choices, stages 2-4, finish."""
        plan, win = self.plan, self.window
        win.reset()
        fis = {}
        for i in sorted(images):
            fis[i] = frame_inputs(plan, s, images[i], i)
            log_input_defects(fis[i], plan)
            win.insert(fis[i], 1, fis.get(i - 1))
        win.choose([fis[i] for i in sorted(fis)])  # the frame's own window (docs/farm.md)
        denoised, confidence = win.denoise(centre, 1)
        finish_frame(plan, s, fis[centre], denoised, confidence)
        image = fis[centre].image
        out = {name: image.get_pass(name) for name in image.layers()
               if name == "beauty" or name not in LAYERS}
        if layout == "hwc":
            out = {k: np.ascontiguousarray(v.transpose(1, 2, 0)) for k, v in out.items()}
        beauty = out.pop("beauty")
        return DenoisedFrame(beauty, out, confidence.get("beauty"))
