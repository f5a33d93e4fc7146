"""Motion estimated from the cameras where the renderer wrote none (``--zero-motion camera`` on a
frame whose motion layer is exactly zero: Cycles with motion blur on). Frame t's vectors come
from three cameras, each fitted to its own frame's Position layer alone (quieten.camera.fit_now):
P_t, P_{t-step} and P_{t+step}; every surface is taken as static (x' = P' X) and the world
background as at infinity, so a moving object gets the place it would have standing still and
the identifier rejects what is found there. The cross-frame read: a neighbour's file is read for
its Position alone and its camera kept (a few numbers per frame), so each frame's vectors depend
on the shot's frames on disk only, never on the chunk, the bands or the memory plan."""
from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

import numpy as np

from quieten import camera, exr
from quieten.errors import printable
from quieten.frames import FramePattern

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Estimate:
    """A frame's three cameras (None: that direction has no motion) and why any is missing."""
    now: camera.Projection | None
    previous: camera.Projection | None
    next: camera.Projection | None
    why: str | None = None       # one line: the fits that failed (None: every one is good)


def frame_camera(image, layer: str) -> camera.Projection | None:
    """The frame's own camera from its Position layer ``layer`` over the layer's own data window
    (display-window pixel coordinates), or None with too few geometry pixels."""
    return camera.fit_now(image.get_pass(layer), origin=image.locate(layer)[0].data_window[0])


def _problem(p: camera.Projection | None) -> str | None:
    return f"too few geometry pixels (< {camera.MIN_POINTS})" if p is None else p.problem()


@dataclass
class ShotCameras:
    """Each frame's own camera, fitted once and kept, for the frames of the shot on disk."""
    pattern: FramePattern
    frames: frozenset            # the shot's frames on disk (a neighbour outside: no motion)
    step: int
    layer: str                   # the Position layer
    _fits: dict = field(default_factory=dict, repr=False, compare=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def projection(self, frame: int, image=None) -> camera.Projection | None:
        """Frame ``frame``'s camera (its file read unless ``image`` is it), or None."""
        with self._lock:
            if frame in self._fits:
                return self._fits[frame]
        fit = frame_camera(image if image is not None else
                           exr.read_exr(self.pattern.path(frame)), self.layer)
        with self._lock:
            return self._fits.setdefault(frame, fit)

    def estimate(self, frame: int, image) -> Estimate:
        """Frame ``frame``'s cameras; a poor fit of its own camera leaves both directions
        without motion, a poor neighbour's its direction; the shot's first and last frames have
        no camera before or after them (that direction invalid, nothing logged)."""
        now = self.projection(frame, image)
        problems, lost = [], []
        if _problem(now):
            problems.append(f"this frame's camera: {_problem(now)}")
            now, lost = None, ["previous", "next"]
        near = {"previous": None, "next": None}
        for name, other in (("previous", frame - self.step), ("next", frame + self.step)):
            if now is None or other not in self.frames:
                continue
            p = self.projection(other)
            if _problem(p):
                problems.append(f"frame {other}'s camera: {_problem(p)}")
                lost.append(name)
            else:
                near[name] = p
        why = "; ".join(problems) or None
        if why:
            log.info("%s: motion estimated from the cameras is unknown towards the %s frame: %s",
                     printable(image.path), " and ".join(lost), why)
        return Estimate(now, near["previous"], near["next"], why)


def estimated_line(plan, est: Estimate | None) -> str | None:
    """The output header's line for a frame whose motion was estimated (None: the renderer's)."""
    if est is None:
        return None
    return (f"from the cameras fitted to {plan.position} of frames t-1, t, t+1 (surfaces as if "
            "static, the background at infinity)" + (f"; {est.why}" if est.why else ""))


def estimated_motion(est: Estimate, position: np.ndarray, origin) -> tuple:
    """(forward, forward_valid, backward, backward_valid) of frame's ``est`` on a canvas whose
    Position is ``position`` (C, H, W) and whose first pixel is ``origin``: float32 vectors,
    uint8 masks, as quieten.motion's internal layout."""
    out = []
    for other in (est.next, est.previous):
        v, ok = camera.estimated_vectors(position, est.now, other, origin)
        out += [v, ok.astype(np.uint8)]
    return tuple(out)
