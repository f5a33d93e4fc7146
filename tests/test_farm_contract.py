"""The farm contract (docs/farm.md): a frame's output is a function of its own window (its 2r+1
input frames), the settings and the device, and of nothing derived from the run.

One equality matrix: a whole-shot run against chunks, a resumed run (--skip-existing), bands
(--max-memory), `quieten farm` on a local Dask cluster (TLS) and a retried chunk; on a synthetic
shot with every layer of a Cycles render (quieten.synthetic, layout 'cycles', guides=True) and on
crops of the Cycles shots in ../shared/data/cycles (skipped when absent). The bound of every cell
is equality of the output files' bytes: same device (PoCL here), same settings, so nothing may
differ. The full cross of modes runs for the defaults; every other option (guides, demodulation,
OIDN, the confidence AOV, acceptance off, bilinear reads, each preset) runs whole vs chunks, the
mode that broke in issue 12, to keep the file within a few tens of seconds on 2 cores.

Then one test per defect of issue 12 (each failed on the code before the fix): --id-mode auto per
window, --overwrite-input with chunks and with --skip-existing, --skip-existing on incomplete or
foreign outputs, live writers' temp files, missing handle frames, a failed attempt's report, and
the cluster's network exposure.
"""
import dataclasses
import os
import shutil
import subprocess
import sys
import time

import numpy as np
import OpenEXR
import pytest

from quieten import atomic, errors, exr, farm, synthetic
from quieten.errors import BadInputError
from quieten.frames import FramePattern
from quieten.shot.job import MISSING_HANDLES_ATTRIBUTE
from quieten.shot.run import denoise
from quieten.presets import PRESET_NAMES, apply_preset
from quieten.settings import Settings

from cycles_crops import crop_shot

L = "ViewLayer."
FRAMES = 7
CHUNKS = ["1-3", "4-5", "6-7"]      # radius 2: every chunk reads handles on both sides
BASE = dict(passes=[L + "Combined"], motion=L + "Vector", motion_convention="cycles",
            ident=L + "Pref")


# ------------------------------------------------------------------------------ helpers
def _bytes(pattern, frames):
    p = FramePattern(pattern)
    return {f: p.path(f).read_bytes() for f in frames}


def _assert_same(a, b, frames, what):
    got, want = _bytes(b, frames), _bytes(a, frames)
    bad = [f for f in frames if got[f] != want[f]]
    assert not bad, f"{what}: frame(s) {bad} differ from the whole-shot run"


def _pixels(path):
    f = OpenEXR.File(str(path), separate_channels=True)
    return {(i, n): c.pixels.tobytes() for i, p in enumerate(f.parts) for n, c in p.channels.items()}


def _settings(shot, out, **kw):
    return Settings(input=str(shot), output=str(out), **{**BASE, **kw})


def _run_chunks(base: Settings, device, chunks=CHUNKS):
    for c in chunks:
        res = denoise(dataclasses.replace(base, frames=c), device=device)
        assert res.complete


@pytest.fixture(scope="module")
def cyc_shot(tmp_path_factory):
    """40x64, 7 frames, pan, every Cycles layer the scene defines (Combined, Vector, Pref,
    Object Index, Denoising Albedo/Normal, Normal, Position), half like Blender's repack."""
    d = tmp_path_factory.mktemp("contract")
    s = synthetic.make_shot(40, 64, FRAMES, camera="pan", spp=8, seed=5)
    return s.write(d, "c.####.exr", layout="cycles", half=True, guides=True,
                   reference=False, truth=False)["noisy"]


