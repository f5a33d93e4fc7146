"""Data safety of issue 28 (items 1, 3, 6 and the smaller one), each case as a careless or
hostile user meets it. Each fix has tests here that failed on the code before it; two guard
what already held and must go on holding: the --overwrite-input rules under another spelling,
and the 3-round run of two PID namespaces (whose collision on the old code depended on timing;
the stopped-writer test is the deterministic one).

- Renders never overwritten: an output spelling that names an input file (another padding
  token, a symlinked folder, a hard link) is exit 2 naming the file, before anything is written,
  the inputs byte-identical; through `quieten denoise` and `quieten farm` (before any chunk).
- A live writer's temp is kept by a cleanup in another PID namespace (two `unshare -pf` runs
  with one hostname), and the lock logic itself (fast, in one process).
- A FIFO (or socket, device) named like a frame is exit 2 naming it, never opened (no hang).
- File names with control characters (a newline) are escaped in every log line.

Bounds: exit codes, file bytes and log text are exact; the only timed bound is the FIFO's
(a hang is unbounded, so any finite limit shows it; 5 s in-process, where no start-up counts).
"""
import errno
import fcntl
import logging
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from quieten import atomic, errors, exr, farm, synthetic
from quieten.errors import BadInputError
from quieten.frames import FramePattern
from quieten.shot.job import STALE_TEMP_S
from quieten.shot.run import denoise
from quieten.settings import Settings

FIRST = 1001  # the farm convention: frames 1001 and up, where %d and #### name one file


@pytest.fixture(scope="module")
def farm_shot(tmp_path_factory):
    """16x12, frames 1001-1003, pan, in r/s.####.exr."""
    d = tmp_path_factory.mktemp("safety") / "r"
    synthetic.make_shot(16, 12, 3, camera="pan", spp=4, seed=3, first_frame=FIRST).write(
        d, "s.####.exr", reference=False, truth=False)
    return d


@pytest.fixture()
def shot(farm_shot, tmp_path):
    """A private copy of the shot (a failing guard would replace it): the folder r/."""
    r = tmp_path / "r"
    shutil.copytree(farm_shot, r)
    return r


def _bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(Path(folder).iterdir()) if p.is_file()}


def _settings(inp, out, **kw):
    return Settings(input=str(inp), output=str(out), radius=1, **kw)


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "quieten", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def _error_line(r) -> str:
    assert "Traceback" not in r.stderr, r.stderr
    lines = [l for l in r.stderr.splitlines() if l.startswith("quieten: error:")]
    assert len(lines) == 1, r.stderr
    return lines[0]


# -------------------------------------------------------- 1: an output that is the input
@pytest.mark.parametrize("spelling", ["s.%d.exr", "s.@.exr", "s.$F.exr", "s.##.exr",
                                      "s.%03d.exr", "s.%04d.exr", "s.####.exr"])
def test_every_spelling_of_an_input_frame_is_refused(shot, spelling):
    before = _bytes(shot)
    with pytest.raises(BadInputError, match=r"s\.1001\.exr: output frame 1001 is the same file "
                                            r"as .*--overwrite-input"):
        denoise(_settings(shot / "s.####.exr", shot / spelling))
    assert _bytes(shot) == before


def test_frames_below_1000_with_a_literal_zero_are_refused(tmp_path):
    r = tmp_path / "r"
    synthetic.make_shot(16, 12, 3, spp=4, first_frame=7).write(r, "s.####.exr",
                                                              reference=False, truth=False)
    before = _bytes(r)
    with pytest.raises(BadInputError, match=r"s\.0007\.exr: output frame 7 is the same file"):
        denoise(_settings(r / "s.####.exr", r / "s.0###.exr"))
    assert _bytes(r) == before


def test_a_symlinked_output_folder_and_hard_links_are_refused(shot, tmp_path):
    before = _bytes(shot)
    (tmp_path / "o").symlink_to(shot, target_is_directory=True)
    with pytest.raises(BadInputError, match=r"o/s\.1002\.exr: output frame 1002 is the same"):
        denoise(_settings(shot / "s.####.exr", tmp_path / "o" / "s.%d.exr", frames="1002"))
    links = tmp_path / "h"
    links.mkdir()
    os.link(shot / "s.1003.exr", links / "s.1003.exr")   # a hard link: same device and inode
    with pytest.raises(BadInputError, match=r"h/s\.1003\.exr: output frame 1003 is the same"):
        denoise(_settings(shot / "s.####.exr", links / "s.####.exr"))
    # a symlinked file too, and another frame's file: refused even with --overwrite-input
    (links / "s.1001.exr").symlink_to(shot / "s.1002.exr")
    with pytest.raises(BadInputError, match=r"output frame 1001 is input frame 1002.*only its "
                                            r"own input"):
        denoise(_settings(shot / "s.####.exr", links / "s.####.exr", frames="1001",
                          overwrite_input=True))
    assert _bytes(shot) == before


