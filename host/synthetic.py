"""Synthetic shots where everything is known exactly: clean image, noise, motion, Pref, ids.

The scene is a flat 2.5-D world seen by an orthographic camera that is static or pans: a textured,
spot-lit ground plane (id 0) and four rigid objects drawn back to front: a static crate (1), a
rotating ball (2), a slab (3) that crosses in front of the ball in mid-shot (occlusion and
disocclusion), and a small HDR lamp (4). Every pixel is point-sampled at its centre, so the motion
of each pixel is the analytic motion of the object point it sees, with no edge mixing. Shading is
attached to the object (baked), so with a steady light a point keeps its colour exactly as it moves:
warping frame t+1 by F_t reproduces frame t wherever the point stays visible.

Noise imitates a path tracer's per-pixel mean of ``spp`` samples: heavy-tailed (log-normal)
per-sample spread plus rare high-energy paths (fireflies); unbiased, variance exactly ∝ 1/spp.

Use::

    shot = make_shot(64, 48, 8, camera='pan', spp=16, light='switch', seed=1)
    shot.write('out', layout='cycles')   # noisy sequence + reference/ + truth/
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import OpenEXR

from quieten import motion as qmotion

__all__ = ["make_shot", "Shot", "Scene", "render_noise", "OBJECT_NAMES", "write_pan_shot"]

OBJECT_NAMES = ("ground", "crate", "ball", "slab", "lamp")
_AMBIENT = 0.08
# Per-sample relative spread of each object's shading (glossy slab noisiest, emitter least).
_SIGMA = np.array([1.2, 1.0, 0.9, 1.6, 0.3])
_COLOUR = np.array([[0.9, 0.8, 0.65],    # ground
                    [0.75, 0.5, 0.3],    # crate
                    [0.85, 0.3, 0.2],    # ball
                    [0.25, 0.45, 0.9],   # slab
                    [1.0, 0.8, 0.55]])   # lamp (emission colour)


def _rot(theta, ux, uy):
    c, s = np.cos(theta), np.sin(theta)
    return c * ux - s * uy, s * ux + c * uy


@dataclass
class Scene:
    """The continuous scene; ``evaluate`` answers "what is seen at screen point (x, y) at time t"."""
    width: int
    height: int
    frames: int
    camera: str = "static"
    light: str = "steady"
    light_frame: int | None = None
    light_after: float = 0.25
    speed: float = 1.0
    detail: float = 1.0

    def __post_init__(self):
        if self.camera not in ("static", "pan"):
            raise ValueError(f"camera must be 'static' or 'pan', not {self.camera!r}")
        if self.light not in ("steady", "switch", "ramp"):
            raise ValueError(f"light must be 'steady', 'switch' or 'ramp', not {self.light!r}")
        W, H = self.width, self.height
        self.s = s = W / 64.0                       # lengths and speeds scale with the image
        self.tm = (self.frames - 1) / 2.0           # the slab crosses the ball at mid-shot
        if self.light_frame is None:
            self.light_frame = self.frames // 2
        v = self.speed
        # name, shape, size (half extents or radius), centre(t), angle(t)
        self.objects = [
            ("crate", "rect", (0.13 * W, 0.12 * H), lambda t: (0.2 * W, 0.76 * H), lambda t: 0.3),
            ("ball", "disc", (0.22 * H,),
             lambda t: (0.5 * W + 2.7 * s * v * (t - self.tm), 0.45 * H + 0.6 * s * v * (t - self.tm)),
             lambda t: 0.08 * v * t),
            ("slab", "rect", (0.09 * W, 0.27 * H),
             lambda t: (0.52 * W - 3.6 * s * v * (t - self.tm), 0.5 * H), lambda t: 0.05),
            ("lamp", "disc", (0.05 * H + 1.0,),
             lambda t: (0.78 * W + 0.1 * W * np.cos(0.35 * v * t), 0.2 * H + 0.06 * H * np.sin(0.35 * v * t)),
             lambda t: 0.0),
        ]

    # -- time-dependent pieces -------------------------------------------------------------
    def camera_offset(self, t):
        """World position of screen point (0, 0): a pan drifts right and slightly down."""
        if self.camera == "static":
            return 0.0, 0.0
        return 1.35 * self.s * self.speed * t, 0.45 * self.s * self.speed * t

    def light_scale(self, t):
        """Intensity of the key light (ambient and the lamp's emission do not change)."""
        if self.light == "steady":
            return 1.0
        if self.light == "switch":
            return 1.0 if t < self.light_frame else self.light_after
        return 1.0 + (self.light_after - 1.0) * t / max(self.frames - 1, 1)

    # -- geometry --------------------------------------------------------------------------
    def _hit(self, t, x, y):
        """Frontmost object id and its object-space point (ux, uy) at screen points (x, y)."""
        cx, cy = self.camera_offset(t)
        wx, wy = x + cx, y + cy
        oid = np.zeros(np.shape(x), np.int64)
        ux, uy = wx.copy(), wy.copy()                 # the ground's object space is the world
        for k, (_, shape, size, centre, angle) in enumerate(self.objects, start=1):
            ox, oy = centre(t)
            lx, ly = _rot(-angle(t), wx - ox, wy - oy)
            if shape == "disc":
                inside = lx * lx + ly * ly < size[0] ** 2
            else:
                inside = (np.abs(lx) < size[0]) & (np.abs(ly) < size[1])
            oid = np.where(inside, k, oid)
            ux = np.where(inside, lx, ux)
            uy = np.where(inside, ly, uy)
        return oid, ux, uy

    def to_screen(self, t, oid, ux, uy):
        """Screen position at time t of object point (ux, uy) of object ``oid``."""
        cx, cy = self.camera_offset(t)
        x, y = ux - cx, uy - cy                        # ground points are fixed in the world
        for k, (_, _, _, centre, angle) in enumerate(self.objects, start=1):
            ox, oy = centre(t)
            rx, ry = _rot(angle(t), ux, uy)
            m = oid == k
            x = np.where(m, ox + rx - cx, x)
            y = np.where(m, oy + ry - cy, y)
        return x, y

    def _pref(self, oid, ux, uy):
        # Pref in scene units (1 unit = 100 px at 64 px wide); each object sits at its own depth so
        # a distance threshold tells objects apart, and the ball is a dome (non-planar Pref).
        u = 1.0 / (100.0 * self.s)
        z = 0.5 * oid.astype(np.float64)
        r = self.objects[1][2][0]
        dome = np.sqrt(np.maximum(r * r - ux * ux - uy * uy, 0.0)) * u
        z = np.where(oid == 2, z + dome, z)
        return np.stack([ux * u, uy * u, z])

    def _albedo(self, oid, ux, uy):
        """Scalar albedo of object points (times the object's colour: what a renderer's
        Denoising Albedo holds); 0 on the emitter."""
        s = self.s
        tau = 2 * np.pi
        alb = np.empty(oid.shape)
        g = oid == 0
        # ground: broad tiles, plus a fine grating (period ~3.1 px: detail a denoiser must keep)
        alb[g] = (0.35 + 0.2 * np.sin(tau * ux[g] / (11.3 * s)) * np.sin(tau * uy[g] / (7.7 * s))
                  + 0.12 * self.detail * np.sin(tau * (ux[g] + 0.6 * uy[g]) / 3.1))
        m = oid == 1  # crate: wood rings, fine grain
        alb[m] = (0.4 + 0.2 * np.sin(tau * np.hypot(ux[m] + 9 * s, uy[m] - 4 * s) / (5.0 * s))
                  + 0.06 * self.detail * np.sin(tau * uy[m] / 2.6))
        m = oid == 2  # ball: soft checker plus fine speckle
        alb[m] = (0.55 + 0.25 * np.tanh(3 * np.sin(tau * ux[m] / (6 * s)) * np.sin(tau * uy[m] / (6 * s)))
                  + 0.08 * self.detail * np.sin(tau * ux[m] / 2.7) * np.cos(tau * uy[m] / 3.3))
        m = oid == 3  # slab: stripes
        alb[m] = 0.2 + 0.5 * (0.5 + 0.5 * np.sin(tau * ux[m] / 4.5))
        alb[oid == 4] = 0.0
        return alb

    def surface(self, t, oid, ux, uy):
        """(albedo (3, ...), normal (3, ...)) of object points, as Cycles' Denoising Albedo and
        Denoising Normal: the ball's normal is its dome's (turning with it), the others face
        the camera (0, 0, 1); the emitter's albedo is its colour."""
        col = _COLOUR[oid]
        alb = self._albedo(oid, ux, uy)[..., None] * col
        alb = np.where((oid == 4)[..., None], col, alb)
        n = np.zeros(oid.shape + (3,))
        n[..., 2] = 1.0
        m = oid == 2
        r = self.objects[1][2][0]
        nx, ny = _rot(self.objects[1][4](t), ux[m] / r, uy[m] / r)
        n[m, 0], n[m, 1] = nx, ny
        n[m, 2] = np.sqrt(np.maximum(1 - (ux[m] ** 2 + uy[m] ** 2) / (r * r), 0.0))
        return np.moveaxis(alb, -1, 0), np.moveaxis(n, -1, 0)

    def _shade(self, t, oid, ux, uy):
        """Clean radiance (3, ...) of object points: albedo x (ambient + light x direct) + emission."""
        alb = self._albedo(oid, ux, uy)
        direct = np.empty(oid.shape)
        emit = np.zeros(oid.shape)
        g = oid == 0
        sx, sy, sr = 0.7 * self.width, 0.3 * self.height, 0.35 * self.width
        direct[g] = 3.0 * np.exp(-((ux[g] - sx) ** 2 + (uy[g] - sy) ** 2) / (2 * sr * sr))
        m = oid == 1
        direct[m] = 1.0
        m = oid == 2  # ball: a baked lambert term and a highlight
        r = self.objects[1][2][0]
        nz = np.sqrt(np.maximum(1 - (ux[m] ** 2 + uy[m] ** 2) / (r * r), 0.0))
        lam = np.maximum(0.0, (-0.5 * ux[m] / r - 0.4 * uy[m] / r + 0.77 * nz))
        hl = 6.0 * np.exp(-((ux[m] + 0.35 * r) ** 2 + (uy[m] + 0.3 * r) ** 2) / (2 * (0.15 * r) ** 2))
        direct[m] = 2.5 * lam + hl
        m = oid == 3  # slab
        direct[m] = 1.5
        m = oid == 4  # lamp: HDR emitter, up to 24
        rl = self.objects[3][2][0]
        direct[m] = 0.0
        emit[m] = 24.0 * (1 - 0.5 * (ux[m] ** 2 + uy[m] ** 2) / (rl * rl))
        col = _COLOUR[oid]                                  # (..., 3)
        rad = alb[..., None] * col * (_AMBIENT + self.light_scale(t) * direct[..., None]) \
            + emit[..., None] * col
        return np.moveaxis(rad, -1, 0)

    def evaluate(self, t, x, y):
        """What is seen at screen points (x, y) (any shape, float) at time t:
        dict with ``id`` (int64), ``pref`` (3, ...), ``clean`` (3, ...) float64."""
        x = np.asarray(x, np.float64)
        y = np.asarray(y, np.float64)
        oid, ux, uy = self._hit(t, x, y)
        albedo, normal = self.surface(t, oid, ux, uy)
        cx, cy = self.camera_offset(t)
        pref = self._pref(oid, ux, uy)
        u = 1.0 / (100.0 * self.s)
        position = np.stack([(x + cx) * u, (y + cy) * u, pref[2]])  # world, scene units
        return {"id": oid, "pref": pref, "clean": self._shade(t, oid, ux, uy),
                "u": (ux, uy), "albedo": albedo, "normal": normal, "position": position}

    def inside(self, x, y):
        """Within the image area: pixel (i, j) covers [j - 0.5, j + 0.5) x [i - 0.5, i + 0.5)."""
        return (x >= -0.5) & (x < self.width - 0.5) & (y >= -0.5) & (y < self.height - 0.5)


def render_noise(clean, spp, rng, sigma=1.0, *, firefly_fraction=0.04, firefly_prob=0.001,
                 correlation=0.5):
    """A path tracer's per-pixel mean of ``spp`` samples, ``clean`` being its expectation.

    clean (C, H, W); sigma: per-sample relative spread, scalar or (H, W). Each sample carries
    (1 - f) of the energy through a log-normal path (mean 1, variance sigma^2) and, with probability
    ``firefly_prob``, a rare path worth f / firefly_prob (a firefly), shared by all channels.
    The mean of spp log-normals is drawn as one log-normal with the same mean and variance
    (Fenton-Wilkinson), so the cost does not grow with spp; the result is unbiased and its variance
    is exactly clean^2 ((1-f)^2 sigma^2 + f^2 (1-q)/q) / spp.
    """
    clean = np.asarray(clean, np.float64)
    C, H, W = clean.shape
    spp = int(spp)
    if spp < 1:
        raise ValueError("spp must be >= 1")
    sigma = np.broadcast_to(np.asarray(sigma, np.float64), (H, W))
    s2 = np.log1p(sigma ** 2 / spp)                     # log-space variance of the sample mean
    zs = rng.standard_normal((H, W))
    z = correlation * zs + np.sqrt(1 - correlation ** 2) * rng.standard_normal((C, H, W))
    body = np.exp(np.sqrt(s2) * z - 0.5 * s2)
    f, q = firefly_fraction, firefly_prob
    hits = rng.binomial(spp, q, size=(H, W)) if q > 0 else np.zeros((H, W))
    return clean * ((1 - f) * body + (f / q if q > 0 else 0.0) * hits / spp)


def noise_variance_factor(sigma, firefly_fraction=0.04, firefly_prob=0.001):
    """Relative variance per sample: Var(noisy) = clean^2 * factor / spp (see render_noise)."""
    f, q = firefly_fraction, firefly_prob
    return (1 - f) ** 2 * np.asarray(sigma, np.float64) ** 2 + f * f * (1 - q) / q


@dataclass
class Shot:
    """All frames of a synthetic shot; arrays are stacked over frames (N, ...), float32 / uint8."""
    scene: Scene
    spp: int
    seed: int
    clean: np.ndarray            # (N, 3, H, W) float32
    noisy: np.ndarray            # (N, 3, H, W) float32
    forward: np.ndarray          # (N, 2, H, W) float32, internal convention
    backward: np.ndarray         # (N, 2, H, W) float32
    forward_valid: np.ndarray    # (N, H, W) uint8: the point is visible in frame t+1 (0 at the last frame)
    backward_valid: np.ndarray   # (N, H, W) uint8: the point was visible in frame t-1 (0 at the first)
    pref: np.ndarray             # (N, 3, H, W) float32
    object_id: np.ndarray        # (N, H, W) uint32
    light_scale: np.ndarray      # (N,) key light intensity per frame
    first_frame: int = 1
    written: dict = field(default_factory=dict)
    albedo: np.ndarray | None = None     # (N, 3, H, W) float32, Denoising Albedo
    normal: np.ndarray | None = None     # (N, 3, H, W) float32, Denoising Normal / Normal
    position: np.ndarray | None = None   # (N, 3, H, W) float32, world position

    @property
    def frames(self):
        return self.clean.shape[0]

    @property
    def shape(self):
        return self.clean.shape[2:]

    def write(self, directory, pattern="shot.####.exr", layout="simple", *, id_type="float",
              half=False, reference=True, truth=True, guides=False, light_aovs=False):
        """Write the noisy sequence like a renderer would, plus ``reference/`` (clean) and
        ``truth/`` (exact motion and validity, the layout of ../shared/data/cycles/*/truth).

        layout 'simple': one part; ``R,G,B,A``, ``Pref.R/G/B``, ``motion.X/Y`` (forward
        convention), ``id`` (float32, or uint32 with id_type='uint').
        layout 'cycles': Blender-like multi-part: ``ViewLayer.Combined`` (RGBA),
        ``ViewLayer.Vector`` (XYZW, Blender's convention), ``ViewLayer.Pref`` (RGBA),
        ``ViewLayer.Object Index`` (X, float32), with Blender's header attributes; with
        ``guides=True`` also every other layer a Cycles render of the shared shots carries
        that the scene defines: ``ViewLayer.Denoising Albedo`` (RGB), ``ViewLayer.Denoising
        Normal`` (XYZ), ``ViewLayer.Normal`` (XYZ) and ``ViewLayer.Position`` (XYZ), one part
        each (half when ``half``, as in ../shared/data/cycles). With ``light_aovs=True``
        (layout 'cycles') also the four light passes of the shared Cycles shots, RGB, one part
        each: ``ViewLayer.Diffuse Direct``, ``Diffuse Indirect``, ``Glossy Direct``, ``Glossy
        Indirect`` (LIGHT_AOVS), each a share of the noisy image plus noise of its own that
        cancels in the sum (:func:`light_aov_values`), and ``ViewLayer.Combined`` is then their
        float32 sum in that order (equal to the noisy image to rounding): the AOVs add up to
        the beauty as a renderer's do (exactly, to float32 rounding, when not ``half``).
        Returns a dict of frame pattern paths: ``noisy``, and ``reference`` / ``truth`` if written.
        """
        if layout not in ("simple", "cycles"):
            raise ValueError(f"layout must be 'simple' or 'cycles', not {layout!r}")
        d = Path(directory)
        out = {"noisy": d / pattern}
        if reference:
            out["reference"] = d / "reference" / pattern
        if truth:
            out["truth"] = d / "truth" / pattern
        for p in out.values():
            p.parent.mkdir(parents=True, exist_ok=True)
        colour = np.float16 if half else np.float32
        for i in range(self.frames):
            n = self.first_frame + i
            path = _frame_path(out["noisy"], n)
            if layout == "simple":
                _write_exr(path, [("", self._simple_channels(i, colour, id_type))], self._attrs(n))
            else:
                _write_exr(path, self._cycles_parts(i, colour, guides, light_aovs),
                           self._attrs(n, blender=True))
            if reference:
                _write_exr(_frame_path(out["reference"], n), [("", self._reference_channels(i))],
                           self._attrs(n))
            if truth:
                _write_exr(_frame_path(out["truth"], n), [("", self._truth_channels(i))],
                           self._attrs(n))
        self.written = out
        return out

    def _simple_channels(self, i, colour, id_type) -> dict:
        """Layout 'simple': one part, beauty RGBA, Pref, forward motion and the object id."""
        rgb, pref = self.noisy[i].astype(colour), self.pref[i].astype(colour)
        return {"R": rgb[0], "G": rgb[1], "B": rgb[2], "A": np.ones(self.shape, colour),
                "Pref.R": pref[0], "Pref.G": pref[1], "Pref.B": pref[2],
                "motion.X": self.forward[i, 0], "motion.Y": self.forward[i, 1],
                "id": (self.object_id[i] if id_type == "uint"
                       else self.object_id[i].astype(np.float32))}

    def _cycles_parts(self, i, colour, guides, light_aovs) -> list:
        """Layout 'cycles': Blender's parts (see :meth:`write`), the guides and light AOVs
        when asked; with light AOVs the beauty is their sum."""
        rgb, aovs = self.noisy[i].astype(colour), None
        if light_aovs:
            aovs = [a.astype(colour) for a in light_aov_values(self.noisy[i], self.seed, i)]
            tot = np.zeros_like(aovs[0], np.float32)
            for a in aovs:  # summed in LIGHT_AOVS order, in float32, as the docstring says
                tot = tot + a.astype(np.float32)
            rgb = tot.astype(colour)
        pref, one = self.pref[i].astype(colour), np.ones(self.shape, colour)
        vec = qmotion.from_internal("cycles", self.forward[i], self.backward[i])
        L = "ViewLayer."
        parts = [
            (L + "Combined", {L + "Combined." + c: rgb[k] for k, c in enumerate("RGB")}
             | {L + "Combined.A": one}),
            (L + "Vector", {L + "Vector." + c: vec[k] for k, c in enumerate("XYZW")}),
            (L + "Pref", {L + "Pref." + c: pref[k] for k, c in enumerate("RGB")}
             | {L + "Pref.A": one}),
            (L + "Object Index", {L + "Object Index.X": self.object_id[i].astype(np.float32)}),
        ]
        if guides:
            for layer, arr, comps in (("Denoising Albedo", self.albedo, "RGB"),
                                      ("Denoising Normal", self.normal, "XYZ"),
                                      ("Normal", self.normal, "XYZ"),
                                      ("Position", self.position, "XYZ")):
                a = arr[i].astype(colour)
                parts.append((L + layer, {f"{L}{layer}.{c}": a[k] for k, c in enumerate(comps)}))
        for layer, a in zip(LIGHT_AOVS, aovs or []):
            parts.append((L + layer, {f"{L}{layer}.{c}": a[k] for k, c in enumerate("RGB")}))
        return parts

    def _reference_channels(self, i) -> dict:
        c = self.clean[i]
        return {"R": c[0], "G": c[1], "B": c[2], "A": np.ones(self.shape, np.float32)}

    def _truth_channels(self, i) -> dict:
        """Exact motion, its validity and Pref, the layout of the Cycles truth files."""
        # -1 = unknown at the ends of the shot, as in the Cycles truth files
        fv = self.forward_valid[i].astype(np.float16)
        bv = self.backward_valid[i].astype(np.float16)
        if i == self.frames - 1:
            fv[:] = -1
        if i == 0:
            bv[:] = -1
        return {"forward.X": self.forward[i, 0], "forward.Y": self.forward[i, 1],
                "backward.X": self.backward[i, 0], "backward.Y": self.backward[i, 1],
                "forward.valid": fv, "backward.valid": bv,
                "Pref.R": self.pref[i, 0], "Pref.G": self.pref[i, 1], "Pref.B": self.pref[i, 2],
                "IndexOB": self.object_id[i].astype(np.float32)}

    def _attrs(self, n, blender=False):
        a = {"quieten.synthetic": (f"camera={self.scene.camera} light={self.scene.light} "
                                   f"spp={self.spp} seed={self.seed}")}
        if blender:
            a |= {"BlenderMultiChannel": "Blender V2.55.1 and newer", "Software": "quieten.synthetic",
                  "Frame": f"{n:02d}", "cycles.ViewLayer.samples": str(self.spp)}
        return a


LIGHT_AOVS = ("Diffuse Direct", "Diffuse Indirect", "Glossy Direct", "Glossy Indirect")
_AOV_SHARES = (0.45, 0.25, 0.2, 0.1)


def light_aov_values(noisy: np.ndarray, seed: int, frame: int) -> list[np.ndarray]:
    """Four (3, H, W) float32 light passes of one frame whose sum is ``noisy`` (to rounding):
    share_k * noisy + e_k, where e_k = 0.3 |noisy| (z_k - mean_j z_j), z standard normal
    (deterministic in seed and frame): each pass is noisier than the beauty, with noise that
    cancels in the sum, so that a denoiser using an AOV's own statistics would not add up."""
    x = np.asarray(noisy, np.float64)
    rng = np.random.default_rng([int(seed), int(frame), 16])
    z = rng.standard_normal((len(_AOV_SHARES),) + x.shape)
    e = 0.3 * np.abs(x)[None] * (z - z.mean(axis=0, keepdims=True))
    return [(f * x + e[k]).astype(np.float32) for k, f in enumerate(_AOV_SHARES)]


def _frame_path(pattern: Path, n: int) -> Path:
    """Replace the (single) run of '#' in the file name by the zero-padded frame number."""
    name = pattern.name
    m = re.search(r"#+", name)
    if not m:
        raise ValueError(f"pattern {pattern} has no '#' frame field")
    return pattern.with_name(name[:m.start()] + f"{n:0{len(m.group())}d}" + name[m.end():])


def _write_exr(path: Path, parts, attrs):
    # Private minimal writer (quieten.exr is being written separately): ZIP scanline, one or more parts.
    objs = []
    for name, channels in parts:
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage} | attrs
        objs.append(OpenEXR.Part(header, {k: np.ascontiguousarray(v) for k, v in channels.items()},
                                 name))
    if len(objs) == 1 and not parts[0][0]:
        f = OpenEXR.File(objs[0].header, {k: np.ascontiguousarray(v) for k, v in parts[0][1].items()})
    else:
        f = OpenEXR.File(objs)
    tmp = path.with_name(path.name + ".tmp")
    f.write(str(tmp))
    tmp.replace(path)


