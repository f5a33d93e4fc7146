"""Bad input, nothing lost: each case of issue 6 through the CLI as a farm runs it.

Every case: a non-zero exit with the documented code, a one-line error naming the file (or the
option) and the problem, no half-written output (no temp file, every output frame readable),
and frames written before the failure kept.
"""
import os
import shutil
import re
import struct
import subprocess
import sys

import numpy as np
import pytest

from peak_rss import peak_run
from quieten import atomic, errors, exr, synthetic

FRAMES = 5


@pytest.fixture(scope="module")
def shot_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_input_shot")
    synthetic.make_shot(24, 16, FRAMES, camera="pan", spp=4, seed=2).write(
        d, "w.####.exr", reference=False, truth=False)
    return d


@pytest.fixture()
def shot(shot_dir, tmp_path):
    """A private copy of the shot (cases damage frames); returns (input folder, output folder)."""
    src = tmp_path / "in"
    shutil.copytree(shot_dir, src)
    return src, tmp_path / "out"


def cli(src, out, *extra, motion=True):
    args = [sys.executable, "-m", "quieten", "denoise", str(src / "w.####.exr"),
            "-o", str(out / "o.####.exr"), "--radius", "1", "--id", "Pref"]
    if motion:
        args += ["--motion", "motion"]
    return subprocess.run(args + list(extra), capture_output=True, text=True, timeout=120)


def error_line(r) -> str:
    assert "Traceback" not in r.stderr, r.stderr
    lines = [l for l in r.stderr.strip().splitlines() if l.startswith("quieten: error:")]
    assert len(lines) == 1, r.stderr
    return lines[0]


def assert_nothing_half_written(out, written_before=()):
    if not out.exists():
        assert not written_before
        return
    names = sorted(os.listdir(out))
    assert not [n for n in names if n.startswith(atomic.TEMP_PREFIX)], names
    for n in names:  # whatever is there is a whole, readable frame
        exr.read_exr(out / n)
    for f in written_before:
        assert f"o.{f:04d}.exr" in names, (f, names)


def test_missing_frame_in_the_middle(shot):
    src, out = shot
    (src / "w.0003.exr").unlink()
    r = cli(src, out)
    assert r.returncode == errors.EXIT_BAD_INPUT
    line = error_line(r)
    assert "w.0003.exr" in line and "missing" in line
    assert_nothing_half_written(out)


@pytest.mark.parametrize("damage", ["empty", "truncated", "not_exr"])
def test_damaged_frame(shot, damage):
    src, out = shot
    bad = src / "w.0004.exr"
    data = bad.read_bytes()
    bad.write_bytes({"empty": b"", "truncated": data[: len(data) // 2],
                     "not_exr": b"P6\n24 16\n255\n" + bytes(24 * 16 * 3)}[damage])
    r = cli(src, out)
    assert r.returncode == errors.EXIT_BAD_INPUT
    line = error_line(r)
    assert "w.0004.exr" in line
    assert any(w in line for w in ("corrupt", "truncated", "not an OpenEXR")), line
    # frames 1-2 need only frames 1-3: they were written before frame 4 was needed, and stay
    assert_nothing_half_written(out, written_before=(1, 2))
    assert not (out / "o.0004.exr").exists() and not (out / "o.0003.exr").exists()


def test_frame_of_another_size(shot, tmp_path):
    src, out = shot
    synthetic.make_shot(20, 16, FRAMES, camera="pan", spp=4, seed=2).write(
        tmp_path / "other", "w.####.exr", reference=False, truth=False)
    shutil.copy(tmp_path / "other" / "w.0003.exr", src / "w.0003.exr")
    r = cli(src, out)
    assert r.returncode == errors.EXIT_BAD_INPUT
    line = error_line(r)
    assert "w.0003.exr" in line and ("display window" in line or "differs" in line), line
    assert_nothing_half_written(out)
    assert not (out / "o.0003.exr").exists()


def test_frame_with_a_shifted_data_window_is_denoised_in_place(shot):
    """Same display window, the data window moved 2 px right (and past the display window's
    edge): supported since issue 13 (tests/test_real_files.py covers it in depth); the frame
    comes back with its own data window."""
    src, out = shot
    img = exr.read_exr(src / "w.0003.exr")
    for part in img.parts:
        (x0, y0), (x1, y1) = part.data_window
        part.header["dataWindow"] = ((x0 + 2, y0), (x1 + 2, y1))
    exr.write_exr_atomic(img, src / "w.0003.exr")
    r = cli(src, out)
    assert r.returncode == 0, r.stderr
    back = exr.read_exr(out / "o.0003.exr")
    assert back.parts[0].data_window == img.parts[0].data_window
    assert np.isfinite(back.get_pass("")).all()


def _patch_data_window(path, x1, y1):
    """Rewrite the box ints of the file's dataWindow attribute in its header bytes (a header
    that lies about its size, as a damaged or hostile file does)."""
    raw = bytearray(path.read_bytes())
    key = b"dataWindow\0box2i\0"
    at = raw.index(key) + len(key)
    assert struct.unpack_from("<i", raw, at)[0] == 16
    struct.pack_into("<4i", raw, at + 4, 0, 0, x1, y1)
    path.write_bytes(bytes(raw))


@pytest.mark.parametrize("side", [200000, 12000])
def test_header_claiming_a_huge_data_window_is_refused_before_allocating(tmp_path, side):
    """Issue 28: a frame (here one outside the requested frames) whose header claims a data
    window far beyond its display window: exit 2 naming the file and the window, decided from
    the headers under 500 MiB resident (the child's own ru_maxrss: tests/peak_rss.py; no wall
    time bound, which a loaded CI machine breaks), no traceback.
    Before: a 596 GiB allocation (MemoryError, exit 1); 12000^2 grew past 2.3 GiB."""
    synthetic.make_shot(64, 48, 3, spp=4, seed=1).write(tmp_path / "h", "s.####.exr",
                                                        reference=False, truth=False)
    _patch_data_window(tmp_path / "h" / "s.0003.exr", side - 1, side - 1)
    rc, peak, err = peak_run(["denoise", str(tmp_path / "h" / "s.####.exr"), "-o",
                              str(tmp_path / "o" / "s.####.exr"), "--frames", "1", "--radius", "1"])
    assert rc == errors.BadInputError.exit_code, err
    line = error_line(subprocess.CompletedProcess([], rc, "", err))
    assert "s.0003.exr" in line and f"({side - 1}, {side - 1})" in line, line
    assert peak < 500 * 2 ** 20, f"peak RSS {peak / 2 ** 20:.0f} MiB"
    assert not (tmp_path / "o" / "s.0001.exr").exists()


@pytest.mark.parametrize("flag, name", [("--pass", "nosuch"), ("--id", "nosuch"),
                                        ("--motion", "nosuch")])
def test_absent_pass_identifier_or_motion_layer(shot, flag, name):
    src, out = shot
    r = cli(src, out, flag, name, motion=flag != "--motion")
    assert r.returncode == errors.EXIT_BAD_INPUT
    line = error_line(r)
    assert "w.0001.exr" in line and "nosuch" in line and "passes:" in line, line
    assert_nothing_half_written(out)


def test_pass_with_the_wrong_channel_count(shot):
    # a 3-channel layer given as the forward motion layer is fine (X, Y used); a 1-channel one not
    src, out = shot
    import OpenEXR
    for f in range(1, FRAMES + 1):
        img = exr.read_exr(src / f"w.{f:04d}.exr")
        part = img.parts[0]
        chans = {n: part.pixels(n) for n in part.channel_types if n != "motion.Y"}
        OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                     chans).write(str(src / f"w.{f:04d}.exr"))
    r = cli(src, out)
    assert r.returncode == errors.EXIT_BAD_INPUT
    line = error_line(r)
    assert "w.0001.exr" in line and "motion" in line and "channel" in line, line
    assert_nothing_half_written(out)


