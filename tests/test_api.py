"""The Python API (docs/api.md): quieten.denoise writes the command's bytes and raises its
messages, Denoiser gives the file path's pixels for the same window and keeps its programs,
quieten.recognise states denoise's choices, and import quieten loads no OpenCL binding."""
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import quieten
from quieten import cli, exr, synthetic
from quieten.api import settings_from_keywords
from quieten.progress import Progress

ROOT = Path(__file__).resolve().parents[1]
L = "ViewLayer."


def _shot(tmp: Path, half=False) -> str:
    synthetic.make_shot(32, 24, 6, camera="pan").write(
        tmp / "in", "s.####.exr", layout="cycles", guides=True, reference=False, truth=False,
        half=half)
    return str(tmp / "in" / "s.####.exr")


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    return _shot(tmp_path_factory.mktemp("api"))


def _frame(pattern: str, n: int, dtype=np.float32) -> dict:
    image = exr.read_exr(pattern.replace("####", f"{n:04d}"))
    layer = lambda name: image.get_pass(L + name).astype(dtype)
    return {"beauty": layer("Combined"), "ident": layer("Pref"), "motion": layer("Vector"),
            "albedo": layer("Denoising Albedo"), "normal": layer("Denoising Normal")}


def test_denoise_writes_the_commands_bytes(shot, tmp_path, device):
    calls = []
    result = quieten.denoise(shot, tmp_path / "out/s.####.exr", frames="3-5", radius=1,
                             device=device, progress=lambda done, total: calls.append((done, total)))
    p = subprocess.run([sys.executable, "-m", "quieten", "denoise", shot, "-o",
                        str(tmp_path / "out2/s.####.exr"), "--frames", "3-5", "--radius", "1"],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    for f in (3, 4, 5):
        assert (tmp_path / f"out/s.{f:04d}.exr").read_bytes() == \
            (tmp_path / f"out2/s.{f:04d}.exr").read_bytes()
    assert result.written == (3, 4, 5) and result.complete and calls == [(1, 3), (2, 3), (3, 3)]
    assert set(result.frame_seconds) == {3, 4, 5}
    # the reader and writer threads' time, by part (frame 3 decoded by the plan, 2-6 read)
    assert set(result.io_seconds) == {"decode", "prepare", "write"}
    assert all(v > 0 for v in result.io_seconds.values())
    # the plan's facts, as the log states them
    assert [(q.name, q.radius, q.stage4) for q in result.passes] == [(L + "Combined", 1, "nlm")]
    assert (result.identifier, result.id_mode) == (L + "Pref", "distance")
    assert (result.motion, result.motion_convention, result.backward) == \
        (L + "Vector", "cycles", "renderer")
    assert result.guides == ((L + "Denoising Albedo", "albedo"), (L + "Denoising Normal", "normal"))
    assert (result.window, result.frame_size, result.device) == (3, (32, 24), device.info.name)
    for line in result.log_lines:
        assert line in p.stderr
    # skipped frames: nothing planned, the result says so
    again = quieten.denoise(shot, tmp_path / "out/s.####.exr", frames="3-5", radius=1,
                            device=device, skip_existing=True)
    assert again.skipped == (3, 4, 5) and again.written == () and again.passes == ()


def test_progress_instance_gets_the_runs_total(shot, tmp_path, device, capsys):
    bar = Progress(1, tty=False)
    quieten.denoise(shot, tmp_path / "o/s.####.exr", frames="2-3", radius=0, device=device,
                    progress=bar)
    assert bar.total == 2 and "Progress: 100%" in capsys.readouterr().out


def _cli_error(argv, capsys) -> tuple[int, str]:
    code = cli.main(["denoise", *argv])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    return code, err.removeprefix("quieten: error: ")


@pytest.mark.parametrize("kw, argv", [
    ({"radius": "abc"}, ["--radius", "abc"]),
    ({"radius": 99}, ["--radius", "99"]),
    ({"accept": "x"}, ["--accept", "x"]),
    ({"window": 4}, ["--window", "4"]),
    ({"id_threshold": 0.0}, ["--id-threshold", "0"]),
    ({"device": "no-such-device"}, ["--device", "no-such-device"]),
])
def test_bad_value_raises_the_commands_message(shot, tmp_path, capsys, kw, argv):
    out = str(tmp_path / "o/s.####.exr")
    with pytest.raises(quieten.QuietenError) as exc:
        quieten.denoise(shot, out, frames="3", **kw)
    code, text = _cli_error([shot, "-o", out, "--frames", "3", *argv], capsys)
    assert (exc.value.exit_code, str(exc.value)) == (code, text)
    assert code in (2, 3) and not isinstance(exc.value, SystemExit)


def test_output_and_input_errors_carry_the_exit_codes(shot, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    out = str(tmp_path / "afile/sub/s.####.exr")
    with pytest.raises(quieten.OutputError) as exc:
        quieten.denoise(shot, out, frames="3", radius=0)
    assert (exc.value.exit_code, str(exc.value)) == _cli_error(
        [shot, "-o", out, "--frames", "3", "--radius", "0"], capsys) and exc.value.exit_code == 4
    with pytest.raises(quieten.BadInputError) as exc:
        quieten.denoise(str(tmp_path / "none.####.exr"), str(tmp_path / "o.####.exr"))
    assert exc.value.exit_code == 2
    with pytest.raises(quieten.BadInputError, match="is not True or False"):
        quieten.denoise(shot, out, spatial="no")


def test_unknown_keyword_is_a_type_error_with_close_names(shot):
    with pytest.raises(TypeError, match=r"'radios'.*did you mean 'radius'"):
        quieten.denoise(shot, "o.####.exr", radios=1)
    with pytest.raises(TypeError, match="'tls_ca'"):  # quieten farm's, not denoise's
        quieten.denoise(shot, "o.####.exr", tls_ca="ca.pem")
    with pytest.raises(TypeError, match="'output': no file is written"):
        quieten.Denoiser(output="o.####.exr")
    with pytest.raises(TypeError, match=r"'radis'.*did you mean 'radius'"):
        quieten.Denoiser(radis=1)


def test_precedence_as_the_command(shot, tmp_path):
    config = tmp_path / "shot.toml"
    config.write_text("[defaults]\nradius = 3\nwindow = 5\n")
    s = settings_from_keywords(shot, "o.####.exr", config=config, knob_values={"radius": 2})
    assert (s.radius, s.window, s.ident) == (2, 5, None)  # a typed 2 beats the file's 3
    auto = settings_from_keywords(shot, "o.####.exr")
    assert (auto.passes, auto.ident, auto.motion) == ([L + "Combined"], L + "Pref", L + "Vector")
    plain = settings_from_keywords(shot, "o.####.exr", auto=False)
    assert (plain.passes, plain.ident, plain.motion) == ([""], None, None)
    given = settings_from_keywords(shot, "o.####.exr", knob_values={
        "ident": None, "passes": L + "Combined", "guides": [], "spatial": False})
    assert (given.ident, given.passes, given.guides, given.spatial) == \
        (None, [L + "Combined"], [], False)


@pytest.mark.parametrize("half", [False, True])
def test_denoiser_gives_the_file_paths_pixels(tmp_path, device, half):
    """float32 inputs: the file's float32 output bit for bit; float16 inputs (a half shot):
    the file's HALF output, read as float32, bit for bit."""
    shot = _shot(tmp_path, half=half)
    quieten.denoise(shot, tmp_path / "out/s.####.exr", frames="1,4", radius=1, device=device)
    dtype = np.float16 if half else np.float32
    d = quieten.Denoiser(device=device, radius=1, motion_convention="cycles")
    for f, window in ((4, [_frame(shot, 3, dtype), _frame(shot, 4, dtype), _frame(shot, 5, dtype)]),
                      (1, [None, _frame(shot, 1, dtype), _frame(shot, 2, dtype)])):  # shot start
        out = d.denoise(window)
        written = exr.read_exr(tmp_path / f"out/s.{f:04d}.exr").get_pass(L + "Combined")
        assert out.beauty.dtype == np.float32 and out.beauty.shape == (4, 24, 32)
        assert np.array_equal(out.beauty.view(np.uint32), written.view(np.uint32)), f
        assert out.confidence is not None and out.confidence.shape == (24, 32)


def test_denoiser_keeps_its_device_programs_and_ring(shot, device):
    d = quieten.Denoiser(device=device, radius=1, motion_convention="cycles")
    window = [_frame(shot, n) for n in (2, 3, 4)]
    first = d.denoise(window)
    builds, ring, launches = device.builds, d.window.ring, d.launches["spatial_filter"]
    second = d.denoise(window)
    assert device.builds == builds and d.window.ring is ring  # no program built, no ring made
    assert d.launches["spatial_filter"] == launches + 1
    assert np.array_equal(first.beauty, second.beauty)
    # the same window as (H, W, C) arrays, stacked in one dict, or with frames beyond the radius
    hwc = [{k: np.ascontiguousarray(v.transpose(1, 2, 0)) for k, v in fr.items()} for fr in window]
    assert np.array_equal(d.denoise(hwc).beauty.transpose(2, 0, 1), first.beauty)
    stacked = {k: np.stack([fr[k] for fr in window]) for k in window[0]}
    assert np.array_equal(d.denoise(stacked).beauty, first.beauty)
    wider = [_frame(shot, 1)] + window + [_frame(shot, 5)]
    assert np.array_equal(d.denoise(wider).beauty, first.beauty)
    assert device.builds == builds


def test_denoiser_refuses_bad_frames(device):
    d = quieten.Denoiser(device=device, radius=0)
    with pytest.raises(quieten.BadInputError, match="layout="):
        d.denoise([{"beauty": np.zeros((4, 3, 4), np.float32)}])
    with pytest.raises(quieten.BadInputError, match="'beuaty' is not one of.*did you mean 'beauty'"):
        d.denoise([{"beuaty": np.zeros((3, 8, 8), np.float32)}])
    with pytest.raises(quieten.BadInputError, match="'ident' is 4x8 pixels, the beauty 8x8"):
        d.denoise([{"beauty": np.zeros((3, 8, 8)), "ident": np.zeros((3, 8, 4))}])
    with pytest.raises(quieten.BadInputError, match="no centre"):
        d.denoise([{"beauty": np.zeros((3, 8, 8))}] * 2)


def test_recognise_states_denoises_choices(shot):
    found = quieten.recognise(shot)
    s = settings_from_keywords(shot, "o.####.exr")
    assert found.passes == tuple(s.passes) and found.identifier == s.ident
    assert (found.id_mode, found.motion, found.motion_convention) == \
        (s.id_mode, s.motion, s.motion_convention)
    assert found.guides == (L + "Denoising Albedo", L + "Denoising Normal")
    assert found.renderer == "Blender Cycles" and found.light_aovs == ()
    assert quieten.recognise(shot.replace("####", "0001")).passes == found.passes  # one frame
    with pytest.raises(quieten.BadInputError, match="no frame of this pattern"):
        quieten.recognise(shot.replace("s.####", "none.####"))


def test_import_quieten_loads_no_opencl_binding():
    code = ("import sys, quieten; assert 'pyopencl' not in sys.modules; "
            "assert quieten.BadInputError.exit_code == 2 and quieten.DeviceError.exit_code == 3 "
            "and quieten.OutputError.exit_code == 4 and quieten.__version__; "
            "assert 'pyopencl' not in sys.modules; quieten.denoise; quieten.Denoiser; "
            "assert 'pyopencl' in sys.modules and callable(quieten.recognise)")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_the_docs_example_runs(tmp_path):
    text = (ROOT / "docs/api.md").read_text()
    example = re.search(r"## Example\n\n```python\n(.*?)```", text, re.S).group(1)
    p = subprocess.run([sys.executable, "-c", example], cwd=tmp_path, capture_output=True,
                       text=True, env={**os.environ, "PYOPENCL_COMPILER_OUTPUT": "0"})
    assert p.returncode == 0, p.stderr
    assert "Blender Cycles" in p.stdout and "3/3" in p.stdout
    assert "2 option --radius: 99 is not an integer in 0..16 (frames)" in p.stdout


def test_denoiser_light_aovs_as_the_file_path(tmp_path, device):
    synthetic.make_shot(32, 24, 4, camera="pan").write(
        tmp_path / "in", "s.####.exr", layout="cycles", guides=True, reference=False,
        truth=False, light_aovs=True)
    shot = str(tmp_path / "in" / "s.####.exr")
    names = [L + a for a in synthetic.LIGHT_AOVS]
    quieten.denoise(shot, tmp_path / "out/s.####.exr", frames="2", radius=1, device=device,
                    light_aovs=names)
    window = []
    for n in (1, 2, 3):
        fr = _frame(shot, n)
        image = exr.read_exr(shot.replace("####", f"{n:04d}"))
        fr["aovs"] = {a: image.get_pass(a) for a in names}
        window.append(fr)
    out = quieten.Denoiser(device=device, radius=1, motion_convention="cycles").denoise(window)
    written = exr.read_exr(tmp_path / "out/s.0002.exr")
    assert np.array_equal(out.beauty, written.get_pass(L + "Combined"))
    assert sorted(out.aovs) == sorted(names)
    for a in names:
        assert np.array_equal(out.aovs[a], written.get_pass(a)), a
