"""A shot's settings in one TOML file (``quieten denoise --config shot.toml``).

Precedence, lowest first: :class:`~quieten.settings.Settings` defaults < the config file <
flags given explicitly on the command line. The schema is in ``docs/config.md``; every key maps
onto one ``Settings`` / ``PassSettings`` field, and values are checked by ``Settings.validate()``
so the file and the CLI share one set of rules. Every error names the file and the dotted key.

:func:`init_config` writes a starting file from the headers of a shot's first frame: renderer,
passes to denoise, passes to skip, identifier and motion layers, each choice commented.
"""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import os
import re
import sys
import textwrap
import tomllib
from pathlib import Path
from typing import Any

from quieten import atomic
from quieten import channels as chan
from quieten import recognition as layers
from quieten.aovs import proposals
from quieten.errors import BadInputError, OutputError
from quieten.exr import read_header
from quieten.frames import FramePattern, parse_frames, sequence_step
from quieten.settings import RULES_ALIASES, PassSettings, Settings, knobs

from quieten.presets import PRESET_NAMES, apply_preset

_SETTINGS_FIELDS = {f.name for f in dataclasses.fields(Settings)}

# Schema: section -> key -> (accepted type, Settings field). None = top level. Generated from
# the knob declarations in quieten.settings; a float key accepts a TOML integer (alpha = 0);
# an int key never accepts a boolean.
_STR, _INT, _FLOAT, _BOOL, _STR_OR_INT = "string", "integer", "number", "boolean", "string or integer"
_STR_LIST = "array of strings"


def _toml_kind(f, k) -> str:
    if k.kind == "str_or_int":
        return _STR_OR_INT
    if k.kind == "int":
        return _INT
    if isinstance(f.default, bool):
        return _BOOL
    if isinstance(f.default, int):
        return _INT
    if isinstance(f.default, float):
        return _FLOAT
    return _STR_LIST if f.name in ("guides", "light_aovs") else _STR


def _schema() -> dict[str | None, dict[str, tuple[str, str]]]:
    out: dict[str | None, dict[str, tuple[str, str]]] = {None: {}}
    for f, k in knobs():
        if k.toml is None:
            continue
        section, _, key = k.toml.rpartition(".")
        out.setdefault(section or None, {})[key] = (_toml_kind(f, k), f.name)
    return out


_SCHEMA = _schema()
# Old spellings a file may still use: [defaults] stats = "reference" is rules = "goddard".
_KEY_ALIASES = {("defaults", "stats"): "rules"}
_PASS_KEYS = {"radius": _INT, "window": _INT, "alpha": _FLOAT, "beta": _FLOAT, "skip": _BOOL}
_TABLES = tuple(k for k in _SCHEMA if k is not None) + ("passes",)

# Settings.validate() names CLI options; a file's errors must name the file's key instead.
_OPTION_KEY = {k.flag: k.toml for _, k in knobs() if k.flag and k.toml} | {"--pass": "passes"}


def schema_table() -> str:
    """The markdown table of every key (docs/config.md holds it; a test keeps the two equal)."""
    rows = ["| key | type | Settings field | flag | meaning |", "|---|---|---|---|---|"]
    for f, k in knobs():
        if k.toml is None:
            continue
        section, _, key = k.toml.rpartition(".")
        name = f"`[{section}] {key}`" if section else f"`{key}`"
        flag = "`IN`" if f.name == "input" else f"`{k.flag}`" if k.flag else ""
        meaning = k.help + (f"; one of {', '.join(f'`{c}`' for c in k.choices)}"
                            if k.choices else "")
        rows.append(f"| {name} | {_toml_kind(f, k)} | `{f.name}` | {flag} | {meaning} |")
    rows += ['| `[passes."NAME"]` | table | `passes`, `pass_overrides` | `--pass` | a pass to '
             'denoise (see below) |',
             '| `[passes."NAME"] radius`, `window`, `alpha`, `beta` | as in `[defaults]` | '
             '`PassSettings` | | this pass\'s own value |',
             '| `[passes."NAME"] skip` | boolean | `PassSettings.skip` | | do not denoise: copy '
             'untouched |']
    return "\n".join(rows)


