#!/usr/bin/env python3
"""The hard-shot corpus: six procedural Cycles shots where a temporal denoiser is most tested.

Each shot is 320x180, frames 1-12, 16 spp noisy (every pass Blender writes for denoising), and a
256-spp reference in two independent 128-spp groups (a, b), with the true motion. The scenes are
built with the render kit that made ../shared/data/cycles (``render_kit.py``: its Builder, its
render loop and its truth/merge post-processing); this file only declares the scenes.

    refraction   (a) a clear glass ball rolling in front of a 12 px checker wall, trucking camera
    thin_fence   (b) 2.7 px fence bars and 1.3 px wires 1.6 m from a camera trucking 8 px/frame
    light_change (c) a spot light sweeping with moving shadows, an emitter switching on at frame 6,
                     a lamp flickering frame to frame
    dof          (d) depth of field (50 mm f/0.35) on a subject moving across the focus plane
    fog          (e) a fog volume lit by a sweeping spot light
    motion_blur  (f) fast objects with motion blur on: Cycles writes no Vector pass, so the truth
                     motion comes from a render of the same frames without blur (truth_src/)

Run with a venv that has bpy 5.0 (``pip install bpy numpy openexr``):

    python scripts/hard_shots.py jobs   [--only SHOT]  # render everything, resumable (hours on 2 cores)
    python scripts/hard_shots.py post   [--only SHOT]  # merge parts, truth, the compact layout
    python scripts/hard_shots.py render SHOT KIND SPP   # one render (KIND noisy | ref_a | ref_b | truth_src)
    python scripts/hard_shots.py vectors OUT            # motion_blur with its unblurred Vector pass
                                                        # (QUIETEN_CORPUS=OUT scripts/regions.py ...)

The renders go to $QUIETEN_CORPUS_RAW (default ../corpus_raw beside the checkout) and the compact
layout the harness reads to $QUIETEN_CORPUS (default ../corpus beside the checkout):
<corpus>/cycles/<shot>/{noisy_016spp,reference/{a,b},reference_passes,truth}, baselines.json.
The render kit is found at $QUIETEN_RENDER_KIT (default ../shared/tools).
"""
import argparse
import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KIT = Path(os.environ.get("QUIETEN_RENDER_KIT", ROOT.parent / "shared" / "tools"))
RAW = Path(os.environ.get("QUIETEN_CORPUS_RAW", ROOT.parent / "corpus_raw"))
CORPUS = Path(os.environ.get("QUIETEN_CORPUS", ROOT.parent / "corpus"))
os.environ.setdefault("CYCLES_SHOTS_ROOT", str(RAW))
sys.path.insert(0, str(KIT))

SHOTS = ["refraction", "thin_fence", "light_change", "dof", "fog", "motion_blur"]
FRAMES = (1, 12)
REF_SPP = 128            # per group; two groups (a, b) make the 256-spp reference
TRUTH_SPP = 16           # the unblurred render the motion-blur shot's truth comes from
LAST_KEY = 13            # animation keys span frames 0..13 (one frame of handle each side)


def kit():
    """render_kit with the corpus's scenes declared in its tables (its documented extension point)."""
    import render_kit as rk
    for s in SHOTS:
        if s not in rk.SCENES:
            rk.SCENES.append(s)
        rk.SCENE_FRAMES[s] = FRAMES
        rk.REF_PART_SPP[s] = REF_SPP
        rk.REF_PARTS[s] = "ab"
    if getattr(rk, "_corpus_wrapped", False):
        return rk
    base_build, base_setup = rk.build_scene, rk.setup_render

    def build_scene(name):
        if name not in BUILDERS:
            return base_build(name)
        B = rk.Builder()
        B.post_setup = []
        B.extra_passes = ["transmission_direct", "transmission_indirect", "transmission_color"]
        BUILDERS[name](rk, B)
        return B

    def setup_render(B, *a, **kw):
        sc = base_setup(B, *a, **kw)
        for fn in getattr(B, "post_setup", ()):
            fn(sc)
        return sc
    rk.build_scene, rk.setup_render, rk._corpus_wrapped = build_scene, setup_render, True
    return rk


