"""``quieten farm-job``: the job description a farm manager reads (Deadline, OpenCue, Tractor)
for a shot denoised in frame-range chunks, each task ``quieten denoise ... --frames S-E
--skip-existing`` (docs/farm.md). The farm contract (a frame's output is a function of its own
window) makes any chunking write the bytes of one whole-shot run; what a manager must know is
that a task of frames a..b needs the renders of a-r..b+r first:

- Deadline: job info + plugin info (the stock CommandLine plugin), a frame dependency on the
  render job (``JobDependencies``, ``IsFrameDependent``) offset by -r..+r frames
  (``FrameDependencyOffsetStart`` / ``FrameDependencyOffsetEnd``);
- OpenCue: a job spec (XML) with one layer over the frame range in chunks, and per task a
  ``FRAME_ON_FRAME`` dependency on each render frame of its window;
- Tractor: a job script (.alf, Tcl), one task per chunk; Tractor has no dependency on a task
  of another job, so the job waits for the render job (``-afterjids``).
"""
from __future__ import annotations

import argparse
import getpass
import html
import logging
import os
import re
from dataclasses import dataclass
from pathlib import Path

from quieten import errors
from quieten.args import add_denoise_args, denoise_settings
from quieten.errors import BadInputError, OutputError
from quieten.farm import requested_frames, split_chunks
from quieten.frames import FramePattern, frames_text, parse_frames, sequence_step
from quieten.report import write_text_atomic

log = logging.getLogger("quieten")

MANAGERS = ("deadline", "opencue", "tractor")
DEFAULT_CHUNK = 10
# farm-job's own options (value-taking): not passed on to the tasks' denoise command
OWN_OPTIONS = ("--chunk-size", "--manager", "--render-job", "--render-layer", "--job-name",
               "--job-dir", "--executable", "--show", "--shot")
# denoise options each task sets itself
TASK_OPTIONS = ("--frames",)
TASK_FLAGS = ("--skip-existing",)
PATH_OPTIONS = ("-o", "--output", "--config")  # made absolute: tasks run in another folder
# each manager's per-task substitution of the task's first and last frame
DEADLINE_FRAMES = ("<STARTFRAME>", "<ENDFRAME>")
OPENCUE_FRAMES = ("#FRAME_START#", "#FRAME_END#")


@dataclass
class FarmJob:
    """A shot's denoise as farm tasks: ``args`` is the denoise command without ``--frames``."""
    name: str
    executable: str
    args: list[str]
    frames: list[int]        # every frame the job writes
    chunks: list[list[int]]  # one task each, in order
    step: int
    radius: int
    shot: list[int]          # the shot range (handles come from it)
    render_job: str | None
    render_layer: str | None
    show: str
    shot_name: str

    def frames_arg(self, first: str, last: str) -> str:
        """``--frames`` of one task: first-last (every step-th frame)."""
        return f"{first}-{last}" + (f"x{self.step}" if self.step > 1 else "")

    def task_command(self, first: str, last: str) -> list[str]:
        return [self.executable, "denoise", *self.args, "--frames", self.frames_arg(first, last),
                "--skip-existing"]

    def window(self, chunk: list[int]) -> list[int]:
        """The input frames a task reads: r steps beyond its ends, within the shot range."""
        shot = set(self.shot)
        d = self.radius * self.step
        return [g for g in range(chunk[0] - d, chunk[-1] + d + 1, self.step) if g in shot]


# ----------------------------------------------------------------------------- the command
def passed_on(argv: list[str], inp: str) -> list[str]:
    """The denoise arguments of a ``farm-job`` command line: its own options, ``--frames`` and
    ``--skip-existing`` left out (each task sets them), paths made absolute."""
    out, i = [], 0
    argv = list(argv)
    if argv and argv[0] == "farm-job":
        argv = argv[1:]
    while i < len(argv):
        a = argv[i]
        name, eq, value = a.partition("=")
        if name in OWN_OPTIONS + TASK_OPTIONS:
            i += 1 if eq else 2
            continue
        if a in TASK_FLAGS:
            i += 1
            continue
        if a == inp:
            out.append(os.path.abspath(a))
        elif name in PATH_OPTIONS:
            if eq:
                out.append(f"{name}={os.path.abspath(value)}")
            else:
                out += [a, os.path.abspath(argv[i + 1])]
                i += 1
        else:
            out.append(a)
        i += 1
    return out