def make_shot(width=64, height=48, frames=8, *, camera="static", spp=16, light="steady",
              light_frame=None, light_after=0.25, speed=1.0, detail=1.0, seed=0, first_frame=1,
              firefly_fraction=0.04, firefly_prob=0.001) -> Shot:
    """Make a synthetic shot; deterministic given the arguments (``seed`` drives only the noise).

    camera: 'static' or 'pan' (the camera drifts ~1.4 px/frame right, 0.45 down, at 64 px wide);
    light: 'steady', 'switch' (key light drops to ``light_after`` at ``light_frame``, default
    frames // 2) or 'ramp' (linear from 1 to ``light_after`` over the shot). speed scales all motion;
    detail scales the fine (2.6-3.3 px period) texture: 0 gives a smooth shot that bilinear reads
    resample almost exactly.
    """
    if width < 1 or height < 1 or frames < 1:
        raise ValueError("width, height and frames must be >= 1")
    sc = Scene(width, height, frames, camera=camera, light=light, light_frame=light_frame,
               light_after=light_after, speed=speed, detail=detail)
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    N, H, W = frames, height, width
    clean = np.empty((N, 3, H, W), np.float32)
    noisy = np.empty_like(clean)
    fwd = np.empty((N, 2, H, W), np.float32)
    bwd = np.empty_like(fwd)
    fval = np.zeros((N, H, W), np.uint8)
    bval = np.zeros_like(fval)
    pref = np.empty((N, 3, H, W), np.float32)
    oids = np.empty((N, H, W), np.uint32)
    albedo = np.empty((N, 3, H, W), np.float32)
    normal = np.empty_like(albedo)
    position = np.empty_like(albedo)
    for t in range(N):
        e = sc.evaluate(t, xs, ys)
        oid, (ux, uy) = e["id"], e["u"]
        clean[t] = e["clean"]
        pref[t] = e["pref"]
        oids[t] = oid
        albedo[t], normal[t], position[t] = e["albedo"], e["normal"], e["position"]
        # vector = (where the point is at t+dt) - (where it is now), both through the same
        # transform, so an object that does not move gets exactly 0, as from a renderer
        px, py = sc.to_screen(t, oid, ux, uy)
        for dt, vec, val in ((1, fwd, fval), (-1, bwd, bval)):
            qx, qy = sc.to_screen(t + dt, oid, ux, uy)
            vec[t, 0] = qx - px
            vec[t, 1] = qy - py
            qx, qy = xs + (qx - px), ys + (qy - py)
            if 0 <= t + dt < N:
                # visible in the other frame: still on screen and still the frontmost surface there
                other = sc._hit(t + dt, qx, qy)[0]
                val[t] = sc.inside(qx, qy) & (other == oid)
        noisy[t] = render_noise(e["clean"], spp, rng, _SIGMA[oid],
                                firefly_fraction=firefly_fraction, firefly_prob=firefly_prob)
    light = np.array([sc.light_scale(t) for t in range(N)])
    return Shot(sc, spp, seed, clean, noisy, fwd, bwd, fval, bval, pref, oids, light, first_frame,
                albedo=albedo, normal=normal, position=position)


