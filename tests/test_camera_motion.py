"""Motion estimated from the cameras where the renderer wrote none (--zero-motion camera on an
all-zero Vector pass: quieten.shot.cameras, quieten.camera.estimated_vectors). A static world
(a ground plane, a back wall, the sky above) ray-cast under a camera that pans and trucks, and a
box moving through it: frame t's vectors from the cameras of t-1, t, t+1 (each fitted to its own
frame's Position) match the analytic ones to 1e-3 px (the fit is exact up to float32 rounding);
the shot's first and last frames have no motion out of the shot; the moving box's samples are
all rejected by the Pref identifier (stage 2's reference); a degenerate fit leaves the frame
without motion and says so in one log line; bands and chunks give the whole run's bits (inputs
and outputs), and each output's header says its motion was estimated; auto
keeps refusing the shot, naming the camera as a way on."""
import dataclasses
import logging

import numpy as np
import pytest

from quieten import camera, exr, synthetic
from quieten.errors import BadInputError
from quieten.reference.temporal_gather import temporal_gather
from quieten.settings import Settings
from quieten.stages.temporal_gather import GatherOptions
from quieten.shot.cameras import ShotCameras
from quieten.shot.inputs import band_inputs, load_frame
from quieten.frames import FramePattern
from quieten.shot.job import make_job
from quieten.shot.outputs import MOTION_ESTIMATED_ATTRIBUTE
from quieten.shot.plan import make_plan
from quieten.shot.run import ShotDenoiser

TOL = 1e-3      # px: cameras fitted to exact float32 positions reproduce them to rounding
L = "ViewLayer."
H, W, FRAMES = 61, 57, 5   # odd sizes; 61 rows: room for bands (a 22-row halo a side)
F = 60.0                   # focal length, px: a wide view, so the ground reaches near the camera
GROUND, WALL, WALL_TOP = 1.0, 12.0, -2.5   # y = GROUND (y down), z = WALL for y >= WALL_TOP
BOX = 0.5                  # the box's half size; it moves along x, centre (box_x(t), 0.4, 6)


def box_x(t):
    return -1.0 + 0.35 * t


def pose(t):
    """Frame t's camera: K [R | -R c], trucking right and panning (yaw) a little each frame."""
    yaw = np.radians(0.8 * t)
    r = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    k = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
    c = np.array([0.12 * t, -0.03 * t, 0.05 * t])
    return k, r, c


