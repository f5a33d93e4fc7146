"""Named speed/accuracy presets: ``fast``, ``balanced``, ``quality``.

A preset fills a few knobs of :class:`quieten.settings.Settings` (window radius, stage 4's
search radius and the paper's filter's window K, read mode, stage switches); anything the user sets explicitly wins (defaults < preset <
config file < typed flags). The values were chosen by measurement: ``scripts/quality.py
--sweep`` on the Cycles shots (fast_object, dynamic_light, frames 3..12) measures relMSE,
flicker and seconds per megapixel of each candidate; see docs/benchmarks.md "Presets".

Use::

    from quieten.presets import apply_preset
    s = apply_preset(Settings(input=..., output=...), "balanced")
    s = apply_preset(s, "fast", explicit={"window"})   # keeps s.window
"""
from __future__ import annotations

import dataclasses
from types import MappingProxyType

from quieten.errors import BadInputError
from quieten.settings import Settings

# Chosen by measurement on the Cycles shots (nlm_sweep.py, docs/studies.md; figures and trade:
# docs/benchmarks.md "Presets" and "Stage 4: NLM"): the cost axis is the temporal radius and
# stage 4's search radius; ``window`` is the paper's filter's (--spatial goddard). Nearest reads
# throughout: bilinear lost at every point measured (docs/studies.md).
PRESETS = MappingProxyType({
    "fast": MappingProxyType({"radius": 1, "window": 3, "search": 2, "read": "nearest",
                              "temporal": True, "spatial": True}),
    "balanced": MappingProxyType({"radius": 2, "window": 5, "search": 3, "read": "nearest",
                                  "temporal": True, "spatial": True}),
    "quality": MappingProxyType({"radius": 2, "window": 7, "search": 4, "read": "nearest",
                                 "temporal": True, "spatial": True}),   # = the defaults
    # the temporal stages (r = 1) and OIDN's fast model on their blend, stage 4 off (--spatial
    # auto): lower error, flicker and time than OIDN high per frame on every shot in ../shared
    # (docs/benchmarks.md "Presets"); needs pyoidn (pip install quieten[oidn]),
    # and says so before any frame when it is missing; one OIDN run a frame, as measured
    # (--finish-fallback oidn's second run is not measured at r = 1 with OIDN fast)
    "oidn": MappingProxyType({"radius": 1, "window": 3, "search": 2, "read": "nearest",
                              "temporal": True, "spatial": True, "finish": "oidn",
                              "finish_quality": "fast", "finish_fallback": "none"}),
})
PRESET_NAMES = tuple(PRESETS)
_FIELDS = {f.name for f in dataclasses.fields(Settings)}


def preset_values(name: str) -> dict:
    """The knobs preset ``name`` sets (a copy). ``BadInputError`` for an unknown name."""
    if name not in PRESETS:
        raise BadInputError(f"option --preset: {name!r} is not a preset; choose one of "
                            f"{', '.join(PRESET_NAMES)}")
    return dict(PRESETS[name])


def apply_preset(settings: Settings, name: str | None, explicit=None) -> Settings:
    """``settings`` with preset ``name``'s knobs filled in, validated; None returns it unchanged.

    ``explicit``: the Settings field names the user set (command-line dests, config keys);
    those keep their value in ``settings``. When ``explicit`` is None, a field whose value
    differs from ``Settings()``'s default counts as set (a value typed equal to the default is
    then indistinguishable from the default: pass ``explicit`` where it is known, as the CLI
    does). Per-pass overrides (``pass_overrides``) are left alone, so they still win for their
    pass. When Settings has a ``preset`` field, it records ``name``.
    """
    if name is None:
        return settings.validate()
    values = preset_values(name)
    if explicit is None:
        default = Settings()
        explicit = {k for k in values if getattr(settings, k) != getattr(default, k)}
    changes = {k: v for k, v in values.items() if k in _FIELDS and k not in set(explicit)}
    if "preset" in _FIELDS:
        changes["preset"] = name
    return dataclasses.replace(settings, **changes).validate()
