"""Presets: each applies and validates, explicit settings win over a preset, unknown names fail."""
import dataclasses

import pytest

from quieten.errors import BadInputError
from quieten.presets import PRESET_NAMES, PRESETS, apply_preset, preset_values
from quieten.settings import Settings


def test_names_are_the_presets_and_match_the_config_schema():
    assert PRESET_NAMES == ("fast", "balanced", "quality", "oidn")
    from quieten import config
    assert tuple(config.PRESET_NAMES) == PRESET_NAMES   # a config file's preset key accepts these


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_each_preset_applies_and_validates(name):
    s = apply_preset(Settings(input="in.####.exr", output="out.####.exr"), name)
    for key, value in PRESETS[name].items():
        assert getattr(s, key) == value
    assert s.validate() is s
    assert s.input == "in.####.exr" and s.output == "out.####.exr"   # untouched fields stay


def test_presets_order_cost():
    # fast does no more work than balanced, balanced no more than quality: (2r+1) (2 search+1)^2
    cost = {n: (2 * PRESETS[n]["radius"] + 1) * (2 * PRESETS[n]["search"] + 1) ** 2
            for n in PRESET_NAMES}
    assert cost["fast"] <= cost["balanced"] <= cost["quality"]


def test_the_oidn_preset_says_it_needs_pyoidn(tmp_path, monkeypatch):
    """The preset that uses the OIDN finisher runs no stage 4 before it, and without pyoidn
    fails before any frame with the install hint (exit 2)."""
    import builtins
    from quieten import synthetic
    from quieten.shot.run import denoise
    from quieten.settings import stage4
    s = apply_preset(Settings(input="in.####.exr", output="out.####.exr"), "oidn")
    assert s.finish == "oidn" and stage4(s) is None
    shot = synthetic.make_shot(16, 12, 3, camera="pan", spp=8, seed=1)
    src = shot.write(tmp_path, "s.####.exr", reference=False, truth=False)["noisy"]
    real = builtins.__import__

    def no_pyoidn(name, *a, **kw):
        if name == "pyoidn":
            raise ImportError("no pyoidn here")
        return real(name, *a, **kw)
    monkeypatch.setattr(builtins, "__import__", no_pyoidn)
    out = tmp_path / "o" / "o.####.exr"
    with pytest.raises(BadInputError, match=r"pip install quieten\[oidn\]"):
        denoise(apply_preset(Settings(input=str(src), output=str(out)), "oidn"))
    assert not out.parent.exists() or not any(out.parent.iterdir())


def test_explicit_fields_win_over_the_preset():
    s = Settings(window=9, radius=2)
    out = apply_preset(s, "fast", explicit={"window", "radius"})
    assert out.window == 9 and out.radius == 2          # typed, even radius 2 = the default
    assert out.read == PRESETS["fast"]["read"]


def test_without_explicit_set_non_default_values_count_as_explicit():
    out = apply_preset(Settings(window=9), "fast")
    assert out.window == 9
    assert out.radius == PRESETS["fast"]["radius"]


def test_preset_below_config_and_flags_when_used_as_base():
    # the CLI wiring: defaults < preset < config file < flags (apply_config's base argument)
    from quieten.config import apply_config
    base = apply_preset(Settings(), "quality")
    s = apply_config({"defaults": {"window": 3, "radius": 3}}, "<t>", base=base,
                     overrides={"radius": 1})
    assert s.window == 3                                 # the file beats the preset
    assert s.radius == 1                                 # the flag beats the file
    assert s.read == PRESETS["quality"]["read"]          # what neither sets comes from the preset


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(BadInputError, match=r"'fastest' is not a preset; choose one of fast, "
                                            r"balanced, quality"):
        apply_preset(Settings(), "fastest")
    with pytest.raises(BadInputError):
        preset_values("")


def test_none_leaves_settings_unchanged():
    s = Settings(radius=3)
    assert apply_preset(s, None) == s


def test_preset_values_are_a_copy_and_presets_read_only():
    v = preset_values("fast")
    v["radius"] = 99
    assert PRESETS["fast"]["radius"] != 99
    with pytest.raises(TypeError):
        PRESETS["fast"]["radius"] = 5


def test_invalid_explicit_value_still_fails_validation():
    with pytest.raises(BadInputError, match="--window"):
        apply_preset(dataclasses.replace(Settings(), window=4), "balanced", explicit={"window"})


def test_records_the_name_when_settings_has_a_preset_field():
    s = apply_preset(Settings(), "balanced")
    if any(f.name == "preset" for f in dataclasses.fields(Settings)):
        assert s.preset == "balanced"
