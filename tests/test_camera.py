"""The world background's motion from the camera fitted to the Position pass (quieten.camera,
--zero-motion camera): on synthetic cameras with known matrices (translation, pan, roll, zoom)
the fitted background motion is the analytic infinite homography K' R' R^T K^-1 to 1e-3 px (the
fit is exact up to float rounding, so a larger error is a wrong fit, not noise); moving objects
do not pull it; degenerate inputs (a plane, too few or no geometry pixels, 1x1, NaN/Inf, random
positions) fall back with a reason; in the pipeline's inputs only the background's zero vectors
change, bands give the whole frame's bits and a frame's vectors do not depend on the chunk."""
import dataclasses

import numpy as np
import pytest

from quieten import camera, exr, motion, synthetic
from quieten.settings import Settings
from quieten.shot.inputs import band_inputs, load_frame
from quieten.shot.job import make_job
from quieten.shot.plan import make_plan

TOL = 1e-3   # px: the fit reproduces exact data to float rounding


def rotation(yaw=0.0, pitch=0.0, roll=0.0) -> np.ndarray:
    """World -> camera rotation (degrees) for a camera looking along +z, y down."""
    a, b, c = np.radians([yaw, pitch, roll])
    ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ rx @ ry


@dataclasses.dataclass
class Cam:
    f: float = 200.0
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    centre: tuple = (0.0, 0.0, 0.0)

    def k(self, h, w):
        return np.array([[self.f, 0, (w - 1) / 2], [0, self.f, (h - 1) / 2], [0, 0, 1.0]])

    def r(self):
        return rotation(self.yaw, self.pitch, self.roll)

    def matrix(self, h, w):
        r = self.r()
        return self.k(h, w) @ np.hstack([r, -(r @ np.asarray(self.centre))[:, None]])


MOVES = {  # the camera at t-1 and t+1 around Cam() at t
    "translation": (Cam(centre=(-0.2, 0.05, 0.1)), Cam(centre=(0.2, -0.05, -0.1))),
    "pan": (Cam(yaw=-2.0, pitch=0.5), Cam(yaw=2.0, pitch=-0.5)),
    "roll": (Cam(roll=-3.0), Cam(roll=3.0)),
    "zoom": (Cam(f=190.0), Cam(f=212.0)),
    "all": (Cam(f=195.0, yaw=1.0, roll=-1.0, centre=(0.1, 0, 0.2)),
            Cam(f=206.0, yaw=-1.5, pitch=1.0, roll=2.0, centre=(-0.1, 0.1, -0.2))),
}


