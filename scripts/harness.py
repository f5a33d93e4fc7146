"""What the benchmark scripts share: where the data is, the shots and their references, the
scores, the machine line, the marked blocks of docs/benchmarks.md and the window loop.

Scripts import it as a sibling (``scripts/`` is on ``sys.path`` when one runs as a script);
tests never import scripts (tests/test_structure.py checks it): what both need lives in the
package. The data folder is ``$QUIETEN_DATA`` or ``../shared/data`` beside
the checkout; each script's ``--data`` overrides both.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import re
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("QUIETEN_DATA", ROOT.parent / "shared" / "data"))
# the hard-shot corpus that scripts/hard_shots.py renders (its compact layout, as DATA's)
CORPUS = Path(os.environ.get("QUIETEN_CORPUS", ROOT.parent / "corpus"))
BENCHMARKS = ROOT / "docs" / "benchmarks.md"
CYCLES_FRAMES = (3, 12)
GODDARD_FRAMES = (2, 3)     # frame 2 = samples 0..4 at r=2, what the C++ n=5 output saw; 3 adds a flicker pair
# The author's C++ (goddardl/temporalDenoise, g++ -O3 -march=native) on one 512x512 frame at
# n = 5, on this project's machine: python scripts/cpp_speed.py --source DIR (2026-12-22).
CPP_SECONDS_512 = 9.6
CYCLES_BASE = dict(passes=["ViewLayer.Combined"], ident="ViewLayer.Pref",
                   motion="ViewLayer.Vector", motion_convention="cycles")


# ----------------------------------------------------------------------------- the machine
def device_label(device) -> str:
    """The short device name of the tables' device column."""
    info = device.info
    short = "PoCL" if "Portable" in info.platform else info.platform
    return f"{short} {info.type} {info.compute_units} CU"


def machine_line(device, command: str) -> str:
    """One line for a figure's provenance: device, host cores, load, date and the command."""
    load = tuple(round(v, 2) for v in os.getloadavg())
    return (f"Device: {device.info.describe()}; {os.cpu_count()} host cores, load average {load}; "
            f"{time.strftime('%Y-%m-%d')}; `{command}`.")


# ----------------------------------------------------------------------------- docs blocks
def update_docs(md: str, name: str, title: str, path: Path = BENCHMARKS) -> None:
    """Replace the text of the block ``<!-- NAME:begin ... -->`` .. ``<!-- NAME:end -->`` (the
    file is shared by several scripts); append a section titled ``title`` when it is absent."""
    text = path.read_text()
    m = re.search(rf"<!-- {re.escape(name)}:begin[^>]*-->", text)
    end = f"<!-- {name}:end -->"
    if m and end in text:
        text = text[:m.end()] + f"\n{md}\n" + text[text.index(end, m.end()):]
    else:
        text = text.rstrip("\n") + f"\n\n## {title}\n\n<!-- {name}:begin -->\n{md}\n{end}\n"
    path.write_text(text)


# ----------------------------------------------------------------------------- reading
def read_layer(path, layer: str | None) -> np.ndarray:
    """(C, H, W) float32 of a layer (None: the default RGB) via quieten.exr."""
    from quieten import exr
    return exr.read_exr(path).get_pass(layer if layer is not None else "")


def read_rgb(path, layer=None) -> np.ndarray:
    return np.asarray(read_layer(path, layer)[:3], np.float64)


# The author's C++ reads and writes 8-bit PPMs with a 2.2 gamma (goddard README).
def encode8(x: np.ndarray) -> np.ndarray:
    """The C++'s rounding encoder: round(255 clamp(x)^(1/2.2)) (int(... + 0.5))."""
    return np.floor(np.clip(x, 0.0, 1.0) ** (1 / 2.2) * 255 + 0.5).clip(0, 255).astype(np.int32)


def decode8(v: np.ndarray) -> np.ndarray:
    return (np.asarray(v, np.float64) / 255) ** 2.2