def raycast(t, box=True, planar=False):
    """Frame t's world Position (3, H, W) float64 (0: sky), Pref (world for the static world,
    object space for the box) and the box's mask."""
    k, r, c = pose(t)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    d = r.T @ (np.linalg.inv(k) @ np.stack([xs, ys, np.ones_like(xs)]).reshape(3, -1))
    best = np.full(d.shape[1], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        hits = [((WALL - c[2]) / d[2], lambda p: p[1] >= WALL_TOP)]
        if not planar:
            hits.append(((GROUND - c[1]) / d[1], lambda p: p[2] <= WALL))
        for s, keep in hits:
            p = c[:, None] + s * d
            ok = (s > 0) & keep(p)
            best = np.where(ok & (s < best), s, best)
        on_box = np.zeros(d.shape[1], bool)
        if box:   # the slab method for the axis-aligned box
            centre = np.array([box_x(t), 0.4, 6.0])
            lo, hi = (centre - BOX - c)[:, None] / d, (centre + BOX - c)[:, None] / d
            near, far = np.minimum(lo, hi).max(axis=0), np.maximum(lo, hi).min(axis=0)
            on_box = (near <= far) & (near > 0) & (near < best)
            best = np.where(on_box, near, best)
    hit = np.isfinite(best)
    pos = np.where(hit, c[:, None] + np.where(hit, best, 0.0) * d, 0.0)
    pref = pos - np.where(on_box, np.array([box_x(t), 0.4, 6.0])[:, None], 0.0)
    return pos.reshape(3, H, W), pref.reshape(3, H, W), on_box.reshape(H, W)


def analytic(t, other):
    """The true internal vectors of frame t to frame ``other``: the world's points projected by
    the other camera (the box's moved with it), the sky by the infinite homography."""
    pos, _, box = raycast(t)
    world = pos.reshape(3, -1) + np.where(box.ravel(), box_x(other) - box_x(t), 0.0) \
        * np.array([1.0, 0, 0])[:, None]
    k, r, c = pose(other)
    k0, r0, _ = pose(t)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    pixels = np.stack([xs, ys, np.ones_like(xs)]).reshape(3, -1)
    sky = (pos == 0).all(axis=0).ravel()
    q = np.where(sky, k @ r @ r0.T @ np.linalg.inv(k0) @ pixels, k @ r @ (world - c[:, None]))
    return np.stack([q[0] / q[2] - xs.ravel(), q[1] / q[2] - ys.ravel()]).reshape(2, H, W)


def write_shot(tmp_path, planar=False, frames=FRAMES, planar_frames=()):
    """A Cycles-layout shot of the ray-cast scene whose Vector pass is all zero (the wall alone,
    a plane, when ``planar`` or in ``planar_frames``)."""
    shot = synthetic.make_shot(W, H, frames, spp=4, seed=3)
    paths = shot.write(tmp_path, "c.####.exr", layout="cycles", reference=False, truth=False,
                       guides=True)
    for t in range(1, frames + 1):
        path = str(paths["noisy"]).replace("####", f"{t:04d}")
        image = exr.read_exr(path)
        flat = planar or t in planar_frames
        pos, pref, _ = raycast(t, box=not flat, planar=flat)
        for layer, values in (("Position", pos), ("Pref", pref)):
            part, names = image.locate(L + layer)
            image.set_channels(names[:3], values.astype(np.float32), part.index)
        part, names = image.locate(L + "Vector")
        image.set_channels(names, np.zeros((4, H, W), np.float32), part.index)
        exr.write_exr_atomic(image, path)
    return paths["noisy"]


def settings(tmp_path, noisy, **kw):
    kw.setdefault("zero_motion", "camera")
    return Settings(input=str(noisy), output=str(tmp_path / "o" / "o.####.exr"), radius=1,
                    passes=[L + "Combined"], ident=L + "Pref", motion=L + "Vector",
                    motion_convention="cycles", **kw).validate()


def frame(s, t):
    """Frame t's inputs as a run reads them (the plan with the shot's cameras, quieten.shot.run)."""
    job = make_job(s)
    image = exr.read_exr(job.inp.path(t))
    plan = make_plan(s, image, image.path)
    plan = dataclasses.replace(plan, cameras=ShotCameras(
        job.inp, frozenset(job.shot) & frozenset(job.existing), job.step, plan.position))
    return plan, load_frame(plan, s, job.inp, t, image=image)


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("camera_motion")
    return tmp, write_shot(tmp)


def test_estimated_vectors_are_the_analytic_ones(shot):
    tmp, noisy = shot
    _, fi = frame(settings(tmp, noisy), 3)
    assert fi.estimate is not None and fi.estimate.why is None
    box = raycast(3)[2]
    for vec, ok, other in ((fi.backward, fi.backward_valid, 2), (fi.forward, fi.forward_valid, 4)):
        assert ok.all()   # every pixel: static geometry, the box (as if static) and the sky
        assert np.abs(vec - analytic(3, other))[:, ~box].max() < TOL
    # the box gets where it would be if it stood still: off its true motion
    assert np.abs(fi.backward - analytic(3, 2))[:, box].max() > 1.0


def test_first_and_last_frames_have_no_motion_out_of_the_shot(shot):
    tmp, noisy = shot
    _, first = frame(settings(tmp, noisy), 1)
    _, last = frame(settings(tmp, noisy), FRAMES)
    assert not first.backward_valid.any() and not first.backward.any() and first.forward_valid.all()
    assert not last.forward_valid.any() and not last.forward.any() and last.backward_valid.all()
    assert first.estimate.why is None and last.estimate.why is None   # no log line: the shot ends


def test_the_moving_box_is_rejected_by_the_identifier(shot):
    tmp, noisy = shot
    s = settings(tmp, noisy)
    fis = [frame(s, t)[1] for t in (2, 3, 4)]
    box = raycast(3)[2]
    values = np.stack([f.passes[L + "Combined"] for f in fis])
    ident = np.stack([f.ident for f in fis])
    _, valid = temporal_gather(values, np.ones(3, bool), np.stack([f.forward for f in fis]),
                               np.stack([f.forward_valid for f in fis]),
                               np.stack([f.backward for f in fis]),
                               np.stack([f.backward_valid for f in fis]), ident,
                               ident_threshold=s.id_threshold,
                               ident_relative=GatherOptions().ident_relative)   # the run's
    assert box.sum() > 20 and not valid[0][box].any() and not valid[2][box].any()
    # the true motion (the box's own included) is accepted on the box, and wherever the world
    # is static the estimate keeps exactly the samples the true motion keeps
    true = [{d: analytic(t, t + k) for d, k in (("forward", 1), ("backward", -1))} for t in (2, 3, 4)]
    _, truth = temporal_gather(values, np.ones(3, bool), np.stack([v["forward"] for v in true]),
                               None, np.stack([v["backward"] for v in true]), None, ident,
                               ident_threshold=s.id_threshold,
                               ident_relative=GatherOptions().ident_relative)
    assert truth[0][box].any() and truth[2][box].any()
    assert valid[0][~box].tolist() == truth[0][~box].tolist()
    assert valid[2][~box].tolist() == truth[2][~box].tolist()


def test_a_degenerate_fit_leaves_the_frame_without_motion(tmp_path, caplog):
    noisy = write_shot(tmp_path, planar=True)   # the wall alone: a plane, no camera can be told
    with caplog.at_level(logging.INFO, logger="quieten.shot.cameras"):
        _, fi = frame(settings(tmp_path, noisy), 3)
    assert "degenerate" in fi.estimate.why
    for name in ("forward", "forward_valid", "backward", "backward_valid"):
        assert not getattr(fi, name).any()
    lines = [r for r in caplog.records if r.name == "quieten.shot.cameras"]
    assert len(lines) == 1 and "previous and next frame" in lines[0].getMessage()


def test_a_poor_neighbour_loses_its_direction_alone(tmp_path, caplog):
    noisy = write_shot(tmp_path, planar_frames=(4,))
    with caplog.at_level(logging.INFO, logger="quieten.shot.cameras"):
        _, fi = frame(settings(tmp_path, noisy), 3)
    assert "frame 4" in fi.estimate.why and "degenerate" in fi.estimate.why
    assert not fi.forward_valid.any() and not fi.forward.any() and fi.backward_valid.all()
    lines = [r.getMessage() for r in caplog.records if r.name == "quieten.shot.cameras"]
    assert len(lines) == 1 and "towards the next frame" in lines[0]


def test_bands_and_chunks_give_the_whole_runs_bits(shot):
    tmp, noisy = shot
    s = settings(tmp, noisy)
    plan, fi = frame(s, 3)
    whole = dataclasses.replace(fi)
    fi.release_planes(keep_guides=False, bands=True)
    for y0, rows in ((0, 9), (5, 13), (20, 16), (60, 1)):
        a, b = whole.band(y0, rows), band_inputs(plan, s, fi, y0, rows)
        for name in ("forward", "forward_valid", "backward", "backward_valid"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), (name, y0)
    # a chunk starting mid-shot (its own plan, its own cameras) reads frame 3's neighbours too
    _, other = frame(dataclasses.replace(s, frames="3-4").validate(), 3)
    for name in ("forward", "forward_valid", "backward", "backward_valid"):
        assert getattr(other, name).tobytes() == getattr(whole, name).tobytes()


def test_a_run_in_bands_or_chunks_writes_the_whole_runs_bits(shot, device, caplog):
    # the pipeline end to end: frame 3 denoised whole, in bands of 50 rows (6 rows each beside
    # the halo) and as a chunk of its own; the header says the motion was estimated, and the
    # memory bound counts the neighbour's file decoded for its camera
    tmp, noisy = shot
    outs = []
    for name, frames, rows in (("whole", "2-4", None), ("bands", "2-4", 50), ("chunk", "3", None)):
        s = dataclasses.replace(settings(tmp, noisy), frames=frames,
                                output=str(tmp / name / "o.####.exr")).validate()
        with caplog.at_level(logging.INFO, logger="quieten.shot.run"):
            assert ShotDenoiser(s, device, band_rows=rows).run(lambda *a: None).complete
        assert "a neighbour read for its camera" in caplog.text
        image = exr.read_exr(FramePattern(s.output).path(3))
        outs.append(image.get_pass(L + "Combined").tobytes())
        assert "Position" in str(image.parts[0].header[MOTION_ESTIMATED_ATTRIBUTE])
    assert outs[0] == outs[1] == outs[2]


def test_auto_refuses_and_names_the_camera(shot):
    tmp, noisy = shot
    with pytest.raises(BadInputError, match="--zero-motion camera"):
        frame(settings(tmp, noisy, zero_motion="auto"), 3)


@pytest.mark.parametrize("scale", [1e6, 1e-30])
def test_estimated_vectors_at_the_extremes(scale):
    # a world scaled as a whole (float32 positions, as read) is the same picture: the cameras
    # scale, the vectors do not (the fit works on normalised coordinates)
    ref, ok = camera.estimated_vectors(raycast(3)[0], camera.fit_now(raycast(3)[0]),
                                       camera.fit_now(raycast(4)[0]))
    pos, later = [(raycast(t)[0] * scale).astype(np.float32) for t in (3, 4)]
    v, good = camera.estimated_vectors(pos, camera.fit_now(pos), camera.fit_now(later))
    assert good.tolist() == ok.tolist() and np.abs(v - ref).max() < TOL


def test_estimated_vectors_on_odd_inputs():
    now = camera.fit_now(raycast(3)[0])
    later = camera.fit_now(raycast(4)[0])
    for pos in (np.zeros((3, 1, 1)), np.full((3, 1, 1), np.nan), np.full((3, 2, 3), np.inf)):
        v, ok = camera.estimated_vectors(pos, now, later)
        assert v.dtype == np.float32 and np.isfinite(v).all()
        assert ok.tolist() == (pos == 0).all(axis=0).tolist()   # only the sky at 1x1 zeros
    v, ok = camera.estimated_vectors(raycast(3)[0], now, None)
    assert not ok.any() and not v.any()
    bad = raycast(3)[0]
    bad[:, 7, 9] = [np.nan, 1.0, np.inf]
    v, ok = camera.estimated_vectors(bad, now, later)
    assert not ok[7, 9] and v[:, 7, 9].tolist() == [0.0, 0.0]