def make_job(settings, argv: list[str], chunk_size: int, *, name: str | None = None,
             executable: str = "quieten", render_job: str | None = None,
             render_layer: str | None = None, show: str = "default",
             shot_name: str | None = None) -> FarmJob:
    """The job of ``settings`` (as ``quieten denoise`` resolves them), in chunks of
    ``chunk_size`` frames; ``argv`` is the farm-job command line (its denoise flags are passed
    on verbatim)."""
    inp = FramePattern(settings.input)
    existing = inp.existing_frames()
    shot = parse_frames(settings.shot_range) if settings.shot_range else existing
    if not shot:
        raise BadInputError(f"{inp}: no frames found (and no --shot-range)")
    frames = requested_frames(settings)
    outside = sorted(set(frames) - set(shot))
    if outside:
        raise BadInputError(f"{inp.path(outside[0])}: requested frame {outside[0]} is not a frame "
                            f"of the shot range {frames_text(shot)}")
    step = sequence_step(shot)
    chunks = split_chunks(frames, chunk_size)
    for c in chunks:
        if c != list(range(c[0], c[-1] + 1, step)):
            raise BadInputError(f"--frames {settings.frames}: chunk {frames_text(c)} is not one "
                                f"range of step {step}: a farm task takes first-last frames")
    radius = settings.radius if settings.temporal else 0
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", Path(str(inp)).name.split("#")[0].split("%")[0]
                  .split("$")[0].rstrip("._") or "shot")
    args = passed_on(argv, settings.input)
    if not any(a == os.path.abspath(settings.input) for a in args):
        args.insert(0, os.path.abspath(settings.input))  # IN from --config: stated for the task
    return FarmJob(name or f"{stem}_denoise", executable, args, frames, chunks, step, radius,
                   list(shot), render_job, render_layer, show, shot_name or stem)


# ----------------------------------------------------------------------------- quoting
def command_line(args: list[str]) -> str:
    """One command-line string the way Deadline's CommandLine plugin takes its Arguments:
    double quotes around a word with spaces or quotes, inner quotes and backslashes escaped."""
    out = []
    for a in args:
        if a and not re.search(r'[\s"\\\']', a):
            out.append(a)
        else:
            out.append('"' + a.replace("\\", "\\\\").replace('"', '\\"') + '"')
    return " ".join(out)


def tcl_word(s: str) -> str:
    """``s`` as one Tcl word: bare when it holds no special character, else braced (when its
    braces balance and it ends in no backslash), else backslash-escaped."""
    if s and re.fullmatch(r"[A-Za-z0-9_.,:/=+@%<>#-]+", s):
        return s
    depth, ok = 0, "\\" not in s
    for ch in s:
        depth += {"{": 1, "}": -1}.get(ch, 0)
        ok = ok and depth >= 0
    if ok and depth == 0:
        return "{" + s + "}"
    return re.sub(r'([\\{}\[\]$"; \t\n])', r"\\\1", s) or "{}"


# ----------------------------------------------------------------------------- the files
def deadline_files(job: FarmJob) -> dict[str, str]:
    r = job.radius * job.step
    info = [("Plugin", "CommandLine"), ("Name", job.name), ("Frames", frames_text(job.frames)),
            ("ChunkSize", str(len(job.chunks[0])))]
    if job.render_job:
        info += [("JobDependencies", job.render_job), ("IsFrameDependent", "true"),
                 ("FrameDependencyOffsetStart", str(-r)), ("FrameDependencyOffsetEnd", str(r)),
                 ("ResumeOnCompleteDependencies", "true")]
    plugin = [("Executable", job.executable),
              ("Arguments", command_line(job.task_command(*DEADLINE_FRAMES)[1:])),
              ("Shell", "default"), ("ShellExecute", "False"), ("SingleFramesOnly", "False")]
    text = lambda pairs: "".join(f"{k}={v}\n" for k, v in pairs)  # noqa: E731
    return {f"{job.name}.job_info.txt": text(info), f"{job.name}.plugin_info.txt": text(plugin)}


def opencue_files(job: FarmJob) -> dict[str, str]:
    e = lambda s: html.escape(str(s), quote=True)  # noqa: E731
    cmd = command_line(job.task_command(*OPENCUE_FRAMES))
    lines = ['<?xml version="1.0"?>',
             '<!DOCTYPE spec PUBLIC "SPI Cue Specification Language" '
             '"http://localhost:8080/spcue/dtd/cjsl-1.12.dtd">',
             "<spec>", "  <facility>local</facility>", f"  <show>{e(job.show)}</show>",
             f"  <shot>{e(job.shot_name)}</shot>", f"  <user>{e(getpass.getuser())}</user>",
             f'  <job name="{e(job.name)}">', "    <paused>false</paused>",
             "    <maxretries>2</maxretries>", "    <autoeat>false</autoeat>", "    <env/>",
             "    <layers>", '      <layer name="denoise" type="Render">',
             f"        <cmd>{e(cmd)}</cmd>", f"        <range>{e(frames_text(job.frames))}</range>",
             f"        <chunk>{len(job.chunks[0])}</chunk>",
             "        <services><service>shell</service></services>",
             "      </layer>", "    </layers>", "  </job>"]
    if job.render_job:
        lines.append("  <depends>")
        for chunk in job.chunks:  # a chunked layer's task is named by its first frame
            for g in job.window(chunk):
                lines += ['    <depend type="FRAME_ON_FRAME" anyframe="false">',
                          f"      <depjob>{e(job.name)}</depjob><deplayer>denoise</deplayer>"
                          f"<depframe>{chunk[0]}</depframe>",
                          f"      <onjob>{e(job.render_job)}</onjob><onlayer>"
                          f"{e(job.render_layer or 'render')}</onlayer><onframe>{g}</onframe>",
                          "    </depend>"]
        lines.append("  </depends>")
    lines.append("</spec>")
    return {f"{job.name}.cue.xml": "\n".join(lines) + "\n"}


