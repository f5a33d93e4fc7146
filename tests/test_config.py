"""Shot config files: init round trips, precedence defaults < file < CLI, and every error."""
import dataclasses
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from quieten import config as qc
from quieten.cli import build_parser
from quieten.errors import BadInputError
from quieten.exr import read_header
from quieten.settings import Settings
from quieten.synthetic import make_shot


@pytest.fixture(scope="module")
def shot():
    return make_shot(16, 12, 3, first_frame=1001)


def _roundtrip(text, tmp_path):
    path = tmp_path / "shot.toml"
    path.write_text(text)
    return qc.apply_config(qc.load_config(path), path)


def _assert_layers_exist(settings, frame):
    # every layer the file proposes must be addressable in the frame it came from
    image = read_header(frame)
    for name in [*settings.passes, *settings.pass_overrides, settings.ident, settings.motion]:
        if name is not None:
            image.locate(name)


def test_init_simple_layout_round_trip(shot, tmp_path):
    pattern = shot.write(tmp_path / "simple", layout="simple", reference=False, truth=False)["noisy"]
    # a pattern resolves to its first existing frame, and is proposed as the input
    text = qc.init_config(pattern)
    s = _roundtrip(text, tmp_path)
    assert s.input == str(pattern)
    assert s.passes == [""] and s.pass_overrides == {}
    assert (s.ident, s.id_mode) == ("Pref", "distance")
    assert (s.motion, s.motion_convention) == ("motion", "forward")
    assert "#   id" in text  # the object id channel is listed as not denoised
    _assert_layers_exist(s, tmp_path / "simple" / "shot.1001.exr")


def test_init_cycles_layout_round_trip(shot, tmp_path):
    shot.write(tmp_path / "cyc", layout="cycles", reference=False, truth=False)
    frame = tmp_path / "cyc" / "shot.1001.exr"
    text = qc.init_config(frame)
    assert "Renderer: Blender Cycles" in text
    s = _roundtrip(text, tmp_path)
    # a concrete frame's number becomes the pattern's frame token
    assert s.input == str(tmp_path / "cyc" / "shot.####.exr")
    assert s.passes == ["ViewLayer.Combined"]
    assert (s.ident, s.id_mode) == ("ViewLayer.Pref", "distance")
    assert (s.motion, s.motion_convention) == ("ViewLayer.Vector", "cycles")
    _assert_layers_exist(s, frame)


def test_init_real_cycles_frame(shared_data, tmp_path):
    frame = shared_data / "cycles" / "fast_object" / "noisy_016spp" / "fast_object.0001.exr"
    text = qc.init_config(frame)
    assert "Software 'Blender 5.0.1'" in text and "16 samples" in text
    s = _roundtrip(text, tmp_path)
    L = "ViewLayer."
    assert s.passes == [L + "Combined", L + "Diffuse Direct", L + "Diffuse Indirect",
                        L + "Glossy Direct", L + "Glossy Indirect"]
    assert (s.ident, s.motion, s.motion_convention) == (L + "Pref", L + "Vector", "cycles")
    # data passes are listed for the reader but never denoised
    for data in ("Denoising Albedo", "Normal", "Position", "Object Index"):
        assert f"#   {L}{data}\n" in text and L + data not in s.passes
    _assert_layers_exist(s, frame)


def _write_exr(path, channels, attrs=None):
    h, w = 4, 5
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage} | (attrs or {})
    OpenEXR.File(header, {c: np.zeros((h, w), np.float32) for c in channels}).write(str(path))
    return path


def test_init_proposes_only_what_the_shot_has(tmp_path):
    # beauty alone: no identifier, no motion -> nothing is modelled or run for them
    frame = _write_exr(tmp_path / "plain.0001.exr", ["R", "G", "B", "A"])
    text = qc.init_config(frame)
    assert "[identifier]" not in text and "[motion]" not in text
    assert "Renderer: unknown" in text
    s = _roundtrip(text, tmp_path)
    assert (s.passes, s.ident, s.motion) == ([""], None, None)


def test_init_arnold_like_frame(tmp_path):
    chans = ["R", "G", "B", "A"] + [f"{layer}.{c}" for layer in ("diffuse_direct", "emission",
                                                                 "albedo") for c in "RGB"]
    chans += ["P.X", "P.Y", "P.Z", "motionvector.R", "motionvector.G", "motionvector.B"]
    frame = _write_exr(tmp_path / "beauty.0001.exr", chans, {"arnold/version": "7.2.1.0"})
    text = qc.init_config(frame)
    assert "Renderer: Arnold (header arnold/version" in text
    s = _roundtrip(text, tmp_path)
    assert s.passes == ["", "diffuse_direct"]  # albedo is colour, not light
    assert s.pass_overrides["emission"].skip and "emission" not in s.passes
    assert (s.ident, s.id_mode) == ("P", "distance")  # no Pref: world position
    # a 3-channel motionvector of unverified convention is mentioned, not used
    assert s.motion is None and "Found motionvector" in text