# Per-pass knobs that an explicit shot-wide CLI flag overrides in every pass.
_PASS_KNOBS = ("radius", "window", "alpha", "beta")


# ---- keys and errors -------------------------------------------------------------------------
def _key_part(name: str) -> str:
    """One key as TOML writes it: bare when it can be, else quoted."""
    if name and re.fullmatch(r"[A-Za-z0-9_-]+", name):
        return name
    return '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


def dotted(*parts: str) -> str:
    """``('passes', 'ViewLayer.Emit', 'skip')`` -> ``passes."ViewLayer.Emit".skip``."""
    return ".".join(_key_part(p) for p in parts)


def _fail(source, key: str | None, message: str):
    where = f"{source}: {key}: " if key else f"{source}: "
    raise BadInputError(where + message)


def _unknown(source, path: tuple[str, ...], name: str, allowed) -> None:
    hint = difflib.get_close_matches(name, list(allowed), n=1)
    also = f" (did you mean {hint[0]!r}?)" if hint else ""
    keys = ", ".join(allowed)
    _fail(source, None, f"unknown key {dotted(*path, name)}{also}; "
                        f"{'[' + dotted(*path) + ']' if path else 'top-level'} keys: {keys}")


def _typed(source, key: str, value, kind: str):
    """The value converted to its Settings type, or an error naming the key."""
    ok = {_STR: isinstance(value, str),
          _BOOL: isinstance(value, bool),
          _INT: isinstance(value, int) and not isinstance(value, bool),
          _FLOAT: isinstance(value, (int, float)) and not isinstance(value, bool),
          _STR_OR_INT: isinstance(value, str) or (isinstance(value, int)
                                                  and not isinstance(value, bool)),
          _STR_LIST: isinstance(value, list) and all(isinstance(v, str) for v in value)}[kind]
    if not ok:
        article = "an" if kind[0] in "aeiou" else "a"
        _fail(source, key, f"expected {article} {kind}, got {_toml_type(value)} {value!r}")
    if kind == _FLOAT:
        return float(value)
    if kind == _STR_OR_INT:
        return str(value)
    if kind == _STR_LIST:
        return list(value)
    return value


def _toml_type(value) -> str:
    for t, name in ((bool, "boolean"), (int, "integer"), (float, "float"), (str, "string"),
                    (dict, "table"), (list, "array")):
        if isinstance(value, t):
            return name
    return type(value).__name__  # dates and times


