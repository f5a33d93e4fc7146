"""The world background's motion from the camera, estimated from a frame's Position pass.

Cycles writes 0 in its Vector pass for the world background however the camera moves. A
frame's Position layer (the world position of each pixel's surface, 0 on the background)
gives the camera anyway: every geometry pixel projects through the frame's camera P_t at its
own pixel centre, and every static geometry pixel through P_{t-1} at ``p + B_t(p)`` and through
P_{t+1} at ``p + F_t(p)`` (the renderer's own vectors), so one frame gives all three 3x4
projections (a direct linear transform on normalised coordinates, then trimmed: moving
objects and depth-edge pixels are outliers). A point at infinity (the background) moves by the
homography ``M_{t-1} M_t^{-1}`` (M: the left 3x3 block). Pixel coordinates are display-window
pixels, x right, y down, centres at integers (quieten.motion's convention).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_POINTS = 4000         # geometry pixels a fit uses (a regular subsample): enough for 12 unknowns
MIN_POINTS = 64           # fewer geometry pixels than this: no fit (a frame of background)
MAX_ERROR = 0.5           # px, median reprojection error of a good fit (half-float Position: ~0.1)
MIN_INLIERS = 0.6         # share of the points a good fit explains (the rest: moving, edges)
MIN_AMBIGUITY = 30.0      # 2nd-smallest / smallest singular value: below, a planar or degenerate scene
TRIM_ROUNDS = 2           # refits on the inliers of the last fit
TRIM_SIGMAS = 3.0         # inlier: error within this many robust sigmas of the last fit's inliers
TRIM_FLOOR = 0.05         # px: an inlier threshold never below this (exact data has sigma ~ 0)
SMOOTH = 0.25             # px: largest vector step to a neighbour of a pixel a camera is fitted on


@dataclass(frozen=True)
class Projection:
    """One fitted 3x4 camera and how well it explains its points."""
    matrix: np.ndarray | None   # (3, 4) float64, scaled so points in front have w > 0
    error: float                # median reprojection error of all points, px
    inliers: float              # share of the points within the trimmed fit's threshold
    ambiguity: float            # 2nd-smallest / smallest singular value of the last fit

    def problem(self) -> str | None:
        """Why this fit is not good enough to move the background, or None."""
        if self.matrix is None:
            return f"too few points to fit (< {MIN_POINTS} geometry pixels with known, smooth vectors)"
        if not self.ambiguity >= MIN_AMBIGUITY:
            return f"degenerate scene (planar or too little depth: ambiguity {self.ambiguity:.3g})"
        if not self.error <= MAX_ERROR:
            return f"reprojection error {self.error:.3g} px (> {MAX_ERROR:g})"
        if not self.inliers >= MIN_INLIERS:
            return f"only {100 * self.inliers:.0f} % of the points fit (< {100 * MIN_INLIERS:.0f} %)"
        return None


@dataclass(frozen=True)
class CameraFit:
    """A frame's cameras (now, previous, next) and the background homographies they give."""
    now: Projection | None
    previous: Projection | None
    next: Projection | None
    points: int                      # geometry pixels of the frame
    backward: np.ndarray | None      # (3, 3): background pixel now -> previous frame, or None
    forward: np.ndarray | None       # (3, 3): background pixel now -> next frame, or None
    why: str | None                  # why there are no homographies (None: there are)

    def describe(self) -> str:
        """One line: the fit's errors, or why the background keeps no motion."""
        fits = ", ".join(f"{name} {p.error:.3g} px ({100 * p.inliers:.0f} % inliers)"
                         for name, p in (("now", self.now), ("previous", self.previous),
                                         ("next", self.next)) if p is not None and p.matrix is not None)
        if self.why is None:
            return f"camera fitted on {self.points} geometry pixels: {fits}"
        return f"no camera motion for the background: {self.why}" + (f" ({fits})" if fits else "")