def test_init_vray_object_id(tmp_path):
    chans = ["R", "G", "B"] + [f"VRayLighting.{c}" for c in "RGB"] + \
            [f"VRaySelfIllumination.{c}" for c in "RGB"] + ["VRayObjectID"]
    frame = _write_exr(tmp_path / "v.0001.exr", chans, {"vrayInfo/vraycore": "6.0"})
    s = _roundtrip(text := qc.init_config(frame), tmp_path)
    assert "Renderer: V-Ray" in text
    assert s.passes == ["", "VRayLighting"] and s.pass_overrides["VRaySelfIllumination"].skip
    assert (s.ident, s.id_mode) == ("VRayObjectID", "exact")


def test_init_missing_frame_names_it(tmp_path):
    with pytest.raises(BadInputError, match="nothing.####.exr: no frame"):
        qc.init_config(tmp_path / "nothing.####.exr")


# ---- precedence ------------------------------------------------------------------------------
SHOT = """
preset = "quality"
device = "gpu"
[input]
pattern = "in/shot.####.exr"
[output]
pattern = "out/shot.####.exr"
frames = "1001-1010"
[identifier]
layer = "ViewLayer.Pref"
threshold = 0.02
[motion]
layer = "ViewLayer.Vector"
convention = "cycles"
[defaults]
radius = 3
window = 9
alpha = 0
texture = 2
[passes."ViewLayer.Combined"]
radius = 1
[passes."ViewLayer.Diffuse Direct"]
[passes."ViewLayer.Emit"]
skip = true
"""


def _cli(tmp_path, *flags):
    cfg = tmp_path / "shot.toml"
    cfg.write_text(SHOT)
    argv = ["denoise", "cli/in.####.exr", "-o", "cli/out.####.exr", *flags]
    parser = build_parser()
    ns = parser.parse_args(argv)
    return qc.settings_with_config(cfg, ns, qc.explicit_args(parser, argv))


def test_file_over_defaults(tmp_path):
    path = tmp_path / "shot.toml"
    path.write_text(SHOT)
    s = qc.apply_config(qc.load_config(path), path)
    assert (s.radius, s.window, s.alpha, s.beta) == (3, 9, 0.0, Settings().beta)
    assert isinstance(s.alpha, float)  # a TOML integer for a float knob is converted
    assert s.texture == 2.0 and isinstance(s.texture, float)
    assert (s.device, s.frames, s.id_threshold) == ("gpu", "1001-1010", 0.02)
    assert s.passes == ["ViewLayer.Combined", "ViewLayer.Diffuse Direct"]
    assert s.pass_overrides["ViewLayer.Emit"].skip
    assert s.for_pass("ViewLayer.Combined").radius == 1
    assert s.for_pass("ViewLayer.Diffuse Direct").radius == 3
    assert qc.load_config(path)["preset"] == "quality"


def test_cli_over_file(tmp_path):
    s = _cli(tmp_path, "--window", "5")
    assert (s.input, s.output) == ("cli/in.####.exr", "cli/out.####.exr")  # IN and -o win
    assert (s.window, s.radius) == (5, 3)  # flag given > file > default
    assert s.for_pass("ViewLayer.Combined").radius == 1  # untouched knobs keep per-pass values


def test_explicit_flag_equal_to_default_still_wins(tmp_path):
    # --radius 2 is the parser's default, yet typed on the command line it overrides the file,
    # and a shot-wide flag reaches every pass
    s = _cli(tmp_path, "--radius", "2")
    assert s.radius == 2 and s.for_pass("ViewLayer.Combined").radius == 2


def test_cli_pass_replaces_file_passes_and_unskips(tmp_path):
    s = _cli(tmp_path, "--pass", "ViewLayer.Emit")
    assert s.passes == ["ViewLayer.Emit"] and "ViewLayer.Emit" not in s.pass_overrides


def test_explicit_args_leaves_parser_defaults(tmp_path):
    parser = build_parser()
    argv = ["denoise", "a.####.exr", "-o", "b.####.exr", "--no-spatial", "--pass", "x"]
    assert qc.explicit_args(parser, argv) == {"input", "output", "spatial", "passes"}
    ns = parser.parse_args(["denoise", "a.####.exr", "-o", "b.####.exr"])
    assert ns.radius == Settings().radius and ns.spatial is True  # defaults restored


