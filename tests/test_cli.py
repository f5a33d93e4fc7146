"""The command line as a farm script sees it: help, exit codes, one-line errors."""
import io
import subprocess
import sys

import pytest

from quieten import cli, errors
from quieten.progress import Progress
from quieten.settings import Settings


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "quieten", *args], capture_output=True, text=True)


def test_help_teaches_patterns_ranges_and_exit_codes():
    out = run_cli("denoise", "--help")
    assert out.returncode == 0
    for needle in ("####", "%04d", "$F4", "1001-1100x2", "--motion-convention", "exit status",
                   "pixels", "frames"):
        assert needle in out.stdout, needle


@pytest.mark.parametrize("args, needle", [
    (["--window", "4"], "--window"),
    (["--radius", "-1"], "--radius"),
    (["--alpha", "1.5"], "--alpha"),
    (["--beta", "-2"], "--beta"),
    (["--texture", "-1"], "--texture"),
    (["--id-threshold", "0"], "--id-threshold"),
    (["--blur-mode", "wild"], "blur-mode"),
    (["--radius", "two"], "radius"),
])
def test_out_of_range_options_are_bad_input_in_one_line(args, needle):
    out = run_cli("denoise", "in.####.exr", "-o", "out.####.exr", *args)
    assert out.returncode == errors.EXIT_BAD_INPUT
    assert needle in out.stderr and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1].startswith("quieten: error:")


def test_missing_output_and_unknown_command_exit_2():
    assert run_cli("denoise", "in.####.exr").returncode == errors.EXIT_BAD_INPUT
    assert run_cli("frobnicate").returncode == errors.EXIT_BAD_INPUT


def test_no_frames_found_is_bad_input(tmp_path):
    out = run_cli("denoise", str(tmp_path / "none.####.exr"), "-o", str(tmp_path / "o.####.exr"))
    assert out.returncode == errors.EXIT_BAD_INPUT and "no frames found" in out.stderr


def test_settings_defaults_are_the_authors():
    s = Settings()
    assert (s.window, s.alpha, s.beta, s.blur_mode, s.radius) == (7, 0.005, 5.0, "aggressive", 2)
    # the texture term (issue 8) is on by default in normal mode, with stage 2b's kappa
    from quieten.reference.acceptance import KAPPA
    assert s.texture == KAPPA and s.rules == "normal"
    ns = cli.parse(["denoise", "a.####.exr", "-o", "b.####.exr",
                    "--pass", "ViewLayer.Diffuse Direct", "--pass", "x"])
    s = cli.denoise_settings(ns)
    assert s.passes == ["ViewLayer.Diffuse Direct", "x"]


def test_progress_lines_for_farm_logs():
    buf = io.StringIO()
    p = Progress(4, stream=buf, tty=False)
    for i in range(1, 5):
        p.update(i)
    lines = buf.getvalue().splitlines()
    assert "Progress: 25%" in lines and "ALF_PROGRESS 100%" in lines
    assert len([l for l in lines if l.startswith("Progress:")]) == 4


def test_preset_fills_knobs_and_typed_flags_win():
    from quieten.config import explicit_args, settings_with_config
    from quieten.presets import preset_values
    parser = cli.build_parser()
    argv = ["denoise", "a.####.exr", "-o", "b.####.exr", "--preset", "fast", "--window", "7"]
    ns = parser.parse_args(argv)
    s = settings_with_config(None, ns, explicit_args(parser, argv))
    fast = preset_values("fast")
    assert s.preset == "fast" and s.radius == fast["radius"] and s.window == 7