# ----------------------------------------------------------------------------- a large pan, cheap
def write_pan_shot(folder, width: int, height: int, frames: int, seed: int = 1) -> Path:
    """Frames s.0001.exr...: a smooth textured image panning 1 px/frame right, with noise, in
    Cycles' layout (RGBA half beauty, Vector XYZW and Pref RGB float32), for shots too large for
    :func:`make_shot`'s scene (the memory bounds' 4K shot). Returns the frame pattern."""
    folder = Path(folder)
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    fwd = np.zeros((2, height, width), np.float32)
    fwd[0] = 1.0  # every pixel lands 1 px to the right in the next frame
    vec = qmotion.from_internal("cycles", fwd, -fwd)
    L = "ViewLayer."
    for t in range(frames):
        u = xs - t
        clean = np.stack([0.5 + 0.4 * np.sin(u / 37.0), 0.5 + 0.4 * np.cos(ys / 23.0),
                          0.5 + 0.2 * np.sin((u + ys) / 51.0)])
        noisy = (clean * rng.gamma(4.0, 0.25, clean.shape)).astype(np.float16)
        pref = np.stack([u / width, ys / height, np.zeros_like(u)]).astype(np.float32)
        one = np.ones((height, width), np.float16)
        parts = [(L + "Combined", {L + "Combined." + c: noisy[k] for k, c in enumerate("RGB")}
                  | {L + "Combined.A": one}),
                 (L + "Vector", {L + "Vector." + c: vec[k] for k, c in enumerate("XYZW")}),
                 (L + "Pref", {L + "Pref." + c: pref[k] for k, c in enumerate("RGB")})]
        _write_exr(folder / f"s.{t + 1:04d}.exr", parts,
                   {"BlenderMultiChannel": "Blender V2.55.1 and newer"})
    return folder / "s.####.exr"