def scene(h, w, prev, nxt, now=Cam(), sky=0.3, planar=False, dtype=np.float32):
    """Position (3, H, W) of a bumpy surface seen by ``now`` (0 on the top ``sky`` share of
    rows: the world background) and the internal vectors of static geometry to ``prev`` and
    ``nxt`` (0 on the background, as Cycles writes them)."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    if planar:
        depth = np.full((h, w), 6.0)
    else:
        depth = 5 + 1.5 * np.sin(xs / 5.0) + np.cos(ys / 4.0) + 2 * xs / max(w, 1)
    rays = np.linalg.inv(now.k(h, w)) @ np.stack([xs, ys, np.ones_like(xs)]).reshape(3, -1)
    world = (now.r().T @ (rays * depth.ravel())) + np.asarray(now.centre)[:, None]
    geo = (ys >= sky * h).ravel()
    vecs = []
    for cam in (nxt, prev):
        q = cam.matrix(h, w) @ np.vstack([world, np.ones(world.shape[1])])
        v = np.stack([q[0] / q[2] - xs.ravel(), q[1] / q[2] - ys.ravel()])
        vecs.append(np.where(geo, v, 0.0).reshape(2, h, w).astype(np.float32))
    pos = np.where(geo, world, 0.0).reshape(3, h, w).astype(dtype)
    return pos, vecs[0], vecs[1], geo.reshape(h, w)


def analytic(h, w, other, now=Cam()):
    """Internal vectors of points at infinity from ``now`` to ``other``: K' R' R^T K^-1."""
    hom = other.k(h, w) @ other.r() @ now.r().T @ np.linalg.inv(now.k(h, w))
    return camera.background_vectors(hom, (h, w))[0]


def _fit(pos, fwd, bwd):
    # the masks the pipeline gives (--zero-motion invalid): exactly-zero vectors unknown
    ok = lambda v: motion.validity(v) & ~(v == 0).all(axis=0)
    return camera.fit_camera(pos, bwd, ok(bwd), fwd, ok(fwd))


@pytest.mark.parametrize("move", sorted(MOVES))
def test_fitted_background_motion_is_the_analytic_one(move):
    h, w = 45, 61   # odd sizes
    prev, nxt = MOVES[move]
    pos, fwd, bwd, geo = scene(h, w, prev, nxt)
    fit = _fit(pos, fwd, bwd)
    assert fit.why is None, fit.describe()
    assert fit.now.error < TOL and fit.now.inliers > 0.99
    for hom, cam in ((fit.backward, prev), (fit.forward, nxt)):
        got, ok = camera.background_vectors(hom, (h, w))
        assert ok.all()
        assert np.abs(got - analytic(h, w, cam)).max() < TOL
    if move == "translation":   # points at infinity do not move with a translating camera
        assert np.abs(camera.background_vectors(fit.backward, (h, w))[0]).max() < TOL


def test_moving_objects_and_depth_edges_do_not_pull_the_fit():
    h, w = 60, 80
    prev, nxt = MOVES["pan"]
    pos, fwd, bwd, geo = scene(h, w, prev, nxt)
    fwd[:, 30:45, 10:40] += np.float32(3.5)   # an object moving on its own (a fifth of the geometry)
    bwd[:, 30:45, 10:40] -= np.float32(2.0)
    rows = np.arange(h) % 7 == 0               # mixed edge pixels: a position between two surfaces
    pos[:, rows, :] *= np.float32(1.3)
    fit = _fit(pos, fwd, bwd)
    assert fit.why is None, fit.describe()
    got = camera.background_vectors(fit.backward, (h, w))[0]
    assert np.abs(got - analytic(h, w, prev)).max() < TOL


def test_mixed_vectors_at_thin_geometry_do_not_pull_the_fit():
    # a fence of 1-px bars: a pixel's vector is a mean over its samples (bar and wall behind)
    # while its Position is its centre's alone, on every 6th column
    h, w = 50, 70
    prev, nxt = MOVES["all"]
    pos, fwd, bwd, geo = scene(h, w, prev, nxt)
    bars = (np.arange(w) % 6 == 0)
    for v in (fwd, bwd):
        v[:, :, bars] = np.where(geo[None][:, :, bars], 0.5 * v[:, :, bars] + 1.5, 0.0)
    fit = _fit(pos, fwd, bwd)
    assert fit.why is None, fit.describe()
    assert fit.previous.error < TOL and fit.next.error < TOL
    for hom, cam in ((fit.backward, prev), (fit.forward, nxt)):
        assert np.abs(camera.background_vectors(hom, (h, w))[0] - analytic(h, w, cam)).max() < TOL


def test_half_float_positions_fit_within_the_bound():
    # Cycles writes Position as half: the fit is judged good, and its motion close to the truth
    h, w = 90, 160
    prev, nxt = MOVES["all"]
    pos, fwd, bwd, _ = scene(h, w, prev, nxt, dtype=np.float16)
    fit = _fit(pos.astype(np.float32), fwd, bwd)
    assert fit.why is None, fit.describe()
    assert np.abs(camera.background_vectors(fit.forward, (h, w))[0] - analytic(h, w, nxt)).max() < 0.1


def _why(pos, fwd, bwd):
    fit = _fit(pos, fwd, bwd)
    assert fit.backward is None and fit.forward is None and fit.why
    return fit.why


def test_degenerate_inputs_fall_back_with_a_reason():
    prev, nxt = MOVES["pan"]
    pos, fwd, bwd, _ = scene(40, 50, prev, nxt, planar=True)
    assert "degenerate" in _why(pos, fwd, bwd)
    pos, fwd, bwd, _ = scene(40, 50, prev, nxt, sky=1.0)   # all background
    assert "0 geometry pixel" in _why(pos, fwd, bwd)
    pos, fwd, bwd, _ = scene(40, 50, prev, nxt, sky=0.98)  # one row of geometry: too few
    assert "geometry pixel" in _why(pos, fwd, bwd)
    pos, fwd, bwd, _ = scene(1, 1, prev, nxt, sky=0.0)
    assert "1 geometry pixel" in _why(pos, fwd, bwd)
    rng = np.random.default_rng(1)
    pos, fwd, bwd, _ = scene(40, 50, prev, nxt)
    noise = rng.uniform(1, 10, pos.shape).astype(np.float32)   # positions of no camera
    assert _why(noise, fwd, bwd)
    zeros = np.zeros_like(fwd)   # no vector anywhere (motion blur): no previous/next camera
    assert "camera" in _why(pos, zeros, zeros)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_positions(bad):
    prev, nxt = MOVES["roll"]
    pos, fwd, bwd, _ = scene(40, 50, prev, nxt)
    some = pos.copy()
    some[:, 20:25, ::3] = bad                  # a few: ignored
    some[1, 30, 7] = bad
    fit = _fit(some, fwd, bwd)
    assert fit.why is None, fit.describe()
    assert np.abs(camera.background_vectors(fit.backward, (40, 50))[0]
                  - analytic(40, 50, prev)).max() < TOL
    assert "geometry pixel" in _why(np.full_like(pos, bad), fwd, bwd)   # all: no geometry


def test_hdr_scale_positions():
    # a scene 1e6 or 1e-30 scene units across: the normalised fit does not care about scale
    pos, fwd, bwd, _ = scene(40, 50, MOVES["pan"][0], MOVES["pan"][1])
    for scale in (1e6, 1e-30):
        fit = _fit((pos.astype(np.float64) * scale), fwd, bwd)
        assert fit.why is None, (scale, fit.describe())
        assert np.abs(camera.background_vectors(fit.backward, (40, 50))[0]
                      - analytic(40, 50, MOVES["pan"][0])).max() < TOL


def test_non_finite_positions_are_not_background(tmp_path):
    # in the pipeline a NaN/Inf position with a zero vector stays unknown, not moved as sky
    noisy, (prev, nxt, geo) = _shot(tmp_path, frames=3)
    path = str(noisy).replace("####", "0002")
    image = exr.read_exr(path)
    part, names = image.locate(L + "Position")
    pos = image.get_channels(names, part.index)
    pos[:, 0, :5] = np.nan          # on the background
    pos[:, 0, 5:9] = np.inf
    image.set_channels(names, pos, part.index)
    exr.write_exr_atomic(image, path)
    _, fi, _ = _frame(_settings(tmp_path, noisy))
    assert fi.camera.why is None
    assert (fi.backward_valid[0, :9] == 0).all() and (fi.backward_valid[0, 9:] == 1).all()


def test_a_point_behind_the_other_camera_is_invalid():
    # a 100 degree turn: part of the view at t is behind the camera at t-1
    hom = Cam(yaw=100.0).k(20, 30) @ rotation(100.0) @ np.linalg.inv(Cam().k(20, 30))
    v, ok = camera.background_vectors(hom, (20, 30))
    assert not ok.all() and np.isfinite(v).all() and (v[:, ~ok] == 0).all()


def test_static_vectors_from_each_frames_own_camera():
    # what scripts/camera_vectors.py writes for a shot without vectors: P_t and P_t+1 each from
    # its own frame's Position, static geometry projected, the background by the homography
    h, w = 41, 57
    prev, nxt = MOVES["all"]
    pos, fwd, bwd, geo = scene(h, w, prev, nxt)
    now = camera.fit_now(pos)
    later = camera.fit_now(scene(h, w, Cam(), Cam(), now=nxt)[0])
    assert now.problem() is None and later.problem() is None
    got = camera.estimated_vectors(pos, now, later)[0]
    assert np.abs(got[:, geo] - fwd[:, geo]).max() < TOL
    assert np.abs(got[:, ~geo] - analytic(h, w, nxt)[:, ~geo]).max() < TOL
    assert not camera.estimated_vectors(pos, now, None)[0].any()
    assert camera.fit_now(np.zeros((3, 1, 1), np.float32)) is None
    bad = pos.copy()
    bad[:, -1, -1] = np.nan
    assert camera.estimated_vectors(bad, now, later)[0][:, -1, -1].tolist() == [0.0, 0.0]


# --- in the pipeline's inputs -------------------------------------------------------------

L = "ViewLayer."


def _shot(tmp_path, frames=4, h=36, w=52, planar=False, move="pan"):
    """A Cycles-layout synthetic shot whose Position and Vector passes are a camera scene's."""
    shot = synthetic.make_shot(w, h, frames, camera="pan", spp=4, seed=5)
    paths = shot.write(tmp_path, "c.####.exr", layout="cycles", reference=False, truth=False,
                       guides=True)
    prev, nxt = MOVES[move]
    pos, fwd, bwd, geo = scene(h, w, prev, nxt, planar=planar)
    for f in range(1, frames + 1):
        path = str(paths["noisy"]).replace("####", f"{f:04d}")
        image = exr.read_exr(path)
        part, names = image.locate(L + "Position")
        image.set_channels(names, pos, part.index)
        part, names = image.locate(L + "Vector")
        image.set_channels(names, motion.from_internal("cycles", fwd, bwd), part.index)
        exr.write_exr_atomic(image, path)
    return paths["noisy"], (prev, nxt, geo)