def _normaliser(points: np.ndarray) -> np.ndarray:
    """Similarity (D+1, D+1) moving the points' centroid to 0 and their mean distance to sqrt(D)."""
    d = points.shape[1]
    c = points.mean(axis=0)
    spread = np.sqrt(((points - c) ** 2).sum(axis=1)).mean()
    s = np.sqrt(d) / spread if spread > 0 else 1.0
    t = np.eye(d + 1)
    t[:d, :d] *= s
    t[:d, d] = -s * c
    return t


def _dlt(world: np.ndarray, pixels: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Direct linear transform: P (3, 4) with pixels ~ P [world, 1] in least squares on
    normalised coordinates (Hartley), and the ambiguity (2nd-smallest / smallest singular value)."""
    if len(world) < 6:
        return None, 0.0
    tw, tp = _normaliser(world), _normaliser(pixels)
    xw = np.hstack([world, np.ones((len(world), 1))]) @ tw.T
    xp = np.hstack([pixels, np.ones((len(pixels), 1))]) @ tp.T
    # A^T A of the 2N x 12 system (rows [X, 0, -u X] and [0, X, -v X]) block by block: the
    # normal equations' eigenproblem has the same null vector as A's SVD, without forming A
    u, v = xp[:, :1] / xp[:, 2:], xp[:, 1:2] / xp[:, 2:]
    xx, ux, vx = xw.T @ xw, xw.T @ (u * xw), xw.T @ (v * xw)
    ata = np.zeros((12, 12))
    ata[0:4, 0:4] = ata[4:8, 4:8] = xx
    ata[0:4, 8:12], ata[4:8, 8:12] = -ux, -vx
    ata[8:12, 0:4], ata[8:12, 4:8] = -ux.T, -vx.T
    ata[8:12, 8:12] = xw.T @ ((u * u + v * v) * xw)
    vals, vecs = np.linalg.eigh(ata)
    vals = np.sqrt(np.clip(vals, 0.0, None))
    # a floor of 1e-6 of the largest: exact planar data's 2nd null vector is rounding, not fit
    ambiguity = float(vals[1] / max(vals[0], 1e-6 * vals[-1])) if vals[-1] > 0 else 0.0
    p = np.linalg.inv(tp) @ vecs[:, 0].reshape(3, 4) @ tw
    return p, ambiguity


def _reproject(p: np.ndarray, world: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Each point's distance in px between its pixel and P's projection (inf behind P)."""
    h = world @ p[:, :3].T + p[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.hypot(h[:, 0] / h[:, 2] - pixels[:, 0], h[:, 1] / h[:, 2] - pixels[:, 1])
    return np.where((h[:, 2] > 0) & np.isfinite(err), err, np.inf)


def fit_projection(world: np.ndarray, pixels: np.ndarray) -> Projection:
    """A 3x4 camera through which ``world (N, 3)`` projects to ``pixels (N, 2)``, trimmed:
    refitted on the points within TRIM_SIGMAS robust sigmas of the last fit (at least
    TRIM_FLOOR px), so that moving objects and mixed edge pixels do not pull it."""
    world = np.asarray(world, np.float64)
    pixels = np.asarray(pixels, np.float64)
    keep = np.ones(len(world), bool)
    p = None
    ambiguity = 0.0
    for _ in range(TRIM_ROUNDS + 1):
        p, ambiguity = _dlt(world[keep], pixels[keep])
        if p is None:
            return Projection(None, float("inf"), 0.0, ambiguity)
        # the sign that puts most points in front (w > 0): P is fitted up to scale
        w = world[keep] @ p[2, :3] + p[2, 3]
        if np.median(w) < 0:
            p = -p
        err = _reproject(p, world, pixels)
        inl = err[keep]
        sigma = 1.4826 * float(np.median(inl[np.isfinite(inl)])) if np.isfinite(inl).any() else 0.0
        new = err <= max(TRIM_SIGMAS * sigma, TRIM_FLOOR)
        if new.sum() < 6 or np.array_equal(new, keep):
            break
        keep = new
    err = _reproject(p, world, pixels)
    return Projection(p, float(np.median(err)), float(np.mean(err <= max(
        TRIM_SIGMAS * 1.4826 * float(np.median(err)), TRIM_FLOOR))), ambiguity)


def _grid(shape: tuple[int, int], origin: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (x, y) float64 of an (H, W) array whose first pixel is ``origin``."""
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]].astype(np.float64)
    return xs + origin[0], ys + origin[1]


def geometry(position: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels with a surface (a finite Position, not 0 in every channel)."""
    pos = np.asarray(position)[:3]
    with np.errstate(invalid="ignore"):
        return np.isfinite(pos).all(axis=0) & (pos != 0).any(axis=0)


def background(position: np.ndarray) -> np.ndarray:
    """(H, W) bool: the world background (Position exactly 0 in every channel; not NaN/Inf)."""
    return (np.asarray(position)[:3] == 0).all(axis=0)


def _sample(mask: np.ndarray) -> np.ndarray:
    """Flat indices of ``mask``'s pixels, every k-th so that at most MAX_POINTS (deterministic)."""
    idx = np.flatnonzero(mask)
    step = max(1, -(-len(idx) // MAX_POINTS))
    return idx[::step]


def _smooth(vectors: np.ndarray, valid, geo: np.ndarray) -> np.ndarray:
    """(H, W) bool: valid geometry pixels whose vector is within SMOOTH px of each valid
    4-neighbour's. Elsewhere a pixel's vector (a mean over its samples) mixes two surfaces
    while its Position is its centre's alone: at thin geometry most pixels are such edges."""
    v = np.asarray(vectors, np.float64)
    good = geo & (np.ones(geo.shape, bool) if valid is None else np.asarray(valid).astype(bool))
    out = good.copy()
    for axis in (1, 2):
        for step in (1, -1):
            other = np.roll(v, step, axis=axis)
            ok = np.roll(good, step, axis=axis - 1)
            edge = np.zeros(geo.shape, bool)   # np.roll wraps: the wrapped row/column is no neighbour
            if axis == 1:
                edge[0 if step == 1 else -1, :] = True
            else:
                edge[:, 0 if step == 1 else -1] = True
            near = np.abs(v - other).max(axis=0) <= SMOOTH
            out &= near | ~ok | edge
    return out


def _homography(previous: Projection, now: Projection) -> np.ndarray | None:
    """M_other M_now^-1 (3, 3), or None where M_now is singular."""
    m = now.matrix[:, :3]
    if not np.isfinite(m).all() or np.linalg.cond(m) > 1e12:
        return None
    return previous.matrix[:, :3] @ np.linalg.inv(m)


def fit_camera(position: np.ndarray, backward: np.ndarray | None, backward_valid,
               forward: np.ndarray | None, forward_valid, origin=(0, 0)) -> CameraFit:
    """The cameras of a frame from its Position layer ``(>=3, H, W)`` and its internal vectors
    (quieten.motion; a direction may be None), with the background homographies where every
    fit is good (CameraFit.why says which is not). ``origin``: the first pixel's coordinates."""
    pos = np.asarray(position, np.float64)[:3]
    geo = geometry(pos)
    npts = int(geo.sum())
    if npts < MIN_POINTS:
        return CameraFit(None, None, None, npts, None, None,
                         f"{npts} geometry pixel(s) (< {MIN_POINTS})")
    xs, ys = _grid(geo.shape, origin)
    idx = _sample(geo)
    now = _fit_own(pos, xs, ys, idx)
    fits, homs = {"now": now}, {}
    for name, vec, ok in (("previous", backward, backward_valid), ("next", forward, forward_valid)):
        if vec is None:
            continue
        sel = idx[_smooth(vec, ok, geo).ravel()[idx]]
        if len(sel) < MIN_POINTS:
            fits[name] = Projection(None, float("inf"), 0.0, 0.0)
            continue
        v = np.asarray(vec, np.float64).reshape(2, -1)[:, sel]
        there = np.stack([xs.ravel()[sel] + v[0], ys.ravel()[sel] + v[1]], axis=1)
        fits[name] = fit_projection(pos.reshape(3, -1)[:, sel].T, there)
    why = next((f"{name} camera: {f.problem()}" for name, f in fits.items() if f.problem()), None)
    if why is None:
        for name, f in fits.items():
            if name != "now":
                homs[name] = _homography(f, now)
        if any(h is None for h in homs.values()):
            why = "the camera's 3x3 block is singular"
            homs = {}
    return CameraFit(now, fits.get("previous"), fits.get("next"), npts, homs.get("previous"),
                     homs.get("next"), why)


def background_vectors(homography: np.ndarray, shape: tuple[int, int],
                       origin=(0, 0)) -> tuple[np.ndarray, np.ndarray]:
    """Internal vectors (2, H, W) float32 of points at infinity under ``homography`` (pixel now
    -> pixel in the other frame) and their validity (H, W) bool: finite, and in front of the
    other camera."""
    xs, ys = _grid(shape, origin)
    h = np.asarray(homography, np.float64)
    q = np.einsum("ij,jhw->ihw", h, np.stack([xs, ys, np.ones_like(xs)]))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.stack([q[0] / q[2] - xs, q[1] / q[2] - ys])
    ok = (q[2] > 0) & np.isfinite(v).all(axis=0)
    return np.where(ok[None], v, 0.0).astype(np.float32), ok


def fit_now(position: np.ndarray, origin=(0, 0)) -> Projection | None:
    """The frame's own camera P_t from its Position layer alone (every geometry pixel projects
    to its own pixel centre), or None with fewer than MIN_POINTS geometry pixels."""
    pos = np.asarray(position, np.float64)[:3]
    geo = geometry(pos)
    if geo.sum() < MIN_POINTS:
        return None
    xs, ys = _grid(geo.shape, origin)
    return _fit_own(pos, xs, ys, _sample(geo))


def _fit_own(pos: np.ndarray, xs: np.ndarray, ys: np.ndarray, idx: np.ndarray) -> Projection:
    """P_t fitted to the pixels ``idx``: each one's Position projects to its own pixel centre."""
    return fit_projection(pos.reshape(3, -1)[:, idx].T,
                          np.stack([xs.ravel()[idx], ys.ravel()[idx]], axis=1))


def _project(m: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Homogeneous coordinates (3 planes) of ``m (3, 4)`` times [pos, 1] per pixel: element-wise
    products and sums in a fixed order, so that a band's rows give the whole frame's bits."""
    return tuple(m[i, 0] * pos[0] + m[i, 1] * pos[1] + m[i, 2] * pos[2] + m[i, 3]
                 for i in range(3))


def estimated_vectors(position: np.ndarray, now: Projection, other: Projection | None,
                      origin=(0, 0)) -> tuple[np.ndarray, np.ndarray]:
    """Internal vectors (2, H, W) float32 to the frame of camera ``other`` as if every surface
    stood still (x' = P_other X) and the background (Position 0) were at infinity
    (M_other M_now^-1), and their validity (H, W) bool: False (vector 0) where ``other`` is
    None, where a point falls behind it, where M_now is singular (the background) and on
    non-finite positions. Per pixel: any rows of a frame give the same bits."""
    pos = np.asarray(position, np.float64)[:3]
    shape = pos.shape[1:]
    if other is None or now is None:
        return np.zeros((2,) + shape, np.float32), np.zeros(shape, bool)
    geo, sky = geometry(pos), background(pos)
    xs, ys = _grid(shape, origin)
    hom = _homography(other, now)
    if hom is None:
        sky = np.zeros(shape, bool)
    else:   # a point at infinity: the direction (M_now^-1 p), no translation
        sky_point = np.stack([xs, ys, np.ones_like(xs)])
        q_sky = tuple(hom[i, 0] * sky_point[0] + hom[i, 1] * sky_point[1] + hom[i, 2]
                      for i in range(3))
    q = _project(other.matrix, np.where(geo[None], pos, 0.0))
    if hom is not None:
        q = tuple(np.where(sky, a, b) for a, b in zip(q_sky, q))
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.stack([q[0] / q[2] - xs, q[1] / q[2] - ys])
    good = (geo | sky) & (q[2] > 0) & np.isfinite(v).all(axis=0)
    return np.where(good[None], v, 0.0).astype(np.float32), good