# ---- reading ---------------------------------------------------------------------------------
def load_config(path: str | os.PathLike) -> dict:
    """The TOML file, parsed and checked against the schema (keys and types; values are
    checked when settings are built). ``BadInputError`` naming the file otherwise."""
    path = Path(path)
    if not path.exists():
        raise BadInputError(f"{path}: no such config file")
    if path.is_dir():
        raise BadInputError(f"{path}: is a folder, not a config file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise OutputError(f"{path}: cannot read config file ({exc.strerror})") from None
    return loads_config(data, source=path)


def loads_config(text: str | bytes, source: str | os.PathLike = "<config>") -> dict:
    """As :func:`load_config`, from TOML text; ``source`` names it in errors."""
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise BadInputError(f"{source}: not UTF-8 text (byte {exc.start})") from None
    try:
        config = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:  # its message carries "(at line N, column M)"
        raise BadInputError(f"{source}: not valid TOML: {exc}") from None
    for (section, old), new in _KEY_ALIASES.items():  # an old key reads as its new one
        table = config.get(section)
        if isinstance(table, dict) and old in table and new not in table:
            value = table.pop(old)
            table[new] = RULES_ALIASES.get(value, value) if isinstance(value, str) else value
    _check_schema(config, source)
    return config


def _check_schema(config: dict, source) -> None:
    top = _SCHEMA[None]
    for name, value in config.items():
        if name in _TABLES:
            if not isinstance(value, dict):
                _fail(source, name, f"expected a table [{name}], got {_toml_type(value)} {value!r}")
        elif name in top:
            _typed(source, name, value, top[name][0])
        else:
            _unknown(source, (), name, list(top) + [f"[{t}]" for t in _TABLES])
    for section, keys in _SCHEMA.items():
        if section is None:
            continue
        for name, value in config.get(section, {}).items():
            if name not in keys:
                _unknown(source, (section,), name, keys)
            _typed(source, dotted(section, name), value, keys[name][0])
    for pass_name, table in config.get("passes", {}).items():
        if not isinstance(table, dict):
            _fail(source, dotted("passes", pass_name),
                  f"expected a table [{dotted('passes', pass_name)}], got "
                  f"{_toml_type(table)} {table!r}")
        for name, value in table.items():
            if name not in _PASS_KEYS:
                _unknown(source, ("passes", pass_name), name, _PASS_KEYS)
            _typed(source, dotted("passes", pass_name, name), value, _PASS_KEYS[name])


# ---- building Settings -----------------------------------------------------------------------
def _rename_option(exc: BadInputError, source, key_of) -> BadInputError:
    """Re-word a ``validate()`` error ("option --window: ...") to name the file's key."""
    text = str(exc)
    m = re.match(r"option (--[\w-]+): (.*)", text, re.S)
    if not m:
        return BadInputError(f"{source}: {text}")
    return BadInputError(f"{source}: {key_of(m.group(1))}: {m.group(2)}")


def apply_config(config: dict, source: str | os.PathLike = "<config>",
                 base: Settings | None = None, overrides: dict[str, Any] | None = None) -> Settings:
    """Settings = ``base`` (default ``Settings()``) < ``config`` < ``overrides``.

    ``overrides`` maps Settings field names to values given explicitly on the command line.
    The file's values are validated on their own first, so an error in the file names the
    file and its key even when a flag would override it; then the flags are applied and the
    result validated again (an error there names the option, as without a config file).
    """
    fields: dict[str, Any] = {}
    preset = config.get("preset")
    if preset is not None and preset not in PRESET_NAMES:
        _fail(source, "preset", f"{preset!r} is not one of {', '.join(PRESET_NAMES)}")
    for section, keys in _SCHEMA.items():
        table = config if section is None else config.get(section, {})
        for name, (kind, field) in keys.items():
            if name in table:
                fields[field] = _typed(source, dotted(*filter(None, (section, name))),
                                       table[name], kind)
    if "preset" not in _SETTINGS_FIELDS:  # until Settings has a preset field: load_config keeps it
        fields.pop("preset", None)
    _check_patterns(fields, source)

    passes, pass_overrides = [], {}
    if "passes" in config:
        for name, table in config["passes"].items():
            over = PassSettings(name=name, **{k: (float(v) if _PASS_KEYS[k] == _FLOAT else v)
                                              for k, v in table.items()})
            if not over.skip:
                passes.append(name)
            if over.skip or any(getattr(over, k) is not None for k in _PASS_KNOBS):
                pass_overrides[name] = over
        if not passes:
            _fail(source, "passes", "every pass listed is skipped: nothing to denoise "
                                    "(list at least one pass without skip = true)")
        fields["passes"] = passes
        fields["pass_overrides"] = pass_overrides

    base = base if base is not None else Settings()
    from_file = dataclasses.replace(base, **fields)
    try:
        from_file.validate()
    except BadInputError as exc:
        raise _rename_option(exc, source, lambda opt: _OPTION_KEY.get(opt, opt)) from None
    for name in pass_overrides:
        try:
            from_file.for_pass(name)
        except BadInputError as exc:
            raise _rename_option(exc, source,
                                 lambda opt: dotted("passes", name, opt.lstrip("-"))) from None
    return _apply_overrides(from_file, overrides or {})


def _check_patterns(fields: dict, source) -> None:
    for key, field in (("input.pattern", "input"), ("output.pattern", "output")):
        if fields.get(field):
            try:
                FramePattern(fields[field])
            except BadInputError as exc:
                _fail(source, key, str(exc))
    if fields.get("frames") is not None:
        try:
            parse_frames(fields["frames"])
        except BadInputError as exc:
            _fail(source, "output.frames", str(exc))


def _apply_overrides(settings: Settings, overrides: dict[str, Any]) -> Settings:
    changes = {k: v for k, v in overrides.items() if k in _SETTINGS_FIELDS}
    pass_overrides = {n: dataclasses.replace(o) for n, o in settings.pass_overrides.items()}
    # A shot-wide flag such as --radius 0 must reach every pass, or it would look ignored.
    for knob in _PASS_KNOBS:
        if knob in changes:
            for over in pass_overrides.values():
                setattr(over, knob, None)
    # A pass named with --pass is denoised even if the file says skip.
    if changes.get("passes"):
        for name in changes["passes"]:
            if name in pass_overrides:
                pass_overrides[name].skip = False
    changes["pass_overrides"] = {n: o for n, o in pass_overrides.items()
                                 if o.skip or any(getattr(o, k) is not None for k in _PASS_KNOBS)}
    return dataclasses.replace(settings, **changes).validate()


# ---- the command line ------------------------------------------------------------------------
def explicit_args(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> set[str]:
    """The ``dest`` of every argument given on the command line ``argv`` (default
    ``sys.argv[1:]``), whatever its value: ``--radius 2`` counts even though 2 is the default.

    How: ``argv`` is parsed a second time with every default (of the parser and its
    subparsers) replaced by ``argparse.SUPPRESS``, so only the arguments present land in the
    namespace; the defaults are restored afterwards. Call it after a successful
    ``parse_args(argv)`` (errors were reported there).
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    saved_actions, saved_defaults, seen, sub_dests = [], [], set(), set()

    def suppress(p):
        if id(p) in seen:  # aliases list one subparser twice
            return
        seen.add(id(p))
        saved_defaults.append((p, p._defaults))
        p._defaults = {}
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                sub_dests.add(action.dest)
                for child in action.choices.values():
                    suppress(child)
            elif action.default is not argparse.SUPPRESS:
                saved_actions.append((action, action.default))
                action.default = argparse.SUPPRESS

    suppress(parser)
    try:
        ns = parser.parse_args(argv)
    finally:
        for action, default in saved_actions:
            action.default = default
        for p, defaults in saved_defaults:
            p._defaults = defaults
    return set(vars(ns)) - sub_dests


def cli_overrides(ns: argparse.Namespace, explicit: set[str]) -> dict[str, Any]:
    """Settings field -> value for the flags given explicitly (the namespace's ``dest`` names
    are Settings field names; others, such as ``verbose`` or ``config``, are not settings)."""
    return {d: getattr(ns, d) for d in explicit if d in _SETTINGS_FIELDS and hasattr(ns, d)}


def settings_with_config(config_path: str | os.PathLike | None, ns: argparse.Namespace,
                         explicit: set[str]) -> Settings:
    """What ``quieten denoise`` runs with: defaults < ``config_path`` (None: no file) < the
    flags in ``explicit`` (see :func:`explicit_args`). ``BadInputError`` when no input or no
    output pattern is given by either."""
    overrides = cli_overrides(ns, explicit)
    config = load_config(config_path) if config_path is not None else {}
    # defaults < preset (flag, else the file's) < the file's values < typed flags
    base = apply_preset(Settings(), overrides.get("preset") or config.get("preset"))
    if config_path is None:
        settings = _apply_overrides(base, overrides)
    else:
        settings = apply_config(config, config_path, base=base, overrides=overrides)
    for field, flag, key in (("input", "IN", "[input] pattern"), ("output", "-o OUT", "[output] pattern")):
        if not getattr(settings, field):
            also = f" or {key} in {config_path}" if config_path is not None else ""
            raise BadInputError(f"no {field} pattern: give {flag} on the command line{also}")
    return settings


# ---- writing a starting file -----------------------------------------------------------------
def _commented_defaults() -> list[str]:
    """The [defaults] knobs declared with an ``init`` comment, commented out at their defaults."""
    lines = []
    for f, k in knobs():
        if k.init and k.toml and k.toml.startswith("defaults."):
            assign = f"{k.toml.split('.', 1)[1]} = {f.default!r}"
            lines.append(f"# {assign:<20} # {k.init}")
    return lines

def write_config(path: str | os.PathLike, text: str, overwrite: bool = False) -> None:
    """Write ``text`` to ``path`` atomically; an existing file is kept unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise BadInputError(f"{path}: exists (use --force to replace it)")
    try:
        atomic.write_text(path, text)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror})") from None


