"""The command line's shared surface, for ``quieten denoise`` and ``quieten farm`` alike: the
denoise options generated from the knobs (quieten.settings), the parser whose usage errors are
bad input, the Settings a parsed command runs with, and main's logging and error handling."""
from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import sys

from quieten import errors
from quieten.config import explicit_args, settings_with_config
from quieten.errors import QuietenError
from quieten.presets import PRESET_NAMES
from quieten.recognition import auto_settings
from quieten.settings import RULES, RULES_ALIASES, Knob, knobs

log = logging.getLogger(__name__)


GROUPS = {"io": "input and output", "temporal": "temporal stages",
          "spatial": "spatial stage (stage 4: patch non-local means, or the paper's filter)", "device": "device"}


def _help(f, k: Knob) -> str:
    """The knob's help with its unit and default, as every option states them."""
    if not k.show_default or isinstance(f.default, bool):
        return k.help.replace("%", "%%")
    unit = f"{k.unit}, " if k.unit else ""
    default = f.default if not isinstance(f.default, float) else f"{f.default:g}"
    return f"{k.help} ({unit}default {default})".replace("%", "%%")


def _add_knob(group, f, k: Knob) -> None:
    """One Settings knob as an argparse option (dest = the Settings field)."""
    kw = dict(dest=f.name, help=_help(f, k))
    if isinstance(f.default, bool):
        kw["action"] = "store_false" if f.default else "store_true"
    elif f.name in ("passes", "guides", "light_aovs"):
        kw.update(action="append", metavar=k.metavar)
    else:
        kind = int if k.kind == "int" else {int: int, float: float}.get(type(f.default), str)
        if f.default is not None:
            kw["default"] = f.default
        kw.update(type=kind, metavar=k.metavar)
        if k.choices is not None:
            kw["choices"] = k.choices
    flags = ["-o", k.flag] if f.name == "output" else [k.flag]
    group.add_argument(*flags, **kw)


def add_knob_group(group, name: str) -> None:
    """The knobs of one group (``farm``: the farm command's own) as options of ``group``."""
    for f, k in knobs():
        if k.flag is not None and k.group == name:
            _add_knob(group, f, k)


class _RulesAlias(argparse.Action):
    """--stats reference|normal, the old spelling of --rules goddard|normal."""

    def __call__(self, parser, ns, value, option_string=None):
        setattr(ns, "rules", RULES_ALIASES.get(value, value))


def add_denoise_args(p: argparse.ArgumentParser) -> None:
    groups = {name: p.add_argument_group(title) for name, title in GROUPS.items()}
    groups["io"].add_argument("input", metavar="IN", nargs="?",
                              help="input frame pattern, e.g. render/shot.####.exr (or [input] "
                                   "pattern in --config)")
    groups["io"].add_argument("--config", metavar="FILE",
                              help="shot settings (TOML, docs/config.md); flags given here "
                                   "override it")
    groups["io"].add_argument("--no-auto", dest="auto", action="store_false",
                              help="without --config, do not recognise the renderer's layout "
                                   "(beauty, identifier, motion and its convention from the first "
                                   "frame, as 'config --init' does): the default layer, static, "
                                   "no identifier")
    for f, k in knobs():
        if k.flag is None or k.group == "farm":
            continue
        if f.name == "preset":   # its names live in quieten.presets
            k = dataclasses.replace(k, choices=PRESET_NAMES)
        _add_knob(groups[k.group], f, k)
        if f.name == "guides":
            groups[k.group].add_argument("--no-guides", dest="guides", action="store_const",
                                         const=[], help="stage 4 on colour alone (the paper's "
                                                        "filter)")
        if f.name == "rules":
            groups[k.group].add_argument("--stats", dest="rules", action=_RulesAlias,
                                         choices=tuple(RULES_ALIASES) + RULES,
                                         help="alias of --rules (--stats reference = --rules "
                                              "goddard), kept for existing farm scripts")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


class UsageError(errors.BadInputError):
    pass


class Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors are bad input: exit 2, one line, no traceback
        self.print_usage(sys.stderr)
        raise UsageError(message)


def denoise_settings(ns: argparse.Namespace):
    """The Settings a parsed ``quieten denoise`` runs with: defaults < --config (else the
    recognised layout) < typed flags."""
    settings = settings_with_config(ns.config, ns, ns.explicit)
    if ns.config is None and ns.auto:  # no shot file: recognise the layout as config --init does
        settings = auto_settings(settings, ns.explicit)
    return settings


def parse(parser: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """The command line as main() reads it: for denoise, farm and farm-job, ``explicit`` names
    the flags typed (they override --config, whatever their value); ``argv`` the command line."""
    ns = parser.parse_args(argv)
    ns.argv = list(sys.argv[1:] if argv is None else argv)  # farm-job passes its flags on
    if ns.command in ("denoise", "farm", "farm-job"):
        ns.explicit = explicit_args(parser, argv)
    return ns


def run_command(argv: list[str] | None, build_parser, commands: dict) -> int:
    """Parse ``argv`` with ``build_parser()``, set up logging and run ``commands[ns.command]``:
    every user-facing failure one line on stderr and its exit status; a bug keeps its traceback."""
    try:
        ns = parse(build_parser(), argv)
        logging.basicConfig(level=logging.DEBUG if getattr(ns, "verbose", False) else logging.INFO,
                            format="%(asctime)s quieten %(levelname)s: %(message)s",
                            datefmt="%Y-%m-%dT%H:%M:%S", stream=sys.stderr)
        if ns.command is None:
            build_parser().print_help()
            return errors.EXIT_BAD_INPUT
        return commands[ns.command](ns)
    except QuietenError as exc:  # names read from files may hold control characters: escaped
        text = re.sub(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]", lambda m: repr(m.group())[1:-1], str(exc))
        print(f"quieten: error: {text}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("quieten: interrupted", file=sys.stderr)
        return errors.EXIT_INTERRUPTED
    except Exception:  # a bug: keep the traceback for the report, but still a clean exit code
        log.exception("internal error (please report this with the log above)")
        return errors.EXIT_INTERNAL