@pytest.mark.parametrize("value", [np.nan, 1e9])
def test_motion_vectors_nan_or_absurd(shot, value):
    src, out = shot
    img = exr.read_exr(src / "w.0003.exr")
    m = img.get_pass("motion")
    m[:] = value
    img.set_pass("motion", m)
    exr.write_exr_atomic(img, src / "w.0003.exr")
    r = cli(src, out)
    assert r.returncode == errors.EXIT_BAD_INPUT
    line = error_line(r)
    assert "w.0003.exr" in line and "motion" in line


def test_motion_vectors_nan_or_absurd_never_reach_the_output(shot):
    # some vectors unusable: never followed, counted in the log, the output stays finite
    src, out = shot
    img = exr.read_exr(src / "w.0003.exr")
    m = img.get_pass("motion")
    m[:, 0:4:2] = np.nan
    m[:, 1:4:2] = 1e9
    img.set_pass("motion", m)
    exr.write_exr_atomic(img, src / "w.0003.exr")
    r = cli(src, out)
    assert r.returncode == 0, r.stderr
    bad = 4 * m.shape[2]
    assert re.search(rf"frame 3: {bad} motion vector\(s\)", r.stderr), r.stderr[-2000:]
    for f in range(1, FRAMES + 1):
        assert np.isfinite(exr.read_exr(out / f"o.{f:04d}.exr").get_pass("")).all()


def test_output_folder_not_writable(shot):
    src, out = shot
    # as root permissions are not enforced: a regular file where the folder should be fails for all
    out.write_text("not a folder")
    r = cli(src, out / "sub")
    assert r.returncode == errors.EXIT_IO
    line = error_line(r)
    assert str(out) in line and ("cannot create" in line or "not writable" in line), line


def test_output_pattern_equal_to_input_is_refused(shot):
    src, _ = shot
    before = (src / "w.0001.exr").read_bytes()
    r = cli(src, src.parent / "unused", "-o", str(src / "w.####.exr"))
    assert r.returncode == errors.EXIT_BAD_INPUT
    line = error_line(r)
    assert "--overwrite-input" in line and "w.####.exr" in line
    assert (src / "w.0001.exr").read_bytes() == before


@pytest.mark.parametrize("args, opt", [(["--window", "6"], "--window"),
                                       (["--radius", "-1"], "--radius"),
                                       (["--alpha", "1.5"], "--alpha"),
                                       (["--alpha", "-0.1"], "--alpha"),
                                       (["--max-memory", "12 parsecs"], "--max-memory")])
def test_option_out_of_range(shot, args, opt):
    src, out = shot
    r = cli(src, out, *args)
    assert r.returncode == errors.EXIT_BAD_INPUT
    assert opt in error_line(r)
    assert not out.exists()