def _settings(tmp_path, noisy, **kw):
    return Settings(input=str(noisy), output=str(tmp_path / "o" / "o.####.exr"), radius=1,
                    passes=[L + "Combined"], ident=L + "Pref", motion=L + "Vector",
                    motion_convention="cycles", **kw).validate()


def _frame(s, frame=2):
    job = make_job(s)
    image = exr.read_exr(job.inp.path(frame))
    plan = make_plan(s, image, image.path)
    return plan, load_frame(plan, s, job.inp, frame, image=image), job


def test_inputs_move_only_the_backgrounds_zero_vectors(tmp_path):
    noisy, (prev, nxt, geo) = _shot(tmp_path)
    h, w = geo.shape
    plan, cam, _ = _frame(_settings(tmp_path, noisy))             # auto: camera
    assert plan.position == L + "Position" and cam.camera.why is None
    _, inv, _ = _frame(_settings(tmp_path, noisy, zero_motion="invalid"))
    assert inv.camera is None
    for vec, ok, other in (("backward", "backward_valid", prev), ("forward", "forward_valid", nxt)):
        a, b = getattr(cam, vec), getattr(inv, vec)
        assert (getattr(inv, ok)[~geo] == 0).all() and (getattr(cam, ok)[~geo] == 1).all()
        assert np.abs(a[:, ~geo] - analytic(h, w, other)[:, ~geo]).max() < TOL
        assert a[:, geo].tobytes() == b[:, geo].tobytes()   # the geometry's vectors untouched
        assert getattr(cam, ok)[geo].tobytes() == getattr(inv, ok)[geo].tobytes()