def test_overwrite_input_rules_apply_whatever_the_spelling(shot, device):
    before = _bytes(shot)
    # a chunk: its handle 1003 is read but not written, refused as for the same spelling
    with pytest.raises(BadInputError, match=r"--overwrite-input: frame\(s\) 1003 are read as "
                                            r"handles"):
        denoise(_settings(shot / "s.####.exr", shot / "s.%d.exr", frames="1001-1002",
                          overwrite_input=True), device=device)
    assert _bytes(shot) == before
    res = denoise(_settings(shot / "s.####.exr", shot / "s.%d.exr", overwrite_input=True),
                  device=device)  # the whole shot in one run is allowed
    assert res.written == [1001, 1002, 1003] and _bytes(shot) != before
    with pytest.raises(BadInputError, match="written by quieten"):  # and not twice
        denoise(_settings(shot / "s.####.exr", shot / "s.$F.exr", overwrite_input=True),
                device=device)


def test_the_cli_refuses_another_spelling_of_the_input(shot):
    before = _bytes(shot)
    r = _cli("denoise", shot / "s.####.exr", "-o", shot / "s.%d.exr", "--radius", "1")
    assert r.returncode == errors.EXIT_BAD_INPUT, r.stderr
    line = _error_line(r)
    assert str(shot / "s.1001.exr") in line and "--overwrite-input" in line, line
    assert _bytes(shot) == before


def test_the_farm_refuses_before_any_chunk_runs(shot, monkeypatch):
    before = _bytes(shot)

    def no_cluster(*a, **k):
        raise AssertionError("a cluster was opened: chunks could have run")
    monkeypatch.setattr(farm, "_open_cluster", no_cluster)
    with pytest.raises(BadInputError, match=r"s\.1001\.exr: output frame 1001 is the same"):
        farm.run_farm(_settings(shot / "s.####.exr", shot / "s.@.exr"), chunk_size=1)
    r = _cli("farm", shot / "s.####.exr", "-o", shot / "s.%d.exr", "--chunk-size", "1")
    assert r.returncode == errors.EXIT_BAD_INPUT, r.stderr
    assert "output frame 1001 is the same file" in _error_line(r)
    assert " started on " not in r.stderr
    assert _bytes(shot) == before


# -------------------------------------------------------- 6: a FIFO named like a frame
def test_a_fifo_frame_is_exit_2_without_blocking(shot):
    os.unlink(shot / "s.1003.exr")
    os.mkfifo(shot / "s.1003.exr")
    done = {}

    def read():
        try:
            exr.read_header(shot / "s.1003.exr")
        except BadInputError as exc:
            done["error"] = str(exc)
    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(5.0)
    assert not t.is_alive(), "reading a FIFO blocked"
    assert "s.1003.exr: is a FIFO (named pipe), not a regular file" in done["error"]
    # the whole run, for a frame that is not even requested (the header scan reads every frame)
    r = _cli("denoise", shot / "s.####.exr", "-o", shot.parent / "o" / "s.####.exr",
             "--frames", "1001", "--radius", "1", timeout=60)
    assert r.returncode == errors.EXIT_BAD_INPUT, r.stderr
    assert "s.1003.exr: is a FIFO" in _error_line(r)


def test_sockets_and_devices_named_like_frames_are_refused(tmp_path):
    sock = socket.socket(socket.AF_UNIX)
    try:
        sock.bind(str(tmp_path / "s.0001.exr"))
        with pytest.raises(BadInputError, match=r"s\.0001\.exr: is a socket, not a regular"):
            exr.read_exr(tmp_path / "s.0001.exr")
    finally:
        sock.close()
    (tmp_path / "s.0002.exr").symlink_to("/dev/null")
    with pytest.raises(BadInputError, match=r"s\.0002\.exr: is a character device"):
        exr.read_header(tmp_path / "s.0002.exr")
    with pytest.raises(BadInputError, match="is a folder"):
        exr.read_header(tmp_path)


# -------------------------------------------------------- 3: a live writer's temp
def _holder(path):
    """A process that holds an flock on ``path`` (a live writer of that temp) until killed."""
    code = ("import fcntl, os, sys, time; fd = os.open(sys.argv[1], os.O_RDWR); "
            "fcntl.flock(fd, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)")
    p = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE,
                         text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