def read_ppm(path) -> np.ndarray:
    """(3, H, W) int32 of a binary P6 PPM."""
    data = Path(path).read_bytes()
    parts, pos = [], 0
    while len(parts) < 4:                       # magic, width, height, maxval
        while data[pos:pos + 1].isspace():
            pos += 1
        if data[pos:pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while not data[end:end + 1].isspace():
            end += 1
        parts.append(data[pos:end])
        pos = end
    pos += 1
    w, h = int(parts[1]), int(parts[2])
    img = np.frombuffer(data, np.uint8, w * h * 3, pos).reshape(h, w, 3)
    return np.moveaxis(img.astype(np.int32), -1, 0)


def goddard_samples(seq_dir: Path, n: int) -> np.ndarray:
    """(n, 3, H, W) float64 linear values of cornell.0000.. through their 8-bit encoding."""
    return np.stack([decode8(encode8(read_rgb(seq_dir / f"cornell.{i:04d}.exr")))
                     for i in range(n)])


# ----------------------------------------------------------------------------- shots
@dataclasses.dataclass
class Shot:
    name: str
    kind: str                      # 'goddard' | 'cycles' | 'synthetic'
    input: str                     # frame pattern of the noisy input
    frames: list                   # frames scored
    base: dict                     # Settings fields for this shot (passes, ident, motion...)
    layer: str | None              # colour layer of the input
    ref_a: dict = dataclasses.field(default_factory=dict)    # frame -> reference (group a)
    ref_b: dict = dataclasses.field(default_factory=dict)    # frame -> group b, or absent
    backward: dict = dataclasses.field(default_factory=dict)  # frame -> true B_t (2,H,W)
    bvalid: dict = dataclasses.field(default_factory=dict)   # frame -> (H,W)
    albedo: str | None = None
    normal: str | None = None
    cpp: dict = dataclasses.field(default_factory=dict)      # frame -> author's C++ output
    static: bool = False

    def reference(self, t):
        a = self.ref_a[t]
        return a if t not in self.ref_b else 0.5 * (a + self.ref_b[t])

    @property
    def size(self):
        return self.ref_a[self.frames[0]].shape[1:]


def goddard_shot(seq: int, data: Path = DATA) -> Shot:
    d = data / "goddard" / f"seq{seq}"
    frames = list(range(GODDARD_FRAMES[0], GODDARD_FRAMES[1] + 1))
    gt = read_rgb(d / "ground_truth.exr")
    sh = Shot(f"goddard_seq{seq}", "goddard", str(d / "cornell.####.exr"), frames, {}, None,
              static=True)
    sh.ref_a = {t: gt for t in frames}
    sh.cpp = {GODDARD_FRAMES[0]: decode8(read_ppm(d / "reference_cpp_n5.ppm"))}
    return sh


def true_backward(path) -> tuple[np.ndarray, np.ndarray]:
    """The true backward vectors B_t (2, H, W) and their validity of a Cycles truth file."""
    import OpenEXR
    ch = OpenEXR.File(str(path)).parts[0].channels
    b = np.stack([ch["backward.X"].pixels, ch["backward.Y"].pixels]).astype(np.float64)
    v = np.asarray(ch["backward.valid"].pixels, np.float64)
    return b, (v > 0).astype(np.uint8)


def cycles_shot(name: str, spp: int = 16, data: Path = DATA) -> Shot:
    """A Cycles shot of the shared data, its two reference groups and its true motion."""
    d = data / "cycles" / name
    base = json.loads((d / "baselines.json").read_text())
    parts = base["reference_parts"]
    ga, gb = parts[:len(parts) // 2], parts[len(parts) // 2:]
    frames = list(range(CYCLES_FRAMES[0], CYCLES_FRAMES[1] + 1))
    fn = lambda t: f"{name}.{t:04d}.exr"
    sh = Shot(f"{name}" + ("" if spp == 16 else f"_{spp:03d}spp"), "cycles",
              str(d / f"noisy_{spp:03d}spp" / f"{name}.####.exr"), frames, dict(CYCLES_BASE),
              "ViewLayer.Combined", albedo="ViewLayer.Denoising Albedo",
              normal="ViewLayer.Denoising Normal")
    for t in frames:
        sh.ref_a[t] = np.mean([read_rgb(d / "reference" / p / fn(t), "ViewLayer.Combined")
                               for p in ga], 0)
        sh.ref_b[t] = np.mean([read_rgb(d / "reference" / p / fn(t), "ViewLayer.Combined")
                               for p in gb], 0)
        sh.backward[t], sh.bvalid[t] = true_backward(d / "truth" / fn(t))
    return sh


def synthetic_shot(workdir: Path) -> Shot:
    """A 320x180 pan with occlusion, steady light, 16 spp: exact clean frames and motion."""
    from quieten.synthetic import make_shot
    shot = make_shot(320, 180, 14, camera="pan", spp=16, light="steady", seed=5)
    paths = shot.write(workdir / "synthetic", layout="cycles", reference=False, truth=False)
    frames = list(range(CYCLES_FRAMES[0], CYCLES_FRAMES[1] + 1))
    sh = Shot("synthetic_pan", "synthetic", str(paths["noisy"]), frames, dict(CYCLES_BASE),
              "ViewLayer.Combined")
    for t in frames:
        i = t - shot.first_frame
        sh.ref_a[t] = shot.clean[i].astype(np.float64)
        sh.backward[t] = shot.backward[i].astype(np.float64)
        sh.bvalid[t] = shot.backward_valid[i]
    return sh


def corpus_shots(corpus: Path = CORPUS) -> list[str]:
    """The hard-shot corpus's shots that are complete (noisy frames, two reference groups, truth)."""
    d = corpus / "cycles"
    return sorted(p.name for p in d.iterdir() if (p / "baselines.json").is_file()) \
        if d.is_dir() else []


def shot_by_key(key: str, workdir: Path, data: Path = DATA, corpus: Path = CORPUS) -> Shot:
    """'goddard0'..'goddard2', 'synthetic', a Cycles shot's name in the data folder, or one of
    the hard-shot corpus (scripts/hard_shots.py); 'corpus' is not a key: see corpus_shots."""
    if key.startswith("goddard"):
        return goddard_shot(int(key[-1]), data)
    if key == "synthetic":
        return synthetic_shot(workdir)
    if not (data / "cycles" / key).is_dir() and (corpus / "cycles" / key).is_dir():
        return cycles_shot(key, data=corpus)
    return cycles_shot(key, data=data)


def shot_settings(shot: Shot, out: str, **kw):
    """quieten Settings that denoise the shot's scored frames into ``out``."""
    from quieten.settings import Settings
    return Settings(input=shot.input, output=out, frames=f"{shot.frames[0]}-{shot.frames[-1]}",
                    **(shot.base | kw))


# ----------------------------------------------------------------------------- scores
def score(shot: Shot, images: dict, with_flip: bool = True) -> dict:
    """relMSE (two-group where the shot has two reference groups), PSNR, SSIM, FLIP, flicker."""
    from quieten import metrics as M
    fr = [t for t in shot.frames if t in images]
    rel, p, s, fl = [], [], [], []
    for t in fr:
        x, ref = images[t], shot.reference(t)
        if t in shot.ref_b:
            rel.append(M.relmse_unbiased(x, shot.ref_a[t], shot.ref_b[t]))
        else:
            rel.append(M.relmse(x, ref))
        p.append(M.psnr(x, ref))
        s.append(M.ssim(x, ref))
        if with_flip:
            fl.append(M.flip(x, ref))
    res = {"relmse": float(np.mean(rel)), "psnr": float(np.mean(p)), "ssim": float(np.mean(s)),
           "flip": float(np.mean(fl)) if fl else None, "frames": len(fr)}
    if len(fr) >= 2 and fr == list(range(fr[0], fr[-1] + 1)):
        two = bool(shot.ref_b)
        res["flicker"] = M.flicker(
            [images[t] for t in fr], [shot.ref_a[t] for t in fr],
            None if shot.static else [shot.backward[t] for t in fr],
            None if shot.static else [shot.bvalid[t] for t in fr],
            [shot.ref_b[t] for t in fr] if two else None)
    else:
        res["flicker"] = None
    return res


# ----------------------------------------------------------------------------- the window loop
class Gathered:
    """Stage 2's aligned window per frame, through the pipeline's own plan and window
    (quieten.shot.window.Window, the one window loop). ``ident=False`` drops the identifier (no
    rejection: the textbook mean along the motion)."""

    def __init__(self, shot: Shot, device, ident: bool = True, **kw):
        from quieten import exr
        from quieten.frames import FramePattern
        from quieten.shot.plan import make_plan
        from quieten.shot.window import Window
        s = shot_settings(shot, "unused.####.exr", **({"spatial": False} | kw))
        if not ident:
            s = dataclasses.replace(s, ident=None)
        s.validate()
        self.device, self.s = device, s
        self.pattern = FramePattern(s.input)
        first = exr.read_exr(self.pattern.path(shot.frames[0]))
        self.plan = make_plan(s, first, self.pattern.path(shot.frames[0]))
        self.existing = set(self.pattern.existing_frames())
        self.win = Window(device, self.plan)
        self.frames = {}

    def window(self, f: int):
        """(samples (S,C,H,W), valid (S,H,W)) of frame f, and the seconds the device took."""
        self.load(f)
        self.device.queue.finish()
        t0 = time.perf_counter()
        self.win.denoise(f)
        samples, valid = self.win.samples(self.plan.passes[0].name)
        return samples, valid, time.perf_counter() - t0

    def load(self, f: int) -> None:
        """Frame f's window in the ring and its choices made, nothing denoised yet."""
        from quieten.shot.inputs import load_frame
        r = self.plan.radius
        needed = [f + k for k in range(-r, r + 1) if f + k in self.existing]
        self.win.evict_before(needed[0])
        for g in needed:
            if g not in self.frames:
                self.frames[g] = load_frame(self.plan, self.s, self.pattern, g)
            if g not in self.win:
                self.win.insert(self.frames[g], 1, self.frames.get(g - 1))
        self.win.choose([self.frames[g] for g in needed])


def parse_points(text: str) -> list[tuple[int, int]]:
    """'2,2;1,4' -> [(2, 2), (1, 4)] (the scripts' --points)."""
    try:
        pts = [tuple(int(v) for v in p.split(",")) for p in text.split(";") if p.strip()]
    except ValueError:
        pts = None
    if not pts or any(len(p) != 2 for p in pts):
        raise argparse.ArgumentTypeError(f"{text!r}: expected 'radius,search;radius,search'")
    return pts


def point_label(radius: int, search: int) -> str:
    """How the scripts name a --points entry in their tables and json."""
    return f"r={radius}, search {search}"