@pytest.fixture(scope="module")
def whole(cyc_shot, tmp_path_factory, device):
    out = tmp_path_factory.mktemp("whole") / "o.####.exr"
    res = denoise(_settings(cyc_shot, out), device=device)
    assert res.written == list(range(1, FRAMES + 1))
    return out


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """A CA and one certificate it signs (for 127.0.0.1), made with the openssl CLI."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not found")
    d = tmp_path_factory.mktemp("tls")
    run = lambda *a: subprocess.run(["openssl", *a], cwd=d, check=True, capture_output=True)
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
        "-days", "2", "-subj", "/CN=quieten-test-ca")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "node.key", "-out", "node.csr",
        "-subj", "/CN=127.0.0.1")
    (d / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    run("x509", "-req", "-in", "node.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", "node.pem", "-days", "2", "-extfile", "ext.cnf")
    return {"ca": str(d / "ca.pem"), "cert": str(d / "node.pem"), "key": str(d / "node.key")}


@pytest.fixture(scope="module")
def tls_cluster(certs):
    """A two-process LocalCluster that speaks TLS only (scheduler, workers and client)."""
    distributed = pytest.importorskip("distributed")
    from distributed.security import Security
    sec = Security(tls_ca_file=certs["ca"], tls_scheduler_cert=certs["cert"],
                   tls_scheduler_key=certs["key"], tls_worker_cert=certs["cert"],
                   tls_worker_key=certs["key"], tls_client_cert=certs["cert"],
                   tls_client_key=certs["key"], require_encryption=True)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  protocol="tls://", host="127.0.0.1", security=sec,
                                  dashboard_address=None) as c:
        yield c


def _farm(settings, cluster, certs, chunk_size=3, retries=1):
    s = dataclasses.replace(settings, tls_ca=certs["ca"], tls_cert=certs["cert"],
                            tls_key=certs["key"])
    res = farm.run_farm(s, chunk_size, scheduler=cluster.scheduler_address, retries=retries)
    assert res.ok, [c.error for c in res.failed]
    return res


def _retried(settings, device, monkeypatch):
    """Chunks as `quieten farm` runs them (farm.run_chunk), the middle one failing on its first
    attempt after it wrote its first frame, then retried."""
    assert farm.run_chunk(dataclasses.replace(settings), 1, CHUNKS[0], 1)["ok"]
    real = exr._write_file

    def fail_on_5(image, filename):
        if os.path.basename(filename).startswith(atomic.TEMP_PREFIX + "o.0005.exr."):
            raise OSError(28, "No space left on device")
        return real(image, filename)
    monkeypatch.setattr(exr, "_write_file", fail_on_5)
    first = farm.run_chunk(settings, 2, CHUNKS[1], 1)
    monkeypatch.setattr(exr, "_write_file", real)
    # the failed attempt reports the frame it did write (issue 12, defect 8)
    assert not first["ok"] and first["exit_code"] == errors.EXIT_IO
    assert first["written"] == [4], first
    again = farm.run_chunk(settings, 2, CHUNKS[1], 2)
    assert again["ok"] and again["written"] == [5] and again["skipped"] == [4], again
    assert farm.run_chunk(settings, 3, CHUNKS[2], 1)["ok"]


@pytest.fixture(autouse=True)
def _one_device(device, monkeypatch):
    # farm.run_chunk called in this process opens its device once per thread: reuse the session's
    monkeypatch.setattr(farm, "_worker_device", lambda spec: device)


# ----------------------------------------------------------------- the matrix: defaults
MODES = ["chunks", "resumed", "banded", "farm", "retried"]


@pytest.mark.parametrize("mode", MODES)
def test_defaults_every_mode_writes_the_whole_runs_bytes(mode, cyc_shot, whole, tmp_path,
                                                         device, request, monkeypatch):
    out = tmp_path / "o.####.exr"
    s = _settings(cyc_shot, out)
    frames = list(range(1, FRAMES + 1))
    if mode == "chunks":
        _run_chunks(s, device)
    elif mode == "resumed":
        # frames 1-3 already written by a whole-shot run (killed), then all with --skip-existing
        out.parent.mkdir(exist_ok=True)
        for f in (1, 2, 3):
            shutil.copy(FramePattern(whole).path(f), FramePattern(out).path(f))
        res = denoise(dataclasses.replace(s, skip_existing=True), device=device)
        assert res.skipped == [1, 2, 3] and res.written == [4, 5, 6, 7]
    elif mode == "banded":
        # 1.75 MiB holds 50 rows of this shot (stage 4's NLM work buffers and stage 2b's row
        # planes included), its halo needs 45: two bands with halos over 64 rows
        res = denoise(dataclasses.replace(s, max_device_memory="1.75M"), device=device)
        assert res.plan is not None and res.complete
    elif mode == "farm":
        cluster, certs = request.getfixturevalue("tls_cluster"), request.getfixturevalue("certs")
        res = _farm(s, cluster, certs)
        assert res.written == frames and [c.spec for c in res.chunks] == ["1-3", "4-6", "7"]
        # a retry of the whole farm: every frame kept, bytes unchanged
        again = _farm(dataclasses.replace(s, skip_existing=True), cluster, certs)
        assert again.written == [] and again.skipped == frames
    elif mode == "retried":
        _retried(s, device, monkeypatch)
    _assert_same(whole, out, frames, mode)


def test_banded_run_really_runs_in_bands(cyc_shot, tmp_path, device, caplog):
    with caplog.at_level("INFO", logger="quieten"):
        denoise(_settings(cyc_shot, tmp_path / "o.####.exr", max_device_memory="1.75M", frames="4"),
                device=device)
    assert "frames processed in bands of" in caplog.text


def test_the_log_says_where_each_shot_level_choice_comes_from(cyc_shot, tmp_path, device,
                                                              caplog):
    with caplog.at_level("INFO", logger="quieten"):
        denoise(_settings(cyc_shot, tmp_path / "o.####.exr", frames="4", shot_range="1-7"),
                device=device)
    assert "guide bandwidths: computed for each frame from the mean spread over its own window" \
        in caplog.text
    assert "shot range 1-7 (step 1) from the settings" in caplog.text
    # the default --id-mode auto is decided per frame (a TOML from `config --init` fixes it)
    assert "match mode auto: decided for each frame from its own window" in caplog.text


# ------------------------------------------------------------ the matrix: every option
def _options(cyc_shot):
    opts = {
        "guides": dict(guides=[L + "Denoising Albedo", L + "Denoising Normal", L + "Position"]),
        "demodulate": dict(demodulate=L + "Denoising Albedo"),
        "finish-oidn": dict(finish="oidn", finish_quality="fast"),
        "confidence-aov": dict(confidence_aov=True),
        "accept-off": dict(accept="off"),
        "read-bilinear": dict(read="bilinear"),
        "hidden-frames": dict(hidden_frames=1),
        # any layer in 0..1 exercises --seen-through's path (the shot has no Transmission Color)
        "seen-through": dict(seen_through=L + "Denoising Albedo"),
        "id-auto-object-index": dict(ident=L + "Object Index", id_mode="auto"),
    }
    for name in PRESET_NAMES:
        opts[f"preset-{name}"] = {"preset": name}
    return opts


OPTIONS = list(_options(None))


@pytest.mark.parametrize("option", OPTIONS)
def test_every_option_chunks_write_the_whole_runs_bytes(option, cyc_shot, tmp_path, device):
    kw = _options(cyc_shot)[option]
    if kw.get("finish") == "oidn":
        pytest.importorskip("pyoidn", reason="--finish oidn needs pyoidn (quieten[oidn])")
    s = _settings(cyc_shot, tmp_path / "whole" / "o.####.exr")
    if "preset" in kw:
        s = apply_preset(s, kw["preset"])
    else:
        s = dataclasses.replace(s, **kw)
    denoise(s, device=device)
    chunked = dataclasses.replace(s, output=str(tmp_path / "chunks" / "o.####.exr"))
    _run_chunks(chunked, device)
    _assert_same(s.output, chunked.output, list(range(1, FRAMES + 1)), option)


# ----------------------------------------------------------------- the Cycles shots (crops)
@pytest.mark.parametrize("name", ["fast_object", "dynamic_light"])
def test_cycles_crops_chunks_and_resume_write_the_whole_runs_bytes(name, shared_data, tmp_path,
                                                                   device):
    src = shared_data / "cycles" / name / "noisy_016spp" / f"{name}.####.exr"
    if not FramePattern(src).existing_frames():
        pytest.skip(f"{src} not found")
    shot = tmp_path / "crop" / "c.####.exr"
    crop_shot(src, shot, range(3, 10), 140, 70, 48, 40)
    kw = dict(shot_range="3-9")
    s = _settings(shot, tmp_path / "whole" / "o.####.exr", **kw)
    denoise(s, device=device)
    frames = list(range(3, 10))
    chunked = dataclasses.replace(s, output=str(tmp_path / "chunks" / "o.####.exr"))
    _run_chunks(chunked, device, ["3-5", "6-7", "8-9"])
    _assert_same(s.output, chunked.output, frames, f"{name} chunks")
    resumed = dataclasses.replace(s, output=str(tmp_path / "resumed" / "o.####.exr"))
    denoise(dataclasses.replace(resumed, frames="3-5"), device=device)
    res = denoise(dataclasses.replace(resumed, skip_existing=True), device=device)
    assert res.skipped == [3, 4, 5] and res.written == [6, 7, 8, 9]
    _assert_same(s.output, resumed.output, frames, f"{name} resumed")


# --------------------------------------------------------------------- defect 1: id auto
def test_id_mode_auto_is_decided_per_window_not_by_the_runs_first_frame(tmp_path, device):
    s = synthetic.make_shot(40, 32, FRAMES, camera="pan", spp=8, seed=9)
    shot = s.write(tmp_path, "i.####.exr", layout="cycles", guides=True, reference=False,
                   truth=False)["noisy"]
    # one NaN in frame 4's integer object index: windows holding frame 4 match by distance
    p4 = FramePattern(shot).path(4)
    f = OpenEXR.File(str(p4), separate_channels=True)
    idx = next(p for p in f.parts if p.name() == L + "Object Index")
    ch = idx.channels[L + "Object Index.X"]
    ch.pixels[5, 7] = np.nan
    f.write(str(p4))
    # a threshold of 1.5 makes distance matching accept neighbouring ids (0 vs 1), so the two
    # modes differ visibly on this shot
    # (no guides: this test isolates the identifier mode from the guide bandwidths)
    st = _settings(shot, tmp_path / "w" / "o.####.exr", ident=L + "Object Index", id_mode="auto",
                   id_threshold=1.5, guides=[])
    denoise(st, device=device)
    chunked = dataclasses.replace(st, output=str(tmp_path / "c" / "o.####.exr"))
    _run_chunks(chunked, device, ["1-3", "4-7"])   # the second chunk starts at the NaN frame
    _assert_same(st.output, chunked.output, list(range(1, FRAMES + 1)), "id-mode auto")
    # and the choice is the window's: frame 7's window (5..7) is all integer, so it equals a
    # run with exact matching; frame 4's equals a run with distance matching
    for mode, frame in (("exact", 7), ("distance", 4)):
        fixed = dataclasses.replace(st, id_mode=mode, output=str(tmp_path / mode / "o.####.exr"),
                                    frames=str(frame))
        denoise(fixed, device=device)
        # pixels, not bytes: the header records id_mode auto in one, the mode in the other
        assert _pixels(FramePattern(st.output).path(frame)) == \
            _pixels(FramePattern(fixed.output).path(frame)), f"frame {frame} vs {mode}"
    # the two modes really differ on this shot's frame 4 (else the check above shows nothing)
    exact4 = dataclasses.replace(st, id_mode="exact", output=str(tmp_path / "e4" / "o.####.exr"),
                                 frames="4")
    denoise(exact4, device=device)
    assert _pixels(FramePattern(exact4.output).path(4)) != _pixels(FramePattern(st.output).path(4))


# ------------------------------------------------------------- defects 3, 4: overwrite-input
def _copy_shot(shot, dst, frames=range(1, FRAMES + 1)):
    dst.mkdir(parents=True, exist_ok=True)
    for f in frames:
        shutil.copy(FramePattern(shot).path(f), dst / FramePattern(shot).path(f).name)
    return dst / FramePattern(shot).pattern.rsplit("/", 1)[-1]


def test_overwrite_input_refuses_a_chunk_and_an_already_denoised_input(cyc_shot, whole,
                                                                       tmp_path, device):
    shot = _copy_shot(cyc_shot, tmp_path / "in")
    s = _settings(shot, shot, overwrite_input=True)
    before = _bytes(shot, range(1, FRAMES + 1))
    # a chunk reads handle frames that another chunk may already have replaced
    with pytest.raises(BadInputError, match=r"--overwrite-input: frame\(s\) 4-5 are read as "
                                            r"handles"):
        denoise(dataclasses.replace(s, frames="1-3"), device=device)
    assert _bytes(shot, range(1, FRAMES + 1)) == before  # nothing replaced
    # the whole shot in one run is safe: every frame is read before it is replaced
    denoise(s, device=device)
    assert _bytes(shot, range(1, FRAMES + 1)) == _bytes(whole, range(1, FRAMES + 1))
    # run again (a requeued task): the inputs are now quieten outputs, refused
    with pytest.raises(BadInputError, match="written by quieten"):
        denoise(s, device=device)
    with pytest.raises(BadInputError, match="--overwrite-input is refused"):
        farm.run_farm(s, 3)


def test_overwrite_input_with_skip_existing_exits_2(cyc_shot, tmp_path):
    shot = _copy_shot(cyc_shot, tmp_path / "in")
    run = subprocess.run([sys.executable, "-m", "quieten", "denoise", str(shot), "-o", str(shot),
                          "--pass", L + "Combined", "--overwrite-input", "--skip-existing"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == errors.EXIT_BAD_INPUT, run.stderr
    assert "--skip-existing: cannot be combined with --overwrite-input" in run.stderr


# ------------------------------------------------------------- defect 5: skip-existing
def test_skip_existing_redoes_incomplete_and_foreign_outputs(cyc_shot, whole, tmp_path, device,
                                                             caplog):
    out = tmp_path / "o.####.exr"
    pat = FramePattern(out)
    denoise(_settings(cyc_shot, out), device=device)
    pat.path(2).write_bytes(b"")                                 # 0 bytes
    data = pat.path(3).read_bytes()
    pat.path(3).write_bytes(data[:len(data) - 200])              # last chunk cut off
    shutil.copy(FramePattern(cyc_shot).path(4), pat.path(4))     # not a quieten output
    denoise(_settings(cyc_shot, tmp_path / "other" / "o.####.exr", frames="5", alpha=0.5),
            device=device)
    shutil.copy(FramePattern(tmp_path / "other" / "o.####.exr").path(5), pat.path(5))
    with caplog.at_level("WARNING", logger="quieten"):
        res = denoise(_settings(cyc_shot, out, skip_existing=True), device=device)
    assert res.written == [2, 3, 4, 5] and res.skipped == [1, 6, 7]
    for f, why in ((2, "incomplete"), (3, "incomplete"), (4, "no quieten record"),
                   (5, "other settings (alpha)")):
        assert f"frame {f}: existing output" in caplog.text and why in caplog.text, why
    _assert_same(whole, out, list(range(1, FRAMES + 1)), "redone outputs")


# ------------------------------------------------------------- defect 6: temp files
def test_cleanup_keeps_a_live_writers_temp_and_removes_a_dead_or_old_one(cyc_shot, tmp_path,
                                                                         device):
    out = tmp_path / "out"
    out.mkdir()
    mine = atomic.temp_prefix("o.0002.exr")  # this host's writers lock their temps
    live_tmp, dead_tmp = out / f"{mine}abc", out / f"{mine}def"
    remote_new = out / f"{atomic.TEMP_PREFIX}o.0002.exr.elsewhere.locked.ghi"
    remote_old = out / f"{atomic.TEMP_PREFIX}o.0002.exr.elsewhere.locked.jkl"
    for p in (live_tmp, dead_tmp, remote_new, remote_old):
        p.write_bytes(b"part of a frame")
    # a live writer: a process holding the lock on its temp (tests/test_output_safety.py has
    # the same across PID namespaces)
    live = subprocess.Popen([sys.executable, "-c", "import fcntl, os, sys, time; "
                             "fd = os.open(sys.argv[1], os.O_RDWR); fcntl.flock(fd, "
                             "fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)",
                             str(live_tmp)], stdout=subprocess.PIPE, text=True)
    try:
        assert live.stdout.readline().strip() == "locked"
        old = time.time() - 2 * 3600
        os.utime(remote_old, (old, old))
        denoise(_settings(cyc_shot, out / "o.####.exr", frames="2"), device=device)
        assert live_tmp.exists() and remote_new.exists()
        assert not dead_tmp.exists() and not remote_old.exists()
    finally:
        live.kill()
        live.wait()


def test_two_processes_on_overlapping_frames_keep_each_others_temps(cyc_shot, whole, tmp_path):
    out = tmp_path / "o.####.exr"
    args = lambda frames: [sys.executable, "-m", "quieten", "denoise", str(cyc_shot), "-o",
                           str(out), "--pass", L + "Combined", "--motion", L + "Vector",
                           "--motion-convention", "cycles", "--id", L + "Pref",
                           "--frames", frames]
    procs = [subprocess.Popen(args(f), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True) for f in ("1-6", "2-7")]
    errs = [p.communicate(timeout=180)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errs
    assert not [n for n in os.listdir(out.parent) if n.startswith(atomic.TEMP_PREFIX)]
    for f in range(1, FRAMES + 1):
        exr.read_exr(FramePattern(out).path(f))  # whole files only
    _assert_same(whole, out, list(range(1, FRAMES + 1)), "two processes at once")


# ------------------------------------------------------------- defect 7: missing handles
def test_a_missing_handle_frame_stops_the_run_unless_allowed(cyc_shot, whole, tmp_path, device,
                                                             caplog):
    shot = _copy_shot(cyc_shot, tmp_path / "in", range(1, 6))   # frames 6, 7 not rendered yet
    out = tmp_path / "o.####.exr"
    s = _settings(shot, out, shot_range="1-7", frames="4-5")
    with pytest.raises(BadInputError, match=r"c\.0006\.exr: handle frame 6 of frame 4 is missing"):
        denoise(s, device=device)
    assert not FramePattern(out).existing_frames()
    run = subprocess.run([sys.executable, "-m", "quieten", "denoise", str(shot), "-o", str(out),
                          "--pass", L + "Combined", "--shot-range", "1-7", "--frames", "4-5"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == errors.EXIT_BAD_INPUT and "handle frame 6" in run.stderr
    with caplog.at_level("WARNING", logger="quieten"):
        res = denoise(dataclasses.replace(s, allow_missing_handles=True), device=device)
    assert res.written == [4, 5] and "--allow-missing-handles" in caplog.text
    hdr = exr.read_header(FramePattern(out).path(5)).parts[0].header
    assert hdr[MISSING_HANDLES_ATTRIBUTE] == "6,7"
    assert exr.read_header(FramePattern(out).path(4)).parts[0].header[
        MISSING_HANDLES_ATTRIBUTE] == "6"
    # once the frames exist, a requeue with --skip-existing redoes those frames: same bytes as
    # the whole run
    _copy_shot(cyc_shot, tmp_path / "in", range(6, 8))
    res = denoise(dataclasses.replace(s, skip_existing=True), device=device)
    assert res.written == [4, 5]
    _assert_same(whole, out, [4, 5], "after the handles arrived")


def test_shot_range_gives_the_step_and_refuses_frames_outside_it(cyc_shot, tmp_path, device):
    out = tmp_path / "o.####.exr"
    with pytest.raises(BadInputError, match="not a frame of the shot range 1-7x2"):
        denoise(_settings(cyc_shot, out, shot_range="1-7x2", frames="2"), device=device)
    # step 2 from the range, not from disk: frame 5's window is 1, 3, 5, 7 (radius 2)
    res = denoise(_settings(cyc_shot, out, shot_range="1-7x2", frames="5"), device=device)
    assert res.written == [5]


# ------------------------------------------------------------- the cluster's door
def test_local_cluster_binds_the_loopback_interface_only(cyc_shot):
    distributed = pytest.importorskip("distributed")
    client, cluster, _ = farm._open_cluster(distributed, None, 1, Settings(input=str(cyc_shot)))
    try:
        info = client.scheduler_info()["workers"]
        addrs = [cluster.scheduler_address, *info, *(w["nanny"] for w in info.values())]
        assert all(a.startswith("tcp://127.0.0.1:") for a in addrs), addrs
        # the HTTP servers (the scheduler's dashboard port, the workers' health and metrics)
        http = lambda node: sorted({s.getsockname()[0] for s in node.http_server._sockets.values()})
        assert http(cluster.scheduler) == ["127.0.0.1"]
        on_workers = client.run(lambda dask_worker: http(dask_worker))
        assert on_workers and all(v == ["127.0.0.1"] for v in on_workers.values()), on_workers
    finally:
        client.close()
        cluster.close()


def test_a_plain_remote_scheduler_is_refused_unless_the_network_is_trusted(cyc_shot, tmp_path):
    pytest.importorskip("distributed")
    s = Settings(input=str(cyc_shot), output=str(tmp_path / "o.####.exr"))
    with pytest.raises(BadInputError, match="--trust-network"):
        farm.scheduler_security("tcp://192.0.2.1:8786", s)
    assert farm.scheduler_security("tcp://192.0.2.1:8786",
                                   dataclasses.replace(s, trust_network=True)) is None
    assert farm.scheduler_security("tcp://127.0.0.1:8786", s) is None
    with pytest.raises(BadInputError, match="needs --tls-ca, --tls-cert, --tls-key"):
        farm.scheduler_security("tls://192.0.2.1:8786", s)
    with pytest.raises(BadInputError, match="need a tls:// scheduler"):
        farm.scheduler_security("tcp://127.0.0.1:8786", dataclasses.replace(s, tls_ca="x"))
    run = subprocess.run([sys.executable, "-m", "quieten", "farm", str(cyc_shot), "-o",
                          str(tmp_path / "o.####.exr"), "--scheduler", "tcp://192.0.2.1:8786"],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == errors.EXIT_BAD_INPUT and "--trust-network" in run.stderr
    assert not (tmp_path / "o.0001.exr").exists()


# ------------------------------------------------------------- config --init fixes the shot
def test_config_init_fixes_the_shot_range_and_the_identifier_mode(cyc_shot, tmp_path):
    from quieten import config as qc
    text = qc.init_config(cyc_shot)
    assert 'range = "1-7"' in text and 'mode = "distance"' in text
    path = tmp_path / "shot.toml"
    path.write_text(text + '\n[farm]\ntls_ca = "ca.pem"\ntls_cert = "c.pem"\n'
                           'tls_key = "k.pem"\n')
    s = qc.apply_config(qc.load_config(path), path)
    assert s.shot_range == "1-7" and s.id_mode == "distance"
    assert (s.tls_ca, s.tls_cert, s.tls_key) == ("ca.pem", "c.pem", "k.pem")