def tractor_files(job: FarmJob) -> dict[str, str]:
    after = f" -afterjids {tcl_word(job.render_job)}" if job.render_job else ""
    lines = ["##AlfredToDo 3.0", f"Job -title {tcl_word(job.name)}{after} -subtasks {{"]
    for chunk in job.chunks:
        first, last = str(chunk[0]), str(chunk[-1])
        cmd = " ".join(tcl_word(a) for a in job.task_command(first, last))
        lines += [f"    Task -title {tcl_word('denoise ' + frames_text(chunk))} -cmds {{",
                  f"        RemoteCmd {{{cmd}}} -service PixarRender",
                  "    }"]
    lines.append("}")
    return {f"{job.name}.alf": "\n".join(lines) + "\n"}


WRITERS = {"deadline": deadline_files, "opencue": opencue_files, "tractor": tractor_files}


def write_job(job: FarmJob, manager: str, folder) -> list[Path]:
    """Write the manager's files into ``folder`` (atomically each); their paths."""
    folder = Path(folder)
    paths = []
    for name, text in WRITERS[manager](job).items():
        try:
            paths.append(write_text_atomic(folder / name, text))
        except OutputError as exc:
            raise OutputError(str(exc).replace("the report", "the job file")) from None
    return paths


# ----------------------------------------------------------------------------- CLI
def add_farm_job_parser(sub) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "farm-job", formatter_class=argparse.RawDescriptionHelpFormatter,
        help="write a farm manager's job files (Deadline, OpenCue, Tractor) for a shot",
        description="Write the job description a farm manager reads: one task per chunk of "
                    "frames, each 'quieten denoise ... --frames S-E --skip-existing' with the "
                    "denoise options given here, depending on the render frames of its window "
                    "(r frames beyond each end; docs/farm.md).")
    add_denoise_args(p)
    g = p.add_argument_group("farm job")
    g.add_argument("--manager", required=True, choices=MANAGERS, help="the farm manager")
    g.add_argument("--chunk-size", type=int, default=DEFAULT_CHUNK, metavar="N",
                   help=f"frames per task (default {DEFAULT_CHUNK})")
    g.add_argument("--render-job", metavar="ID",
                   help="the render job the tasks wait for (Deadline job ID, OpenCue job name, "
                        "Tractor jid); without it no dependency is written")
    g.add_argument("--render-layer", metavar="NAME",
                   help="OpenCue: the render job's layer (default 'render')")
    g.add_argument("--job-name", metavar="NAME", help="job name (default: <shot>_denoise)")
    g.add_argument("--job-dir", default=".", metavar="DIR",
                   help="folder for the job files (default: the current folder)")
    g.add_argument("--executable", default="quieten", metavar="PATH",
                   help="the quieten command on the farm hosts (default 'quieten')")
    g.add_argument("--show", default="default", metavar="SHOW", help="OpenCue: the show")
    g.add_argument("--shot", dest="shot_name", metavar="SHOT",
                   help="OpenCue: the shot (default: the frame pattern's stem)")
    return p


def cmd_farm_job(ns) -> int:
    """``ns``: parsed by quieten.args.parse (``explicit``: the flags typed; ``argv``: the
    command line, whose denoise flags the tasks pass on)."""
    argv = getattr(ns, "argv", None) or []
    settings = denoise_settings(ns)  # as denoise: --config, else the recognised layout
    if settings.overwrite_input:
        raise BadInputError("--overwrite-input: a chunk reads handle frames another chunk may "
                            "already have replaced; a farm job cannot overwrite its input")
    job = make_job(settings, argv, ns.chunk_size, name=ns.job_name, executable=ns.executable,
                   render_job=ns.render_job, render_layer=ns.render_layer, show=ns.show,
                   shot_name=ns.shot_name)
    if not ns.render_job:
        log.warning("no --render-job: the job files carry no dependency on the renders")
    for path in write_job(job, ns.manager, ns.job_dir):
        print(path)
    log.info("%s job %r: %d frame(s) in %d task(s) of up to %d, each reading %d frame(s) "
             "beyond its ends", ns.manager, job.name, len(job.frames), len(job.chunks),
             len(job.chunks[0]), job.radius)
    return errors.EXIT_OK
