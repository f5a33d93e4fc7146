"""A knob is declared once (quieten.settings.knob) and every surface follows from it: the CLI
flag and its --help line, the TOML key and the docs' schema table, validation naming the flag,
the settings record in the output header, and the old spellings kept as aliases."""
import subprocess
import sys
from pathlib import Path

import pytest

from quieten import cli, config
from quieten.errors import BadInputError
from quieten.settings import Settings, knobs

ROOT = Path(__file__).resolve().parents[1]


def _settings(*flags):
    return cli.denoise_settings(cli.parse(["denoise", "a.####.exr", "-o", "b.####.exr", *flags]))


def test_every_flag_is_in_help_and_every_key_in_the_schema():
    helps = {cmd: subprocess.run([sys.executable, "-m", "quieten", cmd, "--help"],
                                 capture_output=True, text=True).stdout
             for cmd in ("denoise", "farm")}
    for f, k in knobs():
        if k.flag:   # the farm group is the farm command's own; the rest are on both
            assert k.flag in helps["farm"], k.flag
            assert (k.flag in helps["denoise"]) == (k.group != "farm"), k.flag
        if k.toml:
            section, _, key = k.toml.rpartition(".")
            assert config._SCHEMA[section or None][key][1] == f.name


def test_docs_schema_table_is_the_generated_one():
    doc = (ROOT / "docs" / "config.md").read_text()
    block = doc.split("<!-- schema:begin", 1)[1].split("-->", 1)[1].split("<!-- schema:end -->")[0]
    assert block.strip() == config.schema_table()


@pytest.mark.parametrize("name", [f.name for f, k in knobs() if k.choices and k.flag])
def test_a_choice_outside_the_declared_ones_names_the_flag(name):
    k = dict((f.name, k) for f, k in knobs())[name]
    with pytest.raises(BadInputError, match=f"option {k.flag}"):
        Settings(**{name: "no-such-choice"}).validate()


@pytest.mark.parametrize("name", [f.name for f, k in knobs() if k.low is not None])
def test_a_number_below_its_range_names_the_flag(name):
    k = dict((f.name, k) for f, k in knobs())[name]
    with pytest.raises(BadInputError, match=f"option {k.flag}"):
        Settings(**{name: type(getattr(Settings(), name))(k.low - 1)}).validate()
    Settings(**{name: getattr(Settings(), name)}).validate()   # the default is inside


def test_the_record_holds_the_knobs_that_change_pixels():
    import json
    rec = json.loads(Settings().record())
    assert set(rec) == {f.name for f, k in knobs() if k.record}
    assert {"radius", "window", "rules", "guides", "finish"} <= set(rec)
    assert not {"device", "skip_existing", "io_overlap", "max_memory"} & set(rec)


def test_typed_flag_reaches_its_field_through_the_cli_path():
    s = _settings("--radius", "1", "--window", "5", "--no-spatial", "--read", "bilinear",
                  "--texture", "2", "--no-guides", "--confidence-aov")
    assert (s.radius, s.window, s.spatial, s.read, s.texture, s.guides, s.confidence_aov) == \
        (1, 5, False, "bilinear", 2.0, [], True)


def test_old_rules_spelling_is_an_alias(tmp_path):
    assert _settings("--stats", "reference").rules == "goddard"
    assert _settings("--rules", "goddard").rules == "goddard"
    assert _settings("--stats", "normal").rules == "normal"
    path = tmp_path / "shot.toml"
    path.write_text('[defaults]\nstats = "reference"\n')
    assert config.apply_config(config.load_config(path), path).rules == "goddard"


def test_config_init_lists_the_declared_defaults():
    lines = config._commented_defaults()
    for f, k in knobs():
        if k.init:
            assert any(line.startswith(f"# {k.toml.split('.', 1)[1]} = ") for line in lines), f.name
