"""The ``--finish`` step: after stages 1-3 (instead of stage 4, or after it), hand each denoised
frame with its albedo and normal to Intel Open Image Denoise.

The temporal blend has already cut the noise (about 1/sqrt(n) for n accepted samples) and made
it stable from frame to frame; OIDN then removes the spatial rest with the guides. OIDN comes
from the optional ``pyoidn`` package (``pip install quieten[oidn]``): ``check_finish`` says so
before any frame is processed, ``quieten.oidn`` raises the same error if it is called anyway.
"""
from __future__ import annotations

import numpy as np

from quieten import oidn
from quieten.errors import BadInputError
from quieten.method import MIN_COUNT
from quieten.settings import FINISHES


def check_finish(name: str, quality: str = "high") -> None:
    """Fail fast (BadInputError) on an unknown finisher, a bad quality, or missing pyoidn."""
    if name not in FINISHES:
        raise BadInputError(f"option --finish: {name!r} is not one of {', '.join(FINISHES)}")
    if name == "oidn":
        if quality not in oidn.QUALITIES:
            raise BadInputError(f"option --finish-quality: {quality!r} is not one of "
                                f"{', '.join(oidn.QUALITIES)}")
        oidn._pyoidn()  # raises the "pip install quieten[oidn]" error when the extra is missing


def split_guides(stack: np.ndarray | None, feats) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The albedo and normal planes of a quieten.guides stack (None where absent)."""
    if stack is None:
        return None, None
    albedo = normal = None
    c0 = 0
    for f in feats:
        part = stack[c0:c0 + f.channels]
        c0 += f.channels
        if f.kind == "albedo" and albedo is None:
            albedo = part
        elif f.kind == "normal" and normal is None:
            normal = part
    return albedo, normal


def finish(name: str, image: np.ndarray, albedo: np.ndarray | None = None,
           normal: np.ndarray | None = None, quality: str = "high",
           hdr: bool = True) -> np.ndarray:
    """Apply finisher ``name`` to one pass of one frame: (C, H, W) float32 -> (C, H, W) float32.

    ``none`` returns the image as is. ``oidn`` needs C = 3 (RGB) or 1 (given to OIDN as grey
    RGB, their mean returned); the normal is used only with an albedo (OIDN's rule). Non-finite
    values in the guides are replaced by 0 so that one bad pixel does not stop a frame; in the
    image they are an error (quieten.oidn), since stages 1-3 never produce them.
    """
    if name == "none":
        return image
    if name != "oidn":
        raise BadInputError(f"unknown finisher {name!r} (one of {', '.join(FINISHES)})")
    x = np.asarray(image, np.float32)
    if x.ndim != 3 or x.shape[0] not in (1, 3):
        raise BadInputError(f"--finish oidn takes RGB or single-channel passes, not shape {x.shape}")
    grey = x.shape[0] == 1
    if grey:
        x = np.repeat(x, 3, axis=0)
    a = None if albedo is None else np.nan_to_num(np.asarray(albedo, np.float32)[:3],
                                                  nan=0.0, posinf=0.0, neginf=0.0)
    n = None
    if a is not None and normal is not None:
        n = np.nan_to_num(np.asarray(normal, np.float32)[:3], nan=0.0, posinf=0.0, neginf=0.0)
        n = np.clip(n, -1.0, 1.0)
    if a is not None:
        a = np.clip(a, 0.0, 1.0)  # OIDN's albedo range; emissive albedos above 1 carry no extra sense
    out = oidn.denoise_oidn(x, a, n, hdr=hdr, quality=quality)
    return out.mean(axis=0, keepdims=True) if grey else out


def own_share(confidence: np.ndarray) -> np.ndarray:
    """(H, W) float32 share of the frame's own pass finished in --finish-fallback oidn's mix:
    1 - min(1, c / MIN_COUNT) for stage 2b's effective sample count c (below 0: 0), so 1 at
    c = 0, 2/3 where only the pixel's own sample was accepted (its blend is then the raw frame
    inside a clean image, a mix of noise levels OIDN does poorly on), 0 from MIN_COUNT samples
    (stage 3 trusted its blend); not finite: 1 (nothing says the samples helped)."""
    c = np.asarray(confidence, np.float32)
    with np.errstate(invalid="ignore"):
        share = np.float32(1.0) - np.clip(c / np.float32(MIN_COUNT), 0.0, 1.0)
    return np.where(np.isfinite(c), share, np.float32(1.0)).astype(np.float32)


def mix_own(finished: np.ndarray, own_finished: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """The finish of the blend and that of the frame's own pass, mixed per pixel by own_share:
    (C, H, W) float32 each, (H, W) confidence -> (C, H, W) float32."""
    a = np.asarray(own_share(confidence))[None]
    f, o = np.asarray(finished, np.float32), np.asarray(own_finished, np.float32)
    with np.errstate(invalid="ignore", over="ignore"):
        mixed = (np.float32(1.0) - a) * f + a * o
    # the ends exactly: a share of 0 or 1 keeps that value's bits (and its Inf, never 0 x Inf)
    return np.where(a == 0, f, np.where(a == 1, o, mixed)).astype(np.float32)
