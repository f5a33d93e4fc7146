"""The ``quieten`` command line: denoise, devices, demo, config, farm, report.

Every user-facing failure is one line on stderr and a documented exit status; a traceback
means a bug (exit 1).
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import re
import sys

from quieten import errors
from quieten.errors import QuietenError
from quieten.settings import RULES, RULES_ALIASES, Knob, knobs
from quieten.version import __version__

log = logging.getLogger("quieten")

EXIT_CODES = f"""exit status:
  {errors.EXIT_OK}    every requested frame was written
  {errors.EXIT_BAD_INPUT}    bad input: bad option, missing or corrupt frame, absent pass/layer,
       frames of different sizes
  {errors.EXIT_DEVICE}    device failure: no OpenCL device, kernel build or launch failed,
       out of device memory
  {errors.EXIT_IO}    I/O failure: output not writable, disk full
  {errors.EXIT_INTERNAL}    internal error (a bug: please report it with the log)
  {errors.EXIT_INTERRUPTED}  interrupted"""

DENOISE_EPILOG = f"""frame patterns:
  shot.####.exr   4-padded frame numbers (shot.1001.exr); '#' runs and '@' (1 pad) too
  shot.%04d.exr   printf style
  shot.$F4.exr    Houdini style ($F = unpadded)
frame ranges (--frames):
  1001-1100       inclusive range
  1001-1100x2     every second frame
  1,5,9           a list; mixes such as 1-10,20,30-40x5 work too
  Frames outside --frames are still read as temporal context when they exist.

shot settings in one file (docs/config.md):
  quieten config --init render/shot.####.exr -o shot.toml   # proposes passes, id, motion
  quieten denoise --config shot.toml --frames 1001-1050     # flags given override the file

examples:
  # any render without a config: the layout is recognised from the first frame as
  # 'config --init' does (beauty, identifier, motion), each choice logged with its flag
  quieten denoise render/shot.####.exr -o out/shot.####.exr
  # a Blender Cycles shot: beauty with Pref rejection and Cycles' motion vectors
  quieten denoise render/shot.####.exr -o denoised/shot.####.exr --frames 1001-1050 \\
      --pass ViewLayer.Combined --id ViewLayer.Pref --motion ViewLayer.Vector \\
      --motion-convention cycles
  # two light passes of a locked-off shot, no motion vectors: no tracing is run
  quieten denoise in.%04d.exr -o out.%04d.exr --pass 'ViewLayer.Diffuse Direct' \\
      --pass 'ViewLayer.Glossy Indirect'

