"""Every knob of a denoise run, its default, unit and valid range: the one source of truth.

The CLI, a shot's config file and the presets all fill a :class:`Settings`; ``validate()``
turns every out-of-range value into a :class:`BadInputError` naming the option.
"""
from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field

from quieten.errors import BadInputError
from quieten.frames import parse_frames
from quieten.method import MIN_COUNT

MOTION_CONVENTIONS = ("forward", "cycles")
ID_MODES = ("auto", "distance", "exact")
BLUR_MODES = ("aggressive", "gentle")
READ_MODES = ("nearest", "bilinear")
ZERO_MOTION = ("auto", "trust", "invalid", "camera")
ACCEPT_MODES = ("on", "off")
MU_MODES = ("mean", "blend")
RULES = ("normal", "goddard")
SPATIAL_FILTERS = ("auto", "nlm", "goddard")   # stage 4: stage4() below
RULES_ALIASES = {"reference": "goddard"}   # --stats reference, the old spelling
FINISHES = ("none", "oidn")
FINISH_FALLBACKS = ("oidn", "none")   # quieten.finish.mix_own, or the blend's finish alone
AOV_DISTANCES = ("beauty", "mean", "max")   # quieten.stages.nlm_filter.JOINT_CODE
AOV_ACCEPTS = ("beauty", "joint")   # stage 2b with light AOVs: quieten.stages.acceptance
LIGHT_MATCHES = ("off", "gain")   # stage 2b's level-matched samples: quieten.stages.acceptance
OIDN_QUALITIES = ("fast", "balanced", "high", "default")
# Output compression (quieten.exr.COMPRESSIONS maps each to its rule or codec).
COMPRESSIONS = ("lossless-when-needed", "keep", "none", "rle", "zips", "zip", "piz", "zstd",
                "pxr24", "b44", "b44a", "dwaa", "dwab")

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


@dataclass(frozen=True)
class Knob:
    """How one Settings field meets the user: its flag, TOML key, help, unit and valid values.

    The CLI's options, the config file's schema and error wording, ``validate()``, the settings
    record in each output's header and ``config --init``'s commented defaults are all generated
    from these declarations (quieten.cli, quieten.config): adding a knob is one field here."""
    flag: str | None            # CLI option; a bool defaulting to True is given as its --no- form
    toml: str | None            # "section.key" in a shot config, or a top-level "key"
    help: str
    group: str = "temporal"     # --help section: io, temporal, spatial, device; farm (quieten farm only)
    unit: str = ""
    metavar: str | None = None
    choices: tuple | None = None
    low: float | None = None    # inclusive bounds of a number; low_open: strictly above low
    high: float | None = None
    low_open: bool = False
    kind: str | None = None     # "str_or_int" (TOML may give either), "int" (default None); else from the default
    record: bool = False        # part of the settings record (changes the pixels)
    init: str | None = None     # config --init lists it, commented, with this short comment
    show_default: bool = True   # --help appends "(unit, default X)"


def knob(default, *args, **kw):
    """A Settings field with its :class:`Knob` (``default`` may be a list: a factory is made)."""
    meta = {"knob": Knob(*args, **kw)}
    if isinstance(default, list):
        return field(default_factory=lambda d=default: list(d), metadata=meta)
    return field(default=default, metadata=meta)


def _odd(v):
    return None if isinstance(v, int) and not isinstance(v, bool) and v % 2 == 1 \
        else f"{v!r} is not an odd integer in 1..{MAX_WINDOW} (pixels)"