def _first_frame(first: str | os.PathLike) -> tuple[Path, str]:
    """(the file to inspect, the input pattern to propose)."""
    text = os.fspath(first)
    try:
        pattern = FramePattern(text)
    except BadInputError:
        pattern = None
    if pattern is not None and not Path(text).exists():
        frames = pattern.existing_frames()
        if not frames:
            raise BadInputError(f"{text}: no frame of this pattern exists")
        return pattern.path(frames[0]), text
    path = Path(text)
    # Propose the pattern of a concrete frame: its last run of digits becomes '#'s.
    m = list(re.finditer(r"\d+", path.name))
    if m:
        d = m[-1]
        proposed = str(path.with_name(path.name[:d.start()] + "#" * len(d.group())
                                      + path.name[d.end():]))
    else:
        proposed = text
    return path, proposed


def _shot_section(pattern: str) -> list[str]:
    """``[shot] range`` from the frames of ``pattern`` on disk now: fixed here, so that a handle
    frame not rendered yet stops a later run instead of being dropped (docs/farm.md)."""
    try:
        frames = FramePattern(pattern).existing_frames()
    except BadInputError:
        frames = []
    lines = ["[shot]", *_comment(
        "The shot's frames and step. A handle frame inside this range that is not on disk "
        "stops a run (exit 2) instead of being dropped, so every chunk of a farm run sees the "
        "same shot; guide bandwidths and --id-mode auto are decided per frame from its own "
        "window (docs/farm.md).")]
    if not frames:
        return lines + ["# range = \"1001-1100\"", "# allow_missing_handles = false", ""]
    step = sequence_step(frames)
    spec = f"{frames[0]}-{frames[-1]}" + (f"x{step}" if step > 1 else "")
    expected = set(range(frames[0], frames[-1] + 1, step))
    if len(frames) == 1:
        spec = str(frames[0])
    lines.append(f"range = {_toml_str(spec)}")
    gaps = sorted(expected - set(frames))
    if gaps:
        lines += _comment(f"Not on disk when this file was written: {len(gaps)} frame(s), "
                          f"first {gaps[0]}.")
    return lines + ["# allow_missing_handles = false   # true: denoise without a missing "
                    "handle (logged, recorded in the output header)", ""]