def test_the_lock_decides_which_temps_a_cleanup_removes(tmp_path, monkeypatch):
    name = "o.0002.exr"
    prefix = atomic.temp_prefix(name)
    assert prefix.startswith(atomic.TEMP_PREFIX + name + ".") and ".locked." in prefix
    dead = tmp_path / (prefix + "k1ll3d")       # its writer is gone: nobody holds its lock
    live = tmp_path / (prefix + "l1v3")         # another process holds it
    for p in (dead, live):
        p.write_bytes(b"part of a frame")
    holder = _holder(live)
    try:
        assert not atomic.remove_stale_temp(tmp_path, live.name, name, STALE_TEMP_S)
        assert atomic.remove_stale_temp(tmp_path, dead.name, name, STALE_TEMP_S)
        assert live.exists() and not dead.exists()
    finally:
        holder.kill()
        holder.wait()
    assert atomic.remove_stale_temp(tmp_path, live.name, name, STALE_TEMP_S)  # its writer died
    # the age rule: another host's temp, an older quieten's (host.pid: no lock), no locks at all
    old = time.time() - 2 * STALE_TEMP_S
    for entry in (f"{atomic.TEMP_PREFIX}{name}.elsewhere.locked.x1",
                  f"{atomic.TEMP_PREFIX}{name}.{atomic.host_name()}.999999.x2",
                  prefix + "x3"):
        p = tmp_path / entry
        p.write_bytes(b"?")
        if entry.endswith("x3"):
            monkeypatch.setattr(atomic.fcntl, "flock", _no_locks)
        assert not atomic.remove_stale_temp(tmp_path, entry, name, STALE_TEMP_S), entry
        os.utime(p, (old, old))
        assert atomic.remove_stale_temp(tmp_path, entry, name, STALE_TEMP_S), entry
    monkeypatch.undo()
    # not a temp of this frame, a FIFO named like a temp: left alone, without blocking
    os.mkfifo(tmp_path / (prefix + "fifo"))
    assert not atomic.remove_stale_temp(tmp_path, prefix + "fifo", name, 0.0)
    assert not atomic.remove_stale_temp(tmp_path, prefix + "fifo", "o.0003.exr", 0.0)


def _no_locks(fd, op):
    raise OSError(errno.ENOLCK, "No locks available")


def test_a_writer_holds_the_lock_on_its_temp_until_the_rename(tmp_path, monkeypatch):
    image = exr.read_exr(_one_frame(tmp_path))
    target = tmp_path / "out" / "o.0001.exr"
    target.parent.mkdir()
    seen = []
    write = exr._write_file

    def checked(img, filename):  # mid-write: a cleanup (another open file) cannot take it
        write(img, filename)
        entry = os.path.basename(filename)
        seen.append(atomic.remove_stale_temp(target.parent, entry, target.name, 0.0))
        seen.append(os.path.exists(filename))
        fd = os.open(filename, os.O_RDONLY)
        try:
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
    monkeypatch.setattr(exr, "_write_file", checked)
    exr.write_exr_atomic(image, target)
    assert seen == [False, True]
    exr.read_exr(target)  # whole
    assert [p.name for p in target.parent.iterdir()] == [target.name]
    # without locks on the file system the writer still writes (the age rule protects it)
    monkeypatch.setattr(exr, "_write_file", write)
    monkeypatch.setattr(atomic.fcntl, "flock", _no_locks)
    exr.write_exr_atomic(image, target)
    exr.read_exr(target)


def _one_frame(folder):
    pattern = synthetic.make_shot(8, 6, 1, spp=2).write(folder / "in", "s.####.exr",
                                                        reference=False, truth=False)["noisy"]
    return FramePattern(pattern).path(1)