@dataclass
class Settings:
    input: str = knob("", None, "input.pattern", "input frame pattern", group="io")
    output: str = knob("", "--output", "output.pattern",
                       "output frame pattern; every channel not denoised is copied bit-exact",
                       group="io", metavar="OUT", show_default=False)
    frames: str | None = knob(None, "--frames", "output.frames",
                              "frames to write (default: every frame of IN found on disk)",
                              group="io", metavar="SPEC", kind="str_or_int", show_default=False)
    passes: list[str] = knob([""], "--pass", None,
                             "layer to denoise, repeatable (default: the beauty recognised in the "
                             "first frame, else the default layer's RGB(A)); names with spaces "
                             "need quotes", group="io", metavar="NAME",
                             record=True, show_default=False)
    pass_overrides: dict[str, PassSettings] = field(default_factory=dict)  # [passes.NAME] tables
    light_aovs: list[str] = knob([], "--light-aov", "defaults.light_aovs",
                                 "light AOV co-denoised with the (first) pass, repeatable: layer "
                                 "name as --pass takes it, or a glob such as 'ViewLayer.* "
                                 "Direct'; the pass's weights are applied to it, so AOVs that add "
                                 "up to the beauty still do (docs/light_aovs.md)", group="io",
                                 metavar="NAME", record=True, show_default=False)
    aov_distance: str = knob("beauty", "--aov-distance", "defaults.aov_distance",
                             "with --light-aov, stage 4's weights (one set for every pass) from: "
                             "beauty = the beauty's distance alone, mean = the channel mean over "
                             "every pass, max = the largest pass's, each pass normalised by its "
                             "own noise (docs/light_aovs.md: on fast_object beauty is best)",
                             group="io", choices=AOV_DISTANCES,
                             record=True)
    aov_accept: str = knob("beauty", "--aov-accept", "defaults.aov_accept",
                           "with --light-aov, stage 2b's temporal acceptance (one weight per "
                           "sample for every pass) from: beauty = the beauty's tests alone, "
                           "joint = the smallest of the beauty's and each AOV's own weight "
                           "(docs/light_aovs.md)", group="io", choices=AOV_ACCEPTS, record=True)
    skip_existing: bool = knob(False, "--skip-existing", "output.skip_existing",
                               "skip frames whose complete output already exists", group="io")
    overwrite_input: bool = knob(False, "--overwrite-input", "output.overwrite_input",
                                 "allow OUT to equal IN (the input frames are replaced)", group="io")
    shot_range: str | None = knob(None, "--shot-range", "shot.range",
                                  "the shot's frames and step, e.g. 1001-1100x1: handle frames in "
                                  "it must be on disk (default: the frames found on disk; "
                                  "docs/farm.md)", group="io", metavar="SPEC", kind="str_or_int",
                                  show_default=False)
    allow_missing_handles: bool = knob(False, "--allow-missing-handles",
                                       "shot.allow_missing_handles",
                                       "denoise even when a handle frame of the shot range is not "
                                       "on disk (logged, and recorded in the output's header)",
                                       group="io")
    # quieten farm with --scheduler: Dask TLS (distributed.security.Security) and the opt-in to
    # a plain tcp:// scheduler on another machine (options of `quieten farm` only)
    tls_ca: str | None = knob(None, "--tls-ca", "farm.tls_ca",
                              "with a tls:// --scheduler: the CA certificate (PEM) the cluster's "
                              "certificates are signed by", group="farm", metavar="FILE",
                              show_default=False)
    tls_cert: str | None = knob(None, "--tls-cert", "farm.tls_cert",
                                "with a tls:// --scheduler: this client's certificate (PEM)",
                                group="farm", metavar="FILE", show_default=False)
    tls_key: str | None = knob(None, "--tls-key", "farm.tls_key",
                               "with a tls:// --scheduler: this client's private key (PEM)",
                               group="farm", metavar="FILE", show_default=False)
    trust_network: bool = knob(False, "--trust-network", "farm.trust_network",
                               "allow a plain tcp:// --scheduler on another machine (unauthenticated: "
                               "anyone who reaches it can run code on the workers)", group="farm")
    compression: str = knob("lossless-when-needed", "--compression", "output.compression",
                            "output compression: lossless-when-needed keeps each part's codec "
                            "except DWAA/DWAB, written as ZIP so that every channel and part not "
                            "denoised keeps its bits (DWA files grow: 1.3-1.6x on Cycles renders, "
                            "docs/robustness.md); keep: each part's own codec (an encoded DWAA/DWAB "
                            "part's untouched channels change by up to a few %; parts copied "
                            "from a multi-part input keep their bits); none, rle, "
                            "zips, zip, piz, zstd: every part lossless (none/rle largest); pxr24, "
                            "b44, b44a, dwaa, dwab: every part lossy, smaller, untouched channels "
                            "change", group="io", metavar="CODEC", choices=COMPRESSIONS)
    radius: int = knob(2, "--radius", "defaults.radius",
                       "frames used on each side of a frame: 2R+1 in all (0 disables the "
                       "temporal stages)", unit="frames", metavar="R", low=0, high=MAX_RADIUS,
                       record=True, init="frames each side (2R+1 in all); 0 = no temporal stages")
    ident: str | None = knob(None, "--id", "identifier.layer",
                             "identifier layer (Pref, P, object id); samples whose identifier "
                             "differs are rejected (default: Pref, P or an object id recognised "
                             "in the first frame, else none, no rejection)", metavar="NAME",
                             record=True, show_default=False)
    id_mode: str = knob("auto", "--id-mode", "identifier.mode",
                        "distance (Pref/P) or exact (integer ids); auto picks exact for a "
                        "single integer-valued channel", choices=ID_MODES, record=True)
    id_threshold: float = knob(0.05, "--id-threshold", "identifier.threshold",
                               "largest identifier distance accepted", unit="scene units",
                               metavar="D", low=0.0, low_open=True, record=True)
    motion: str | None = knob(None, "--motion", "motion.layer",
                              "forward motion-vector layer (default: a vector layer in a known "
                              "convention recognised in the first frame, e.g. Cycles' Vector; "
                              "else none, the shot is taken as static, and a vector layer left "
                              "unused is warned about)", metavar="NAME", record=True, show_default=False)
    motion_convention: str = knob("forward", "--motion-convention", "motion.convention",
                                  "forward: 2 channels, pixels, x right, y down in EXR rows; "
                                  "cycles: Blender's 4-channel Vector pass",
                                  choices=MOTION_CONVENTIONS, record=True)
    zero_motion: str = knob("auto", "--zero-motion", "motion.zero",
                            "exactly-zero vectors: trust them, or take them as unknown; camera: "
                            "unknown, except the world background's (0 in --position too), "
                            "moved by the camera fitted to the frame's Position pass "
                            "(quieten.camera; unknown where the fit is poor), and on a frame "
                            "whose layer is all zero (motion blur) every vector estimated from "
                            "the cameras of frames t-1, t, t+1 (surfaces as if static); auto = "
                            "camera for "
                            "cycles where the frame has a Position layer, else unknown for "
                            "cycles, whose world background is always 0",
                            choices=ZERO_MOTION, record=True)
    position: str = knob("auto", "--position", "motion.position",
                         "world-position layer (0 on the background) the camera is fitted to "
                         "for --zero-motion camera; auto = the first pass's view layer's "
                         "'Position' where the frame has one, none = off", metavar="LAYER",
                         record=True)
    accept: str = knob("on", "--accept", "defaults.accept",
                       "per-sample acceptance: weigh each traced sample by light change, "
                       "consistency with the noise level and Pref registration",
                       choices=ACCEPT_MODES, record=True)
    light_match: str = knob("off", "--light-match", "defaults.light_match",
                            "gain: a temporal sample is also tried with its level matched to "
                            "the frame's (per channel, over a 15x15 box) and tested again at a "
                            "1-sigma tolerance, and kept where that weighs more: more samples "
                            "where the light changes smoothly (docs/hard_shots.md); not with "
                            "--light-aov", choices=LIGHT_MATCHES, record=True)
    seen_through: str = knob("auto", "--seen-through", "defaults.seen_through",
                             "layer marking pixels seen through glass: there each temporal "
                             "sample's acceptance is scaled by 1 - the layer's largest colour "
                             "channel (clamped to 0..1), so they keep the frame's own estimate; "
                             "auto = the first pass's view layer's 'Transmission Color' where "
                             "the frame has one, none = off", group="temporal", metavar="LAYER",
                             record=True)
    confidence_aov: bool = knob(False, "--confidence-aov", "defaults.confidence_aov",
                                "also write each pass's effective number of temporal samples as "
                                "a channel <pass>.quieten_confidence")
    read: str = knob("nearest", "--read", "defaults.read", "how traced samples are read",
                     choices=READ_MODES, record=True)
    hidden_frames: int = knob(0, "--hidden-frames", "defaults.hidden_frames",
                              "frames in a row a traced chain may cross where its point is "
                              "hidden (its identifier rejected there) or its vector invalid, "
                              "going on with the vector last read where it was seen; only the "
                              "identifier test accepts a sample (0 = a chain stops at the first "
                              "miss)", group="temporal", unit="frames", metavar="N", low=0,
                              high=MAX_RADIUS, record=True)
    time_sigma: float = knob(2.0, "--time-sigma", "defaults.time_sigma",
                             "stage 3's falloff in time: each temporal sample's blend weight "
                             "times exp(-(dt / SIGMA)^2 / 2), dt its distance from the centre "
                             "in the window (1: the next frame used), so far frames count less "
                             "where a slow light change or drift passes the acceptance, and "
                             "more frames cost less where they do not belong "
                             "(docs/hard_shots.md \"A falloff in time\"; 0 = off; normal rules "
                             "only: the Goddard rules keep the author's blend)", group="temporal",
                             unit="frames", metavar="SIGMA", low=0.0, high=1e6, record=True)
    preset: str | None = knob(None, "--preset", "preset",
                              "speed/accuracy preset chosen by measurement (docs/benchmarks.md, "
                              "Presets): fast, balanced, quality set the temporal radius and "
                              "stage 4's search; oidn: radius 1 and OIDN's fast model on the "
                              "temporal blend (needs pip install quieten[oidn]); --config and "
                              "typed flags override it", record=True, show_default=False)
    temporal: bool = knob(True, None, "defaults.temporal",
                          "stages 1-3 (with radius 0 they are skipped)", record=True)
    window: int = knob(7, "--window", "defaults.window", "spatial window K x K, odd",
                       group="spatial", unit="pixels", metavar="K", low=1, high=MAX_WINDOW,
                       record=True, init="spatial window K x K, odd (pixels)")
    alpha: float = knob(0.005, "--alpha", "defaults.alpha",
                        "blur, 0..1: 0 lets sample overlap govern, 1 blurs everywhere",
                        group="spatial", metavar="A", low=0.0, high=1.0, record=True,
                        init="blur, 0..1")
    beta: float = knob(5.0, "--beta", "defaults.beta",
                       "contribution: widens a pixel's range so others may contribute",
                       group="spatial", metavar="B", low=0.0, high=1e6, record=True,
                       init="contribution, >= 0")
    blur_mode: str = knob("aggressive", "--blur-mode", "defaults.blur_mode",
                          "aggressive weighs mean difference by range difference",
                          group="spatial", choices=BLUR_MODES, record=True)
    texture: float = knob(3.0, "--texture", "defaults.texture",
                          "keep fine texture: a neighbour whose temporal mean lies more than "
                          "KAPPA standard errors from the pixel's counts less (0 = off, the "
                          "paper's filter; normal mode only)", group="spatial",
                          unit="standard errors", metavar="KAPPA", low=0.0, high=1e6,
                          record=True,
                          init="keep fine texture: kappa standard errors; 0 = the paper's stage 4")
    mu: str = knob("mean", "--mu", "defaults.mu",
                   "pixel centre: plain mean of samples, or the stage-3 blend", group="spatial",
                   choices=MU_MODES, record=True)
    rules: str = knob("normal", "--rules", "defaults.rules",
                           "goddard: the author's C++ rules (zero samples as missing, his "
                           "stage 3 and 4); normal: quieten's", group="spatial",
                           choices=RULES, record=True)
    spatial: bool = knob(True, "--no-spatial", "defaults.spatial",
                         "skip stage 4 (write the temporal blend)", group="spatial", record=True)
    spatial_filter: str = knob("auto", "--spatial", "defaults.spatial_filter",
                               "stage 4's filter: nlm, variance-normalised patch non-local means "
                               "with feature weights (--search, --patch, --nlm-k, --feature-k, "
                               "--feature-floor, --firefly); goddard, the paper's temporally "
                               "informed filter (--window, --alpha, --beta, --blur-mode, "
                               "--texture, --mu); auto: nlm, or none before --finish oidn (OIDN "
                               "on the temporal blend has the lower error, docs/benchmarks.md); "
                               "--rules goddard always runs the paper's", group="spatial",
                               choices=SPATIAL_FILTERS, record=True)
    search: int = knob(4, "--search", "defaults.search",
                       "nlm: search radius: the taps within R + 1/2 pixels (a disc; 69 at 4)",
                       group="spatial", unit="pixels", metavar="R", low=0, high=8, record=True)
    patch: int = knob(2, "--patch", "defaults.patch",
                      "nlm: patch radius, (2F+1)^2 pixels compared per tap", group="spatial",
                      unit="pixels", metavar="F", low=0, high=4, record=True)
    nlm_k: float = knob(1.0, "--nlm-k", "defaults.nlm_k",
                        "nlm: how many noise deviations apart two patches may be and still "
                        "average (larger blurs more)", group="spatial", metavar="K", low=0.0,
                        low_open=True, record=True)
    feature_k: float = knob(0.85, "--feature-k", "defaults.feature_k",
                            "nlm: how far apart in albedo / normal two pixels may be and still "
                            "average, in bandwidths (larger averages across more)",
                            group="spatial", metavar="K", low=0.0, low_open=True, record=True)
    feature_floor: float = knob(0.25, "--feature-floor", "defaults.feature_floor",
                                "nlm: a guide's bandwidth on flat regions, as a multiple of its "
                                "spread over the window; where the guide changes faster (edges, "
                                "noisy guides) its own gradient sets the bandwidth",
                                group="spatial", metavar="A", low=0.0, low_open=True, high=1e6,
                                record=True)
    firefly: float = knob(2.0, "--firefly", "defaults.firefly",
                          "nlm: cut a value above its 8 neighbours' largest by more than G of "
                          "their noise deviations to that (0 = off)", group="spatial",
                          metavar="G", low=0.0, high=1e6, record=True)
    guides: list[str] | None = knob(None, "--guide", "defaults.guides",
                                    "guide layer for stage 4 (albedo, normal, Pref/P, depth; "
                                    "repeat for several); default: the frame's albedo and normal "
                                    "layers when present", group="spatial", metavar="LAYER",
                                    record=True, show_default=False)
    demodulate: str | None = knob(None, "--demodulate", "defaults.demodulate",
                                  "denoise colour / ALBEDO layer and multiply back (albedo < "
                                  "0.02 is left undivided)", group="spatial", metavar="ALBEDO",
                                  record=True, show_default=False)
    finish: str = knob("none", "--finish", "defaults.finish",
                       "oidn: Intel Open Image Denoise with albedo and normal on the result of "
                       "stages 1-3 (stage 4 then runs only when --spatial names a filter: "
                       "docs/benchmarks.md 'Stage 4: NLM'); needs pip install quieten[oidn]", group="spatial", choices=FINISHES, record=True)
    finish_quality: str = knob("high", "--finish-quality", "defaults.finish_quality",
                               "OIDN quality", group="spatial", choices=OIDN_QUALITIES,
                               record=True)
    finish_fallback: str = knob("oidn", "--finish-fallback", "defaults.finish_fallback",
                                f"--finish oidn where stage 2b accepted fewer than {MIN_COUNT} "
                                "effective samples (c): oidn = mix in OIDN on the frame's own "
                                f"pass, with weight 1 - c/{MIN_COUNT} (a second OIDN run a "
                                "frame); none = OIDN on the blend alone", group="spatial",
                                choices=FINISH_FALLBACKS, record=True)
    device: str | None = knob(None, "--device", "device",
                              "device index or name substring (pocl, nvidia, gpu); default "
                              "$QUIETEN_DEVICE, else the first GPU, else the first CPU",
                              group="device", metavar="SPEC", kind="str_or_int",
                              show_default=False)
    max_memory: str | None = knob(None, "--max-memory", "defaults.max_memory",
                                  "peak resident memory cap of the whole process such as 3G "
                                  "(device buffers included where the device's memory is the "
                                  "host's, as on a CPU device): fewer frames in flight, then "
                                  "bands (with halos, identical output) to fit; the log states "
                                  "the bound (default: a quarter of the RAM where the device's "
                                  "memory is the host's, else none)", group="device",
                                  metavar="SIZE",
                                  show_default=False)
    max_device_memory: str | None = knob(None, "--max-device-memory",
                                         "defaults.max_device_memory",
                                         "device buffers cap such as 512M: frames are processed "
                                         "in bands (with halos, identical output) to fit "
                                         "(default: 80% of the device)", group="device",
                                         metavar="SIZE", show_default=False)
    record_timing: bool = knob(False, "--record-timing", "output.record_timing",
                               "write each frame's denoising seconds and device into its header "
                               "(quieten.timing, shown by quieten report); off by default so that "
                               "reruns, chunks and resumes write identical bytes", group="io")
    vector_width: int | None = knob(None, "--vector-width", "defaults.vector_width",
                                    "pixels per work-item of the vector kernels (1 = the scalar "
                                    "build); default: the device's shape, shown by `quieten "
                                    "devices` (16 on CPUs with 16-float SIMD, 1 on GPUs)",
                                    group="device", metavar="N", choices=(1, 2, 4, 8, 16),
                                    kind="int", show_default=False)
    io_overlap: bool = knob(True, "--no-io-overlap", "defaults.io_overlap",
                            "read and write frames in line with the device work (for measuring)",
                            group="device")

    def validate(self) -> "Settings":
        def bad(opt, msg):
            raise BadInputError(f"option {opt}: {msg}")
        for f, k in knobs():
            v, opt = getattr(self, f.name), k.flag or k.toml
            if k.choices is not None and not (v is None and f.default is None) \
                    and v not in k.choices:
                bad(opt, f"{v!r} is not one of {', '.join(map(str, k.choices))}")
            if k.low is not None:
                number = isinstance(v, (int, float)) and not isinstance(v, bool) \
                    and (isinstance(f.default, float) or isinstance(v, int))
                inside = number and (v > k.low if k.low_open else v >= k.low) \
                    and (k.high is None or v <= k.high)
                if not inside:
                    unit = f" ({k.unit})" if k.unit else ""
                    what = "an integer" if isinstance(f.default, int) else "a number"
                    if k.low_open:
                        rule = f"must be > {k.low:g}{unit}"
                    elif k.high is not None and k.high < 1e6:
                        rule = f"is not {what} in {k.low:g}..{k.high:g}{unit}"
                    else:
                        rule = f"must be >= {k.low:g}{unit}"
                    bad(opt, f"{v!r} {rule}")
        why = _odd(self.window)
        if why:
            bad("--window", why)
        for flag, cap in (("--max-memory", self.max_memory),
                          ("--max-device-memory", self.max_device_memory)):
            if cap is not None and parse_bytes(cap) < 2 ** 20:
                bad(flag, f"{cap!r} is below 1 MiB")
        if not self.passes:
            bad("--pass", "no pass to denoise")
        if self.shot_range is not None:
            try:
                parse_frames(self.shot_range)
            except BadInputError as exc:
                bad("--shot-range", str(exc))
        if self.light_match != "off" and self.light_aovs:
            bad("--light-match", "cannot be combined with --light-aov: the matched samples' "
                "gains are the beauty's, and an AOV's sum with the others would not hold")
        if self.light_match != "off" and (self.accept == "off" or self.rules != "normal"):
            bad("--light-match", "needs stage 2b's acceptance (--accept on, --rules normal)")
        if self.overwrite_input and self.skip_existing:
            bad("--skip-existing", "cannot be combined with --overwrite-input: every input frame "
                "exists as its own output, so nothing would be denoised (and a frame already "
                "replaced cannot be told from an input by its name)")
        return self

    @property
    def zero_vectors(self) -> str:
        """How exactly-zero motion vectors are read (see quieten.motion.to_internal).

        Blender writes 0 for the world background however the camera moves, so for the cycles
        convention they are taken as unknown (those pixels fall back to the current frame)."""
        if self.zero_motion == "camera":   # unknown, but the background's (camera_background)
            return "invalid"
        if self.zero_motion != "auto":
            return self.zero_motion
        return "invalid" if self.motion_convention == "cycles" else "trust"

    @property
    def camera_background(self) -> bool:
        """Whether the world background's exactly-zero vectors are replaced by the camera's
        motion fitted to the Position layer (quieten.camera) where the frame has one."""
        return self.zero_motion == "camera" or (
            self.zero_motion == "auto" and self.motion_convention == "cycles")

    def for_pass(self, name: str) -> "Settings":
        """The settings one pass runs with: the shot's, with that pass's overrides applied."""
        over = self.pass_overrides.get(name)
        if over is None:
            return self
        changes = {k: getattr(over, k) for k in ("radius", "window", "alpha", "beta")
                   if getattr(over, k) is not None}
        return dataclasses.replace(self, **changes).validate()

    def record(self) -> str:
        """The settings that change the pixels, as the compact JSON stored in the output's
        `quieten` header attribute (the knobs declared with ``record=True``)."""
        return json.dumps({f.name: getattr(self, f.name) for f, k in knobs() if k.record},
                          sort_keys=True, separators=(",", ":"))