def test_no_config_equals_plain_flags():
    parser = build_parser()
    argv = ["denoise", "a.####.exr", "-o", "b.####.exr", "--alpha", "0.5"]
    s = qc.settings_with_config(None, parser.parse_args(argv), qc.explicit_args(parser, argv))
    assert s == dataclasses.replace(Settings(input="a.####.exr", output="b.####.exr"), alpha=0.5)


def test_docs_example_loads(tmp_path):
    # the example in docs/config.md must stay a valid config
    doc = (Path(__file__).resolve().parents[1] / "docs" / "config.md").read_text()
    example = doc.split("## Example", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    s = _roundtrip(example, tmp_path)
    assert s.for_pass("ViewLayer.Diffuse Indirect").radius == 3 and s.skip_existing
    assert "ViewLayer.Emit" not in s.passes and len(s.passes) == 5


def test_schema_covers_every_setting():
    # a knob added to Settings must get a config key too, or the file silently cannot set it
    reachable = {f for keys in qc._SCHEMA.values() for _, f in keys.values()}
    reachable |= {"passes", "pass_overrides"}
    assert {f.name for f in dataclasses.fields(Settings)} <= reachable


# ---- errors ----------------------------------------------------------------------------------
def _error(tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(BadInputError) as info:
        qc.apply_config(qc.load_config(path), path)
    message = str(info.value)
    assert message.startswith(str(path) + ": "), message  # every message names the file
    return message


@pytest.mark.parametrize("text, key", [
    ("radious = 2", "unknown key radious"),
    ("[defaults]\nradious = 2", "unknown key defaults.radious (did you mean 'radius'?)"),
    ("[motion]\nlayr = 'v'", "unknown key motion.layr"),
    ('[passes."ViewLayer.Combined"]\nradus = 1', 'unknown key passes."ViewLayer.Combined".radus'),
])
def test_unknown_key(tmp_path, text, key):
    assert key in _error(tmp_path, text)


@pytest.mark.parametrize("text, key", [
    ('[defaults]\nradius = "2"', "defaults.radius: expected an integer, got string '2'"),
    ("[defaults]\nradius = true", "defaults.radius: expected an integer, got boolean"),
    ("[defaults]\nspatial = 1", "defaults.spatial: expected a boolean"),
    ("identifier = 3", "identifier: expected a table"),
    ("[passes]\nbeauty = 1", "passes.beauty: expected a table"),
    ('[passes.""]\nskip = "yes"', 'passes."".skip: expected a boolean'),
    ("device = 1.5", "device: expected a string or integer"),
])
def test_wrong_type(tmp_path, text, key):
    assert key in _error(tmp_path, text)


@pytest.mark.parametrize("text, key", [
    ("[defaults]\nwindow = 6", "defaults.window: 6 is not an odd integer"),
    ('[passes."ViewLayer.Combined"]\nwindow = 4', 'passes."ViewLayer.Combined".window: 4 is not'),
    ("[identifier]\nthreshold = 0", "identifier.threshold: 0.0 must be > 0"),
    ("[motion]\nconvention = 'maya'", "motion.convention: 'maya' is not one of"),
    ("preset = 'best'", "preset: 'best' is not one of fast, balanced, quality"),
    ("[output]\nframes = '1-x'", "output.frames: bad frame range"),
    ("[input]\npattern = 'shot.exr'", "input.pattern: shot.exr: no frame number token"),
    ('[passes.""]\nskip = true', "passes: every pass listed is skipped"),
])
def test_bad_value(tmp_path, text, key):
    assert key in _error(tmp_path, text)


def test_toml_syntax_error_names_line(tmp_path):
    message = _error(tmp_path, "[defaults]\nradius = 2\nwindow = = 7\n")
    assert "not valid TOML" in message and "line 3" in message


def test_missing_file():
    with pytest.raises(BadInputError, match="nowhere/shot.toml: no such config file"):
        qc.load_config("nowhere/shot.toml")


def test_missing_output_names_file_and_key(tmp_path):
    cfg = tmp_path / "shot.toml"
    cfg.write_text("[input]\npattern = 'in.####.exr'\n")
    with pytest.raises(BadInputError, match=r"no output pattern: give -o OUT .*\[output\] pattern in .*shot.toml"):
        qc.settings_with_config(cfg, build_parser().parse_args(["denoise", "x.####.exr", "-o", ""]),
                                {"input"})


def test_write_config_keeps_existing(tmp_path):
    path = tmp_path / "shot.toml"
    qc.write_config(path, "preset = 'fast'\n")
    with pytest.raises(BadInputError, match="exists"):
        qc.write_config(path, "preset = 'quality'\n")
    assert qc.load_config(path)["preset"] == "fast"
    qc.write_config(path, "preset = 'quality'\n", overwrite=True)
    assert qc.load_config(path)["preset"] == "quality"