# ------------------------------------------------------------------------------ scenes
def _truck(B, cam, x0, x1, y, z, pitch_deg=90.0, yaw_deg=0.0):
    """A camera trucking along x, looking along +y."""
    cam.rotation_euler = (math.radians(pitch_deg), 0.0, math.radians(yaw_deg))
    B.key(cam, "location", [(0, (x0, y, z)), (LAST_KEY, (x1, y, z))])
    B.moving.append("Camera")


def build_refraction(rk, B):
    # checker squares of 12 px on the wall 5 m away (30 mm lens: 320 px span 6 m there)
    sq = 12 * 6.0 / 320
    wall = B.material("checker_hi", tex=("checker", (0.9, 0.9, 0.88), (0.04, 0.04, 0.05), 1.0 / sq),
                      diffuse=True)
    floor = B.material("glossy_floor", base=(0.3, 0.32, 0.35), rough=0.08, spec=0.8)
    glass = B.glass("clear_glass", ior=1.5)
    B.world((0.5, 0.55, 0.6), 0.6)
    B.light("key", "AREA", 250.0, (1.0, 0.95, 0.9), loc=(-1.5, -1.0, 4.0), rot=(math.radians(20), 0, 0),
            size=2.0)
    B.box("floor", (-20, -10, -0.1), (20, 20, 0.0), floor)
    B.box("wall", (-20, 5.0, 0.0), (20, 5.3, 6.0), wall)
    r = 0.55
    ball = B.prim("sphere", "glass_ball", glass, loc=(-1.5, 2.5, r), scale=(r, r, r), segments=64,
                  ring_count=32)
    B.key(ball, "location", [(0, (-1.6, 2.5, r)), (LAST_KEY, (1.6, 2.5, r))])
    B.key(ball, "rotation_euler", [(0, (0, 0, 0)), (LAST_KEY, (0, 3.2 / r, 0))])
    B.moving.append("glass_ball")
    cam = B.camera(30.0)
    _truck(B, cam, -0.6, 0.6, 0.0, 0.9, pitch_deg=84.0)


def build_thin_fence(rk, B):
    brick = B.material("brick", tex=("brick", (0.6, 0.28, 0.15), (0.42, 0.2, 0.12), (0.8, 0.8, 0.75), 1.5),
                       diffuse=True)
    ground = B.material("ground", tex=("checker_noise", (0.6, 0.58, 0.52), (0.2, 0.22, 0.26), 3.0, 2.0),
                        diffuse=True)
    metal = B.material("fence_metal", base=(0.75, 0.75, 0.78), metal=1.0, rough=0.35)
    wire = B.material("wire", base=(0.05, 0.05, 0.05), rough=0.6)
    B.world((0.5, 0.62, 0.85), 0.9)
    B.light("sun", "SUN", 3.5, (1.0, 0.93, 0.82), rot=(math.radians(45), 0, math.radians(-150)),
            angle=math.radians(6))
    B.box("ground", (-40, -10, -0.1), (40, 40, 0.0), ground)
    B.box("wall", (-40, 6.0, 0.0), (40, 6.4, 4.0), brick)
    # 320 px span 1.2 m at 1.6 m (30 mm lens): 2.7 px bars are 1.0 cm thick, the wire 0.5 cm
    d = 1.6
    px = 1.2 * d / 320
    bars = [((x * 0.06, d, -0.1), (x * 0.06, d, 2.2), 2.7 * px / 2) for x in range(-30, 31)]
    B.tubes("fence", metal, bars, vertices=8)
    wires = [((-3.0, d - 0.05, z), (3.0, d - 0.05, z + 0.02), 1.3 * px / 2) for z in (0.95, 1.25, 1.55)]
    B.tubes("wires", wire, wires, vertices=8)
    cam = B.camera(30.0)
    # 8 px/frame at the fence: 8 * px metres a frame
    step = 8 * px
    _truck(B, cam, -step * 6, step * 7, 0.0, 1.25)