def _unshare_works() -> str | None:
    if shutil.which("unshare") is None:
        return "unshare(1) is not installed"
    try:
        r = subprocess.run(["unshare", "-pf", "--mount-proc", "true"], capture_output=True,
                           text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare failed: {exc}"
    if r.returncode != 0:
        return f"unshare -pf --mount-proc needs privileges here: {r.stderr.strip()}"
    return None


# In a new PID namespace: `spare` short-lived processes first (so this run's pid differs from
# the other namespace's: two containers rarely share pids), then the command; its exit status.
_IN_NAMESPACE = ("import subprocess, sys; spare = int(sys.argv[1]); "
                 "[subprocess.run(['true']) for _ in range(spare)]; "
                 "sys.exit(subprocess.run(sys.argv[2:]).returncode)")


def _in_pid_namespace(spare, *cmd, **kw):
    return subprocess.Popen(["unshare", "-pf", "--mount-proc", sys.executable, "-c",
                             _IN_NAMESPACE, str(spare), *map(str, cmd)], **kw)


# A writer (another PID namespace, same hostname) stopped mid-write: its temp exists, it holds
# the lock; it finishes the write when told on stdin.
_STOPPED_WRITER = """
import sys
from quieten import exr
image = exr.read_exr(sys.argv[1])
write = exr._write_file
def stopped(img, filename):
    write(img, filename)
    print("writing", flush=True)
    sys.stdin.readline()
exr._write_file = stopped
exr.write_exr_atomic(image, sys.argv[2])
print("done", flush=True)
"""


@pytest.mark.skipif(_unshare_works() is not None, reason=str(_unshare_works()))
def test_a_run_in_another_pid_namespace_keeps_a_live_writers_temp(shot, tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    writer = _in_pid_namespace(0, sys.executable, "-c", _STOPPED_WRITER, shot / "s.1002.exr",
                               out / "s.1002.exr", stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                               text=True)
    try:
        assert writer.stdout.readline().strip() == "writing"
        temps = [n for n in os.listdir(out) if n.startswith(atomic.TEMP_PREFIX)]
        assert len(temps) == 1
        run = _in_pid_namespace(3, sys.executable, "-m", "quieten", "denoise",
                                shot / "s.####.exr", "-o", out / "s.####.exr", "--radius", "1",
                                "--frames", "1002", stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        err = run.communicate(timeout=120)[1]
        assert run.returncode == 0, err
        assert temps[0] in os.listdir(out), "the live writer's temp was deleted"
        writer.stdin.write("\n")
        writer.stdin.flush()
        assert writer.stdout.readline().strip() == "done"
        assert writer.wait(timeout=60) == 0
    finally:
        if writer.poll() is None:
            writer.kill()
            writer.wait()
    exr.read_exr(out / "s.1002.exr")
    assert not [n for n in os.listdir(out) if n.startswith(atomic.TEMP_PREFIX)]


# Three rounds of `quieten denoise ARGS` in one process (one start-up, so the test stays short);
# the exit status is the worst round's.
_ROUNDS = ("import sys; from quieten.cli import main; "
           "sys.exit(max(main(sys.argv[1:]) for _ in range(3)))")


@pytest.mark.skipif(_unshare_works() is not None, reason=str(_unshare_works()))
def test_two_pid_namespaces_write_overlapping_frames(shot, tmp_path):
    out = tmp_path / "o" / "s.####.exr"
    runs = [_in_pid_namespace(spare, sys.executable, "-c", _ROUNDS, "denoise",
                              shot / "s.####.exr", "-o", out, "--radius", "1", "--frames",
                              frames, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)
            for spare, frames in ((0, "1001-1003"), (2, "1002-1003"))]
    errs = [r.communicate(timeout=120)[1] for r in runs]
    assert [r.returncode for r in runs] == [0, 0], errs
    assert all(e.count(" written to ") == 3 * n for e, n in zip(errs, (3, 2))), errs
    for f in (1001, 1002, 1003):
        exr.read_exr(FramePattern(out).path(f))  # whole files only
    assert not [n for n in os.listdir(out.parent) if n.startswith(atomic.TEMP_PREFIX)]


# -------------------------------------------------------- smaller: names escaped in the log
def test_a_newline_in_the_output_name_is_escaped_in_every_log_line(shot, tmp_path, device,
                                                                   caplog):
    out = tmp_path / "new\nline" / "o\n.####.exr"
    FramePattern(out).directory.mkdir()
    FramePattern(out).path(1002).write_bytes(b"not a quieten output")   # a redone-output line
    dead_temp = atomic.temp_prefix(FramePattern(out).path(1001).name) + "dead"
    (FramePattern(out).directory / dead_temp).write_bytes(b"?")
    with caplog.at_level(logging.INFO, logger="quieten"):
        denoise(_settings(shot / "s.####.exr", out, skip_existing=True), device=device)
    messages = [r.getMessage() for r in caplog.records]
    assert all("\n" not in m for m in messages), [m for m in messages if "\n" in m]
    text = "\n".join(messages)
    assert "new\\nline/o\\n.1001.exr" in text            # written to ...
    assert "existing output " in text and "o\\n.1002.exr is redone" in text
    assert "removed .quieten-tmp-o\\n.1001.exr." in text
