"""Every knob of a denoise run, its default, unit and valid range: the one source of truth.

The CLI, a shot's config file and the presets all fill a :class:`Settings`; ``validate()``
turns every out-of-range value into a :class:`BadInputError` naming the option.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from quieten.errors import BadInputError

MOTION_CONVENTIONS = ("forward", "cycles")
ID_MODES = ("auto", "distance", "exact")
BLUR_MODES = ("aggressive", "gentle")
READ_MODES = ("nearest", "bilinear")
ZERO_MOTION = ("auto", "trust", "invalid")
ACCEPT_MODES = ("on", "off")
MU_MODES = ("mean", "blend")
STATS_MODES = ("normal", "reference")
FINISHES = ("none", "oidn")
OIDN_QUALITIES = ("fast", "balanced", "high", "default")

MAX_RADIUS = 16   # 33 frames in flight: beyond that memory, not quality, dominates
MAX_WINDOW = 31


@dataclass
class PassSettings:
    """Per-pass overrides (a shot config may denoise passes differently, or skip one)."""
    name: str
    radius: int | None = None
    window: int | None = None
    alpha: float | None = None
    beta: float | None = None
    skip: bool = False


@dataclass
class Settings:
    input: str = ""
    output: str = ""
    frames: str | None = None              # frame-range spec of the frames written
    passes: list[str] = field(default_factory=lambda: [""])   # "" = default layer RGB(A)
    pass_overrides: dict[str, PassSettings] = field(default_factory=dict)
    ident: str | None = None               # identifier layer (Pref, P, object id)
    id_mode: str = "auto"                  # auto: integer-valued single channel -> exact
    id_threshold: float = 0.05             # scene units, for distance mode
    motion: str | None = None              # forward-vector layer; None = static shot
    motion_convention: str = "forward"
    zero_motion: str = "auto"              # exactly-zero vectors: trust, invalid, auto (cycles: invalid)
    radius: int = 2                        # frames each side: window of 2r+1 frames
    window: int = 7                        # K: spatial window K x K pixels (odd)
    alpha: float = 0.005                   # blur, 0..1
    beta: float = 5.0                      # contribution, >= 0
    blur_mode: str = "aggressive"
    texture: float = 3.0                   # stage 4 texture term kappa (normal mode); 0 = off
    read: str = "nearest"
    mu: str = "mean"
    stats_mode: str = "normal"
    temporal: bool = True                  # stages 1-3 (with radius 0 they are skipped)
    spatial: bool = True                   # stage 4
    guides: list[str] | None = None        # stage 4 guide layers; None = auto (albedo, normal), [] = off
    demodulate: str | None = None          # albedo layer: denoise colour / albedo, multiply back
    finish: str = "none"                   # none | oidn: OIDN on the result of stages 1-3 (and 4)
    finish_quality: str = "high"           # OIDN quality for --finish oidn
    device: str | None = None
    preset: str | None = None              # quieten.presets name; a config file and flags override it
    accept: str = "on"                     # stage 2b per-sample acceptance (normal mode)
    confidence_aov: bool = False           # write the effective sample count as a channel
    max_memory: str | None = None          # device memory cap ("2G"); frames split into bands
    vector_width: int | None = None        # lanes per work-item; None = the device's shape
    io_overlap: bool = True                # decode/encode frames on threads while the device works
    skip_existing: bool = False
    overwrite_input: bool = False

    def validate(self) -> "Settings":
        def bad(opt, msg):
            raise BadInputError(f"option {opt}: {msg}")
        if not isinstance(self.radius, int) or not 0 <= self.radius <= MAX_RADIUS:
            bad("--radius", f"{self.radius!r} is not an integer in 0..{MAX_RADIUS} (frames)")
        if not isinstance(self.window, int) or self.window < 1 or self.window % 2 == 0 \
                or self.window > MAX_WINDOW:
            bad("--window", f"{self.window!r} is not an odd integer in 1..{MAX_WINDOW} (pixels)")
        if not 0.0 <= float(self.alpha) <= 1.0:
            bad("--alpha", f"{self.alpha!r} is outside 0..1")
        if not 0.0 <= float(self.beta) < 1e6:
            bad("--beta", f"{self.beta!r} must be >= 0")
        if not 0.0 <= float(self.texture) < 1e6:
            bad("--texture", f"{self.texture!r} must be >= 0 (standard errors; 0 = off)")
        if not float(self.id_threshold) > 0.0:
            bad("--id-threshold", f"{self.id_threshold!r} must be > 0 (scene units)")
        for opt, val, allowed in (("--motion-convention", self.motion_convention, MOTION_CONVENTIONS),
                                  ("--id-mode", self.id_mode, ID_MODES),
                                  ("--blur-mode", self.blur_mode, BLUR_MODES),
                                  ("--read", self.read, READ_MODES),
                                  ("--zero-motion", self.zero_motion, ZERO_MOTION),
                                  ("--accept", self.accept, ACCEPT_MODES),
                                  ("--mu", self.mu, MU_MODES),
                                  ("--stats", self.stats_mode, STATS_MODES),
                                  ("--finish", self.finish, FINISHES),
                                  ("--finish-quality", self.finish_quality, OIDN_QUALITIES)):
            if val not in allowed:
                bad(opt, f"{val!r} is not one of {', '.join(allowed)}")
        if self.preset is not None:
            from quieten.presets import PRESET_NAMES
            if self.preset not in PRESET_NAMES:
                bad("--preset", f"{self.preset!r} is not one of {', '.join(PRESET_NAMES)}")
        if self.vector_width is not None and (isinstance(self.vector_width, bool) or
                                              self.vector_width not in (1, 2, 4, 8, 16)):
            bad("--vector-width", f"{self.vector_width!r} is not one of 1, 2, 4, 8, 16")
        if self.max_memory is not None and parse_bytes(self.max_memory) < 2 ** 20:
            bad("--max-memory", f"{self.max_memory!r} is below 1 MiB")
        if not self.passes:
            bad("--pass", "no pass to denoise")
        return self

    @property
    def zero_vectors(self) -> str:
        """How exactly-zero motion vectors are read (see quieten.motion.to_internal).

        Blender writes 0 for the world background however the camera moves, so for the cycles
        convention they are taken as unknown (those pixels fall back to the current frame)."""
        if self.zero_motion != "auto":
            return self.zero_motion
        return "invalid" if self.motion_convention == "cycles" else "trust"

    def for_pass(self, name: str) -> "Settings":
        """The settings one pass runs with: the shot's, with that pass's overrides applied."""
        over = self.pass_overrides.get(name)
        if over is None:
            return self
        changes = {k: getattr(over, k) for k in ("radius", "window", "alpha", "beta")
                   if getattr(over, k) is not None}
        return dataclasses.replace(self, **changes).validate()

    def record(self) -> str:
        """The settings as the compact JSON stored in the output's `quieten` header attribute."""
        keep = ("passes", "ident", "id_mode", "id_threshold", "motion", "motion_convention",
                "zero_motion",
                "radius", "window", "alpha", "beta", "blur_mode", "texture", "read", "mu", "stats_mode",
                "temporal", "spatial", "accept", "preset", "guides", "demodulate", "finish",
                "finish_quality")
        return json.dumps({k: getattr(self, k) for k in keep}, sort_keys=True,
                          separators=(",", ":"))


def parse_bytes(text: str) -> int:
    """'512M', '2G', '1.5GiB', '800000' -> bytes (binary units)."""
    import re
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)(i?[bB])?\s*", str(text))
    if not m:
        raise BadInputError(f"option --max-memory: {text!r} is not a size such as 512M or 2G")
    scale = {"": 1, "k": 2 ** 10, "m": 2 ** 20, "g": 2 ** 30, "t": 2 ** 40}[m.group(2).lower()]
    return int(float(m.group(1)) * scale)