def test_a_bad_fit_keeps_todays_behaviour(tmp_path):
    noisy, _ = _shot(tmp_path, planar=True)
    _, cam, _ = _frame(_settings(tmp_path, noisy))
    _, inv, _ = _frame(_settings(tmp_path, noisy, zero_motion="invalid"))
    assert "degenerate" in cam.camera.why
    for name in ("forward", "forward_valid", "backward", "backward_valid"):
        assert getattr(cam, name).tobytes() == getattr(inv, name).tobytes()


def test_no_position_layer_or_position_none(tmp_path):
    noisy, _ = _shot(tmp_path)
    plan, _, _ = _frame(_settings(tmp_path, noisy, position="none"))
    assert plan.position is None
    from quieten.errors import BadInputError
    with pytest.raises(BadInputError, match="Position"):
        _frame(_settings(tmp_path, noisy, zero_motion="camera", position=L + "NoSuchLayer"))
    plan, _, _ = _frame(_settings(tmp_path, noisy, zero_motion="trust"))
    assert plan.position is None
    with pytest.raises(BadInputError, match="needs 3"):
        _frame(_settings(tmp_path, noisy, position=L + "Object Index"))


def test_bands_and_chunks_give_the_whole_frames_bits(tmp_path):
    noisy, _ = _shot(tmp_path, frames=4)
    s = _settings(tmp_path, noisy)
    plan, fi, job = _frame(s, 3)
    whole = dataclasses.replace(fi)
    fi.release_planes(keep_guides=False, bands=True)
    for y0, rows in ((0, 9), (5, 13), (20, 16), (35, 1)):
        a, b = whole.band(y0, rows), band_inputs(plan, s, fi, y0, rows)
        for name in ("forward", "forward_valid", "backward", "backward_valid"):
            assert getattr(a, name).tobytes() == getattr(b, name).tobytes(), (name, y0)
    # a chunk starting at frame 3 (its own plan from its own first frame) reads the same bits
    chunk = dataclasses.replace(s, frames="3-4").validate()
    _, other, _ = _frame(chunk, 3)
    for name in ("forward", "forward_valid", "backward", "backward_valid"):
        assert getattr(other, name).tobytes() == getattr(whole, name).tobytes()