{EXIT_CODES}
"""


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


def _add_denoise_args(p: argparse.ArgumentParser) -> None:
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
    from quieten.presets import PRESET_NAMES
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


class _UsageError(errors.BadInputError):
    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # usage errors are bad input: exit 2, one line, no traceback
        self.print_usage(sys.stderr)
        raise _UsageError(message)


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = _Parser(prog="quieten", formatter_class=fmt,
                description="Temporal denoiser for ray-traced EXR image sequences "
                            "(OpenCL: GPUs, or PoCL on CPUs).",
                epilog="run 'quieten COMMAND --help' for a command's options\n\n" + EXIT_CODES)
    p.add_argument("--version", action="version", version=f"quieten {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    dn = sub.add_parser("denoise", formatter_class=fmt, help="denoise a frame sequence",
                        description="Denoise EXR frames: trace each pixel through the frames "
                                    "around it, reject samples whose identifier differs, blend "
                                    "them, then refine with a non-local-means filter that acts "
                                    "where the frames disagree.",
                        epilog=DENOISE_EPILOG)
    _add_denoise_args(dn)
    dv = sub.add_parser("devices", help="list OpenCL platforms and devices",
                        description="List every OpenCL device with what matters for quieten; "
                                    "the index or a name substring selects one with --device.")
    dv.add_argument("--check", action="store_true", help="also build and run a tiny kernel on each")
    dm = sub.add_parser("demo", help="denoise a bundled synthetic shot end to end",
                        description="Generate a small synthetic shot (moving objects, noise, "
                                    "motion vectors, Pref), denoise it and print the error "
                                    "before and after.")
    dm.add_argument("-o", "--output", default="quieten-demo", metavar="DIR",
                    help="folder for the demo shot and its result (default ./quieten-demo)")
    dm.add_argument("--device", metavar="SPEC", help="device, as for denoise")
    from quieten.farm import add_farm_parser
    add_farm_parser(sub)
    from quieten.report import add_report_parser
    add_report_parser(sub)
    from quieten.farm_job import add_farm_job_parser
    add_farm_job_parser(sub)
    cf = sub.add_parser("config", help="write a starting shot config from a shot's first frame",
                        description="Inspect the first frame of IN (headers only): recognise the "
                                    "renderer, list the passes, propose identifier and motion; "
                                    "write them as a commented TOML file for --config.")
    cf.add_argument("--init", metavar="IN", required=True,
                    help="first frame of the shot, or its frame pattern")
    cf.add_argument("-o", "--output", metavar="FILE", help="write here (default: stdout)")
    cf.add_argument("--force", action="store_true", help="replace FILE if it exists")
    return p


def _cmd_devices(ns) -> int:
    from quieten.device import Device, all_devices, choose_shape
    for info, _ in all_devices():
        line = info.describe()
        if ns.check:
            dev = Device(str(info.index))
            from quieten.device import self_test
            line += f"  check: {self_test(dev)}"
        print(line + "\n    shape: " + choose_shape(info).describe())
    return errors.EXIT_OK


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line as main() reads it: for denoise and farm, ``explicit`` names the flags
    typed (they override --config, whatever their value)."""
    parser = build_parser()
    ns = parser.parse_args(argv)
    ns.argv = list(sys.argv[1:] if argv is None else argv)  # farm-job passes its flags on
    if ns.command in ("denoise", "farm"):
        from quieten.config import explicit_args
        ns.explicit = explicit_args(parser, argv)
    return ns


def denoise_settings(ns: argparse.Namespace):
    """The Settings a parsed ``quieten denoise`` runs with: defaults < --config (else the
    recognised layout) < typed flags."""
    from quieten.config import settings_with_config
    from quieten.recognise import auto_settings
    settings = settings_with_config(ns.config, ns, ns.explicit)
    if ns.config is None and ns.auto:  # no shot file: recognise the layout as config --init does
        settings = auto_settings(settings, ns.explicit)
    return settings


def _cmd_denoise(ns) -> int:
    from quieten.pipeline import denoise
    result = denoise(denoise_settings(ns))
    return errors.EXIT_OK if result.complete else errors.EXIT_IO


def _cmd_config(ns) -> int:
    from quieten.config import init_config, write_config
    text = init_config(ns.init)
    if ns.output:
        write_config(ns.output, text, overwrite=ns.force)
        log.info("wrote %s", errors.printable(ns.output))
    else:
        sys.stdout.write(text)
    return errors.EXIT_OK


def _cmd_demo(ns) -> int:
    from quieten.demo import run_demo
    run_demo(ns.output, device=ns.device)
    return errors.EXIT_OK


def _cmd_report(ns) -> int:
    from quieten.report import cmd_report
    return cmd_report(ns)


def main(argv: list[str] | None = None) -> int:
    try:
        ns = parse(argv)
        logging.basicConfig(level=logging.DEBUG if getattr(ns, "verbose", False) else logging.INFO,
                            format="%(asctime)s quieten %(levelname)s: %(message)s",
                            datefmt="%Y-%m-%dT%H:%M:%S", stream=sys.stderr)
        if ns.command is None:
            build_parser().print_help()
            return errors.EXIT_BAD_INPUT
        from quieten.farm import cmd_farm
        from quieten.farm_job import cmd_farm_job
        return {"denoise": _cmd_denoise, "devices": _cmd_devices, "demo": _cmd_demo,
                "config": _cmd_config, "farm": cmd_farm, "report": _cmd_report,
                "farm-job": cmd_farm_job}[ns.command](ns)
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