def knobs() -> list[tuple[dataclasses.Field, Knob]]:
    """Every Settings field that is a knob, with its declaration, in declaration order."""
    return [(f, f.metadata["knob"]) for f in dataclasses.fields(Settings) if "knob" in f.metadata]


def knob_of(name: str) -> Knob:
    """The declaration of the Settings knob ``name`` (its range: ``low``, ``high``)."""
    for f, k in knobs():
        if f.name == name:
            return k
    raise KeyError(f"no knob {name!r}")


def parse_bytes(text: str) -> int:
    """'512M', '2G', '1.5GiB', '800000' -> bytes (binary units)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([kKmMgGtT]?)(i?[bB])?\s*", str(text))
    if not m:
        raise BadInputError(f"option --max-memory: {text!r} is not a size such as 512M or 2G")
    scale = {"": 1, "k": 2 ** 10, "m": 2 ** 20, "g": 2 ** 30, "t": 2 ** 40}[m.group(2).lower()]
    return int(float(m.group(1)) * scale)


def stage4(s) -> str | None:
    """The filter a pass's stage 4 runs: 'nlm' (quieten.stages.nlm_filter), 'goddard' (the
    paper's, quieten.stages.spatial_filter: --spatial goddard, and always under --rules
    goddard) or None (--no-spatial; --spatial auto before the OIDN finisher, which does better
    on the temporal blend than on stage 4's output: docs/benchmarks.md 'Stage 4: NLM')."""
    if not s.spatial:
        return None
    if s.rules != "normal":
        return "goddard"
    if s.spatial_filter == "auto":
        return None if s.finish == "oidn" else "nlm"
    return s.spatial_filter