def _comment(text: str) -> list[str]:
    return textwrap.wrap(text, 96, initial_indent="# ", subsequent_indent="#   ")


def _toml_str(value: str) -> str:
    return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _light_aov_proposal(found) -> list[str]:
    """The light passes recognised (Cycles, Arnold, Karma naming) as a commented light_aovs
    list: co-denoised with the beauty they keep adding up to it (docs/light_aovs.md)."""
    names = proposals(found)
    if not names:
        return []
    return _comment("Light passes recognised: co-denoise them with the beauty (its weights, so "
                    "that they still add up to it) by uncommenting light_aovs and removing "
                    "their [passes] tables below; as they are, each is denoised on its own.") + [
        "# light_aovs = [" + ", ".join(_toml_str(n) for n in names) + "]"]


def init_config(first: str | os.PathLike) -> str:
    """A starting config (TOML text) for the shot whose first frame is ``first`` (a file, or a
    frame pattern: its first existing frame is read). Only headers are read."""
    path, pattern = _first_frame(first)
    image = read_header(path)
    found = layers.recognise(image)  # one recognition, shared with denoise (quieten.recognition)
    renderer, why, ident, motion = found.renderer, found.why, found.ident, found.motion

    lines = [
        "# quieten shot settings: written by `quieten config --init` from",
        f"#   {path}",
        *_comment(f"Renderer: {renderer} ({why})."),
        "# Run: quieten denoise --config THIS.toml [-o OUT] [--frames A-B]; a flag given on the",
        "# command line overrides the value here. Every key: docs/config.md.",
        "",
        f"# preset = \"balanced\"   # {' | '.join(PRESET_NAMES)}",
        "# device = \"gpu\"        # index or name substring (default $QUIETEN_DEVICE, else the first GPU)",
        "",
        "[input]",
        f"pattern = {_toml_str(pattern)}",
        "",
        "[output]",
        "# pattern = \"denoised/shot.####.exr\"   # or -o OUT; channels not denoised are copied bit-exact",
        "# frames = \"1001-1100\"                 # or --frames; default every frame of the input",
        "# compression = \"lossless-when-needed\"  # or --compression: keep, zip, piz, dwaa, ...",
        "",
    ]
    lines += _shot_section(pattern)
    if ident:
        lines += ["[identifier]", *_comment(f"{ident[0]}: {ident[2]}."), f"layer = {_toml_str(ident[0])}",
                  f"mode = {_toml_str(ident[1])}"]
        if ident[1] == "distance":
            lines.append("# threshold = 0.05   # largest distance accepted, scene units: "
                         "set it from the scene's scale")
        lines.append("")
    else:
        lines += ["# No identifier layer (Pref, P, object id): no sample rejection by identity.", ""]
    if motion:
        lines += ["[motion]", *_comment(f"{motion[0]}: {motion[2]}."), f"layer = {_toml_str(motion[0])}",
                  f"convention = {_toml_str(motion[1])}", ""]
    else:
        lines += _comment("No motion layer in a known convention: the shot is taken as static "
                          "(no tracing is run).")
        if found.other_motion:
            lines += _comment(f"Found {', '.join(found.other_motion)}: convention not verified; "
                              "convert it to forward pixels (x right, y down) to use it.")
        lines.append("")

    lines += [
        "[defaults]",
        "# Left commented so that a preset and quieten's defaults apply; uncomment to fix one.",
    ] + _commented_defaults() + _light_aov_proposal(found) + [""]

    lines.append("# Passes to denoise, in order; per pass: radius, window, alpha, beta, or skip = true.")
    for name, chs, kind in found.denoise:
        comps = ",".join(chan.split_channel(c)[1] for c in chs)
        note = {"beauty": "beauty", "light": "light pass",
                "colour": "the first colour layer (no pass looked like beauty or light)"}[kind]
        lines += [f"[{dotted('passes', name)}]",
                  f"# {note} ({comps})" + (": the default layer" if name == "" else ""), ""]
    for name, chs in found.skips:
        lines += [f"[{dotted('passes', name)}]",
                  "# emission / environment: seen directly, not sampled, so not noisy: copied untouched",
                  "skip = true", ""]
    if found.data:
        lines.append("# Not denoised (data, colour and unrecognised passes: copied untouched):")
        lines += [f"#   {n}" for n in found.data]
    return "\n".join(lines).rstrip() + "\n"
