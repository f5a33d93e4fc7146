"""The ``quieten`` command line: denoise, devices, demo.

Every user-facing failure is one line on stderr and a documented exit status; a traceback
means a bug (exit 1).
"""
from __future__ import annotations

import argparse
import logging
import sys

from quieten import errors
from quieten.errors import QuietenError
from quieten.settings import (BLUR_MODES, ID_MODES, MOTION_CONVENTIONS, MU_MODES, READ_MODES,
                              STATS_MODES, ZERO_MOTION, ACCEPT_MODES, Settings)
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
  # a Blender Cycles shot: beauty with Pref rejection and Cycles' motion vectors
  quieten denoise render/shot.####.exr -o denoised/shot.####.exr --frames 1001-1050 \\
      --pass ViewLayer.Combined --id ViewLayer.Pref --motion ViewLayer.Vector \\
      --motion-convention cycles
  # two light passes of a locked-off shot, no motion vectors: no tracing is run
  quieten denoise in.%04d.exr -o out.%04d.exr --pass 'ViewLayer.Diffuse Direct' \\
      --pass 'ViewLayer.Glossy Indirect'

{EXIT_CODES}
"""


def _add_denoise_args(p: argparse.ArgumentParser) -> None:
    d = Settings()
    io = p.add_argument_group("input and output")
    io.add_argument("input", metavar="IN", nargs="?",
                    help="input frame pattern, e.g. render/shot.####.exr (or [input] pattern in --config)")
    io.add_argument("-o", "--output", metavar="OUT",
                    help="output frame pattern; every channel not denoised is copied bit-exact")
    io.add_argument("--frames", metavar="SPEC",
                    help="frames to write (default: every frame of IN found on disk)")
    io.add_argument("--pass", dest="passes", action="append", metavar="NAME",
                    help="layer to denoise, repeatable (default: the default layer's RGB(A)); "
                         "names with spaces need quotes")
    io.add_argument("--config", metavar="FILE",
                    help="shot settings (TOML, docs/config.md); flags given here override it")
    io.add_argument("--skip-existing", action="store_true",
                    help="skip frames whose complete output already exists")
    io.add_argument("--overwrite-input", action="store_true",
                    help="allow OUT to equal IN (the input frames are replaced)")
    tr = p.add_argument_group("temporal stages")
    tr.add_argument("--radius", type=int, default=d.radius, metavar="R",
                    help=f"frames used on each side of a frame: 2R+1 in all (frames, default {d.radius}; "
                         "0 disables the temporal stages)")
    tr.add_argument("--id", dest="ident", metavar="NAME",
                    help="identifier layer (Pref, P, object id); samples whose identifier "
                         "differs are rejected (default: none, no rejection)")
    tr.add_argument("--id-mode", choices=ID_MODES, default=d.id_mode,
                    help="distance (Pref/P) or exact (integer ids); auto picks exact for a "
                         "single integer-valued channel (default auto)")
    tr.add_argument("--id-threshold", type=float, default=d.id_threshold, metavar="D",
                    help=f"largest identifier distance accepted, scene units (default {d.id_threshold})")
    tr.add_argument("--motion", metavar="NAME",
                    help="forward motion-vector layer (default: none, the shot is taken as static)")
    tr.add_argument("--motion-convention", choices=MOTION_CONVENTIONS, default=d.motion_convention,
                    help="forward: 2 channels, pixels, x right, y down in EXR rows; cycles: "
                         "Blender's 4-channel Vector pass (default forward)")
    tr.add_argument("--zero-motion", choices=ZERO_MOTION, default=d.zero_motion,
                    help="exactly-zero vectors: trust them, or take them as unknown; auto = "
                         "unknown for cycles, whose world background is always 0 (default auto)")
    tr.add_argument("--accept", choices=ACCEPT_MODES, default=d.accept,
                    help="per-sample acceptance: weigh each traced sample by light change, "
                         "consistency with the noise level and Pref registration (default on)")
    tr.add_argument("--confidence-aov", action="store_true",
                    help="also write each pass's effective number of temporal samples as a "
                         "channel <pass>.quieten_confidence")
    tr.add_argument("--read", choices=READ_MODES, default=d.read,
                    help="how traced samples are read (default nearest)")
    from quieten.presets import PRESET_NAMES
    tr.add_argument("--preset", choices=PRESET_NAMES, default=None,
                    help="speed/accuracy preset chosen by measurement (docs/benchmarks.md, "
                         "Presets): radius, window, read mode; --config and typed flags override it")
    sp = p.add_argument_group("spatial stage (temporally informed non-local means)")
    sp.add_argument("--window", type=int, default=d.window, metavar="K",
                    help=f"spatial window K x K, odd (pixels, default {d.window})")
    sp.add_argument("--alpha", type=float, default=d.alpha, metavar="A",
                    help=f"blur, 0..1: 0 lets sample overlap govern, 1 blurs everywhere "
                         f"(default {d.alpha})")
    sp.add_argument("--beta", type=float, default=d.beta, metavar="B",
                    help=f"contribution: widens a pixel's range so others may contribute "
                         f"(default {d.beta})")
    sp.add_argument("--blur-mode", choices=BLUR_MODES, default=d.blur_mode,
                    help="aggressive weighs mean difference by range difference (default aggressive)")
    sp.add_argument("--texture", type=float, default=d.texture, metavar="KAPPA",
                    help="keep fine texture: a neighbour whose temporal mean lies more than "
                         "KAPPA standard errors from the pixel's counts less (0 = off, the "
                         f"paper's filter; default {d.texture:g}; normal mode only)")
    sp.add_argument("--mu", choices=MU_MODES, default=d.mu,
                    help="pixel centre: plain mean of samples, or the stage-3 blend (default mean)")
    sp.add_argument("--stats", dest="stats_mode", choices=STATS_MODES, default=d.stats_mode,
                    help="reference: the author's C++ rules (zero samples as missing)")
    sp.add_argument("--no-spatial", dest="spatial", action="store_false",
                    help="skip stage 4 (write the temporal blend)")
    sp.add_argument("--guide", dest="guides", action="append", metavar="LAYER",
                    help="guide layer for stage 4 (albedo, normal, Pref/P, depth; repeat for "
                         "several); default: the frame's albedo and normal layers when present")
    sp.add_argument("--no-guides", dest="guides", action="store_const", const=[],
                    help="stage 4 on colour alone (the paper's filter)")
    sp.add_argument("--demodulate", metavar="ALBEDO", default=None,
                    help="denoise colour / ALBEDO layer and multiply back (albedo < 0.02 is "
                         "left undivided)")
    sp.add_argument("--finish", choices=("none", "oidn"), default=d.finish,
                    help="oidn: Intel Open Image Denoise with albedo and normal on the result "
                         "of stages 1-3 (after stage 4 unless --no-spatial); needs "
                         "pip install quieten[oidn] (default none)")
    sp.add_argument("--finish-quality", choices=("fast", "balanced", "high", "default"),
                    default=d.finish_quality, help="OIDN quality (default high)")
    dv = p.add_argument_group("device")
    dv.add_argument("--device", metavar="SPEC",
                    help="device index or name substring (pocl, nvidia, gpu); default "
                         "$QUIETEN_DEVICE, else the first GPU, else the first CPU")
    dv.add_argument("--max-memory", metavar="SIZE",
                    help="device memory cap such as 512M or 2G: frames are processed in bands "
                         "(with halos, identical output) to fit (default: 80%% of the device)")
    dv.add_argument("--vector-width", type=int, default=None, metavar="N",
                    help="pixels per work-item of the vector kernels (1, 2, 4, 8, 16; 1 = "
                         "the scalar kernels); default: the device's shape, shown by "
                         "`quieten devices` (16 on CPUs with 16-float SIMD, 1 on GPUs)")
    dv.add_argument("--no-io-overlap", dest="io_overlap", action="store_false",
                    help="read and write frames in line with the device work (for measuring)")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")


def settings_from_args(ns: argparse.Namespace) -> Settings:
    s = Settings(input=ns.input, output=ns.output, frames=ns.frames,
                 passes=ns.passes or [""], ident=ns.ident, id_mode=ns.id_mode,
                 id_threshold=ns.id_threshold, motion=ns.motion,
                 motion_convention=ns.motion_convention,
                 zero_motion=ns.zero_motion, radius=ns.radius, window=ns.window,
                 alpha=ns.alpha, beta=ns.beta, blur_mode=ns.blur_mode, texture=ns.texture, read=ns.read, mu=ns.mu,
                 stats_mode=ns.stats_mode, spatial=ns.spatial, device=ns.device,
                 skip_existing=ns.skip_existing, overwrite_input=ns.overwrite_input,
                 io_overlap=ns.io_overlap, max_memory=ns.max_memory, accept=ns.accept,
                 vector_width=ns.vector_width,
                 confidence_aov=ns.confidence_aov, guides=ns.guides, demodulate=ns.demodulate,
                 finish=ns.finish, finish_quality=ns.finish_quality, preset=ns.preset)
    return s.validate()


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


def _cmd_denoise(ns) -> int:
    from quieten.pipeline import denoise
    from quieten.config import settings_with_config
    settings = settings_with_config(ns.config, ns, ns.explicit)
    result = denoise(settings)
    return errors.EXIT_OK if result.complete else errors.EXIT_IO


def _cmd_config(ns) -> int:
    from quieten.config import init_config, write_config
    text = init_config(ns.init)
    if ns.output:
        write_config(ns.output, text, overwrite=ns.force)
        log.info("wrote %s", ns.output)
    else:
        sys.stdout.write(text)
    return errors.EXIT_OK


def _cmd_demo(ns) -> int:
    from quieten.demo import run_demo
    run_demo(ns.output, device=ns.device)
    return errors.EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        ns = parser.parse_args(argv)
        logging.basicConfig(level=logging.DEBUG if getattr(ns, "verbose", False) else logging.INFO,
                            format="%(asctime)s quieten %(levelname)s: %(message)s",
                            datefmt="%Y-%m-%dT%H:%M:%S", stream=sys.stderr)
        if ns.command in ("denoise", "farm"):  # which flags were typed: they override --config
            from quieten.config import explicit_args
            ns.explicit = explicit_args(parser, argv)
        if ns.command is None:
            parser.print_help()
            return errors.EXIT_BAD_INPUT
        from quieten.farm import cmd_farm
        return {"denoise": _cmd_denoise, "devices": _cmd_devices, "demo": _cmd_demo,
                "config": _cmd_config, "farm": cmd_farm}[ns.command](ns)
    except QuietenError as exc:
        print(f"quieten: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("quieten: interrupted", file=sys.stderr)
        return errors.EXIT_INTERRUPTED
    except Exception:  # a bug: keep the traceback for the report, but still a clean exit code
        log.exception("internal error (please report this with the log above)")
        return errors.EXIT_INTERNAL


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