def build_light_change(rk, B):
    ground = B.material("ground", tex=("checker_noise", (0.7, 0.68, 0.62), (0.3, 0.3, 0.34), 2.0, 2.5),
                        diffuse=True)
    wall = B.material("plaster", tex=("noise", (0.72, 0.7, 0.64), (0.5, 0.46, 0.4), 2.5), diffuse=True)
    red = B.material("red", base=(0.7, 0.08, 0.05), rough=0.3)
    blue = B.material("blue", base=(0.1, 0.2, 0.7), rough=0.5)
    B.world((0.05, 0.05, 0.06), 1.0)
    B.box("ground", (-10, -10, -0.1), (10, 10, 0.0), ground)
    B.box("wall", (-10, 3.0, 0.0), (10, 3.3, 5.0), wall)
    B.prim("cube", "block", red, loc=(-0.8, 1.0, 0.4), scale=(0.4, 0.4, 0.4), smooth=False, size=2.0)
    B.prim("cylinder", "column", blue, loc=(0.9, 1.5, 0.7), scale=(0.25, 0.25, 0.7), vertices=32)
    spot = B.light("sweep", "SPOT", 900.0, (1.0, 0.9, 0.75), loc=(-3.0, -2.0, 3.5),
                   rot=(math.radians(50), 0, math.radians(-45)), spot_size=math.radians(55),
                   shadow_soft_size=0.05)
    B.key(spot, "location", [(0, (-3.0, -2.0, 3.5)), (LAST_KEY, (3.0, -2.0, 3.5))])
    B.key(spot, "rotation_euler", [(0, (math.radians(50), 0, math.radians(-45))),
                                   (LAST_KEY, (math.radians(50), 0, math.radians(45)))])
    B.moving.append("sweep")
    # an emitter panel on the wall, off until frame 5, on from frame 6
    panel = B.box("panel", (1.6, 2.95, 1.6), (2.4, 3.0, 2.2), None)
    em = rk.bpy.data.materials.new("panel_emit")
    nt = em.node_tree if em.node_tree is not None else (setattr(em, "use_nodes", True) or em.node_tree)
    emit = nt.nodes.new("ShaderNodeEmission")
    out = [n for n in nt.nodes if n.type == "OUTPUT_MATERIAL"] or [nt.nodes.new("ShaderNodeOutputMaterial")]
    nt.links.new(emit.outputs["Emission"], out[0].inputs["Surface"])
    emit.inputs["Color"].default_value = (1.0, 0.8, 0.5, 1.0)
    for f, v in ((0, 0.0), (5, 0.0), (6, 12.0), (LAST_KEY, 12.0)):   # frames render at integers
        emit.inputs["Strength"].default_value = v
        emit.inputs["Strength"].keyframe_insert("default_value", frame=f)
    panel.data.materials.append(em)
    # a lamp flickering frame to frame (fixed pseudo-random levels, held within each frame)
    lamp = B.light("lamp", "POINT", 80.0, (1.0, 0.6, 0.3), loc=(-1.8, 0.2, 1.2), shadow_soft_size=0.1)
    levels = [1.0, 0.3, 0.9, 0.15, 1.0, 0.6, 0.2, 0.95, 0.4, 1.0, 0.1, 0.8, 0.5, 1.0]
    B.key(lamp.data, "energy", [(f, 80.0 * v) for f, v in enumerate(levels)], interp="CONSTANT",
          extrap="CONSTANT")
    cam = B.camera(28.0)
    cam.rotation_euler = (math.radians(82), 0, 0)
    B.key(cam, "location", [(0, (-0.3, -4.5, 1.4)), (LAST_KEY, (0.3, -4.3, 1.4))])
    B.moving.append("Camera")


def build_dof(rk, B):
    ground = B.material("ground", tex=("checker_noise", (0.6, 0.6, 0.55), (0.2, 0.22, 0.26), 3.0, 2.0),
                        rough_tex=("noise", 0.2, 0.5, 3.0))
    bg = B.material("bg", tex=("checker", (0.85, 0.8, 0.7), (0.15, 0.2, 0.3), 3.0), diffuse=True)
    subj = B.material("subject", tex=("checker", (0.85, 0.15, 0.1), (0.95, 0.9, 0.8), 6.0), rough=0.3)
    B.world((0.45, 0.55, 0.75), 0.8)
    B.light("sun", "SUN", 3.0, (1.0, 0.93, 0.82), rot=(math.radians(50), 0, math.radians(-140)),
            angle=math.radians(10))
    B.box("ground", (-30, -10, -0.1), (30, 40, 0.0), ground)
    B.box("backdrop", (-30, 9.0, 0.0), (30, 9.4, 6.0), bg)
    r = 0.35
    ball = B.prim("sphere", "subject", subj, loc=(-1.0, 0.5, r), scale=(r, r, r), segments=48, ring_count=24)
    B.key(ball, "location", [(0, (-1.0, 0.5, r)), (LAST_KEY, (1.0, 3.5, r))])
    B.key(ball, "rotation_euler", [(0, (0, 0, 0)), (LAST_KEY, (0, 4.0, 1.0))])
    B.moving.append("subject")
    B.prim("monkey", "monkey", subj, loc=(1.2, 5.0, 0.6), rot=(0, 0, math.radians(-20)), scale=(0.6, 0.6, 0.6))
    cam = B.camera(50.0)
    cam.rotation_euler = (math.radians(84), 0, 0)
    B.key(cam, "location", [(0, (-0.2, -3.0, 0.8)), (LAST_KEY, (0.2, -3.0, 0.8))])
    B.moving.append("Camera")

    def dof(sc):
        c = sc.camera.data
        c.dof.use_dof = True
        c.dof.focus_distance = 4.0
        c.dof.aperture_fstop = 0.35     # a circle of confusion of ~9 px on the backdrop
    B.post_setup.append(dof)


