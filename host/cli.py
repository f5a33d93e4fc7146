"""The ``quieten`` command line: denoise, devices, demo, config, farm, report.

Every user-facing failure is one line on stderr and a documented exit status; a traceback
means a bug (exit 1).
"""
from __future__ import annotations

import argparse
import logging
import sys

from quieten import args, errors
from quieten.args import Parser, add_denoise_args, denoise_settings
from quieten.config import init_config, write_config
from quieten.demo import run_demo
from quieten.device import Device, all_devices, choose_shape, self_test
from quieten.farm import add_farm_parser, cmd_farm
from quieten.farm_job import add_farm_job_parser, cmd_farm_job
from quieten.report import add_report_parser, cmd_report
from quieten.shot.run import denoise
from quieten.version import __version__

log = logging.getLogger(__name__)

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


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.RawDescriptionHelpFormatter
    p = Parser(prog="quieten", formatter_class=fmt,
                description="Temporal denoiser for ray-traced EXR image sequences "
                            "(OpenCL: GPUs, or PoCL on CPUs).",
                epilog="run 'quieten COMMAND --help' for a command's options\n\n" + EXIT_CODES)
    p.add_argument("--version", action="version", version=f"quieten {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    dn = sub.add_parser("denoise", formatter_class=fmt, help="denoise a frame sequence",
                        description="Denoise EXR frames: trace each pixel through the frames "
                                    "around it, reject samples whose identifier differs, blend "
                                    "them, then refine with a non-local-means filter that acts "
                                    "where the frames disagree.",
                        epilog=DENOISE_EPILOG)
    add_denoise_args(dn)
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
    add_farm_parser(sub)
    add_report_parser(sub)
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
    for info, _ in all_devices():
        line = info.describe()
        if ns.check:
            dev = Device(str(info.index))
            line += f"  check: {self_test(dev)}"
        print(line + "\n    shape: " + choose_shape(info).describe())
    return errors.EXIT_OK


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line as main() reads it (quieten.args.parse on the whole CLI's parser)."""
    return args.parse(build_parser(), argv)


def _cmd_denoise(ns) -> int:
    result = denoise(denoise_settings(ns))
    return errors.EXIT_OK if result.complete else errors.EXIT_IO


def _cmd_config(ns) -> int:
    text = init_config(ns.init)
    if ns.output:
        write_config(ns.output, text, overwrite=ns.force)
        log.info("wrote %s", errors.printable(ns.output))
    else:
        sys.stdout.write(text)
    return errors.EXIT_OK


def _cmd_demo(ns) -> int:
    run_demo(ns.output, device=ns.device)
    return errors.EXIT_OK


def _cmd_report(ns) -> int:
    return cmd_report(ns)


def main(argv: list[str] | None = None) -> int:
    return args.run_command(argv, build_parser, {
        "denoise": _cmd_denoise, "devices": _cmd_devices, "demo": _cmd_demo,
        "config": _cmd_config, "farm": cmd_farm, "report": _cmd_report,
        "farm-job": cmd_farm_job})


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