def build_fog(rk, B):
    ground = B.material("ground", tex=("checker_noise", (0.6, 0.58, 0.52), (0.2, 0.22, 0.26), 2.0, 2.0),
                        diffuse=True)
    pillar = B.material("pillar", tex=("noise", (0.7, 0.7, 0.72), (0.45, 0.45, 0.5), 3.0), diffuse=True)
    B.world((0.05, 0.05, 0.07), 1.0)
    B.box("ground", (-10, -10, -0.1), (10, 10, 0.0), ground)
    for i, x in enumerate((-1.8, 0.0, 1.8)):
        B.box(f"pillar_{i}", (x - 0.2, 2.0, 0.0), (x + 0.2, 2.4, 2.5), pillar)
    fog = B.box("fog", (-6, -3.5, 0.0), (6, 6, 4.0), None)
    m = rk.bpy.data.materials.new("fog")
    nt = m.node_tree if m.node_tree is not None else (setattr(m, "use_nodes", True) or m.node_tree)
    for n in list(nt.nodes):
        nt.nodes.remove(n)
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    vol = nt.nodes.new("ShaderNodeVolumePrincipled")
    vol.inputs["Density"].default_value = 0.08
    nt.links.new(vol.outputs["Volume"], out.inputs["Volume"])
    fog.data.materials.append(m)
    spot = B.light("sweep", "SPOT", 5000.0, (1.0, 0.92, 0.8), loc=(-2.5, 4.0, 3.6),
                   rot=(math.radians(-35), 0, math.radians(-200)), spot_size=math.radians(30),
                   shadow_soft_size=0.05)
    B.key(spot, "location", [(0, (-2.5, 4.0, 3.6)), (LAST_KEY, (2.5, 4.0, 3.6))])
    B.moving.append("sweep")
    B.light("fill", "POINT", 150.0, (0.6, 0.7, 1.0), loc=(0.0, -2.0, 2.5))
    cam = B.camera(28.0)
    cam.rotation_euler = (math.radians(84), 0, 0)
    B.key(cam, "location", [(0, (-0.3, -3.2, 1.3)), (LAST_KEY, (0.3, -3.2, 1.3))])
    B.moving.append("Camera")

    def volume(sc):
        sc.cycles.volume_bounces = 1
        sc.cycles.volume_step_rate = 2.0
    B.post_setup.append(volume)


def build_motion_blur(rk, B):
    rk.build_fast_object(B)

    def blur(sc):
        # the truth_src render of this shot turns blur off again (its Vector pass is the truth)
        sc.render.use_motion_blur = os.environ.get("QUIETEN_CORPUS_NO_BLUR") != "1"
        sc.render.motion_blur_shutter = 0.5
    B.post_setup.append(blur)


BUILDERS = {"refraction": build_refraction, "thin_fence": build_thin_fence,
            "light_change": build_light_change, "dof": build_dof, "fog": build_fog,
            "motion_blur": build_motion_blur}


# ------------------------------------------------------------------------------ jobs
def render(shot, kind, spp, frames=None):
    rk = kit()
    frames = frames or list(rk.frange(shot))
    if kind == "truth_src":
        os.environ["QUIETEN_CORPUS_NO_BLUR"] = "1"
        rk.render(shot, "ref_c", spp, frames, seed=rk.REF_SEEDS["c"])
        return
    rk.render(shot, kind, spp, frames)


def sub(shot, kind, spp):
    """One (shot, kind) in a fresh process, so that Blender state never leaks between renders."""
    cmd = [sys.executable, __file__, "render", shot, kind, str(spp)]
    print("RUN", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def jobs(shots):
    for s in shots:
        sub(s, "noisy", 16)
    for s in shots:
        if s == "motion_blur":
            sub(s, "truth_src", TRUTH_SPP)
    for s in shots:   # shot by shot, so that a partial run leaves whole shots
        for h in "ab":
            sub(s, "ref_" + h, REF_SPP)


def post(shots):
    """Merge the reference groups, derive the truth, and write the compact layout."""
    rk = kit()
    import render_repack as rp
    rp.KEEP_PASSES = tuple(rp.KEEP_PASSES) + ("Transmission Direct", "Transmission Indirect",
                                              "Transmission Color")
    for s in shots:
        n = rk.merge_reference(s)
        print(s, "merged reference frames:", n, flush=True)
        if s == "motion_blur":
            # truth from the unblurred render (its Vector pass), placed where make_truth reads
            base_path = rk.frame_path
            rk.frame_path = lambda sc, kind, spp, f: (base_path(sc, "ref_c", spp, f) if kind == "reference"
                                                      else base_path(sc, kind, spp, f))
            try:
                rk.make_truth(s)
            finally:
                rk.frame_path = base_path
        else:
            rk.make_truth(s)
        src, dst = RAW / s, CORPUS / "cycles" / s
        parts = src / "reference_parts"
        stash = parts / "c"
        moved = stash.exists()
        if moved:   # the truth source is not a reference group
            stash.rename(src / "truth_src")
        try:
            sys.argv = ["render_repack", str(src), str(dst)]
            rp.main()
        finally:
            if moved:
                (src / "truth_src").rename(stash)
        (dst / "baselines.json").write_text(json.dumps({
            "reference_parts": ["a", "b"], "frames": list(FRAMES), "noisy_spp": 16,
            "reference_spp_per_part": REF_SPP, "made_by": "scripts/hard_shots.py"}, indent=1))
        print(s, "->", dst, flush=True)


def unblurred_vectors(out: Path):
    """motion_blur as a user with a second, unblurred Vector pass would hand it to quieten: the
    noisy frames with their zero Vector pass replaced by the truth_src render's (16 spp, blur
    off), under out/cycles/motion_blur, the reference, truth and baselines linked from CORPUS."""
    import OpenEXR
    src, dst = CORPUS / "cycles" / "motion_blur", out / "cycles" / "motion_blur"
    (dst / "noisy_016spp").mkdir(parents=True, exist_ok=True)
    for name in ("reference", "reference_passes", "truth", "baselines.json"):
        if not (dst / name).exists():
            (dst / name).symlink_to(src / name)
    vec = RAW / "motion_blur" / "reference_parts" / "c"   # where post() keeps the truth source
    for f in sorted((src / "noisy_016spp").glob("*.exr")):
        noisy, unblurred = OpenEXR.File(str(f)), OpenEXR.File(str(vec / f.name))
        v = next(p for p in unblurred.parts if p.name() == "ViewLayer.Vector")
        for part in noisy.parts:
            if part.name() == "ViewLayer.Vector":
                for k, c in part.channels.items():
                    c.pixels = v.channels[k].pixels.copy()
        noisy.write(str(dst / "noisy_016spp" / f.name))
    print("motion_blur with unblurred vectors ->", dst, flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sp = ap.add_subparsers(dest="cmd", required=True)
    r = sp.add_parser("render")
    r.add_argument("shot", choices=SHOTS)
    r.add_argument("kind", choices=["noisy", "ref_a", "ref_b", "truth_src"])
    r.add_argument("spp", type=int)
    for name in ("jobs", "post"):
        p = sp.add_parser(name)
        p.add_argument("--only", choices=SHOTS, action="append")
    v = sp.add_parser("vectors", help="motion_blur with the unblurred Vector pass, into OUT")
    v.add_argument("out", type=Path)
    a = ap.parse_args()
    if a.cmd == "vectors":
        unblurred_vectors(a.out)
    elif a.cmd == "render":
        render(a.shot, a.kind, a.spp)
    elif a.cmd == "jobs":
        jobs(a.only or SHOTS)
    else:
        post(a.only or SHOTS)


if __name__ == "__main__":
    main()
