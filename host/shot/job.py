"""What one run is asked to do and the farm contract's file rules (docs/farm.md): the shot's
frames and step (``shot_frames``), the output checks, ``--skip-existing``, ``--overwrite-input``
and the temps a killed run left."""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass

from quieten import atomic, exr
from quieten.errors import BadInputError, OutputError, printable
from quieten.frames import FramePattern, coinciding, frames_text, parse_frames, sequence_step
from quieten.settings import Settings
from quieten.version import __version__

log = logging.getLogger(__name__)


def _check_output(settings: Settings, inp: FramePattern, out: FramePattern, existing: list[int],
                  writes: list[int]) -> bool:
    """Refuse (exit 2, naming the file) an output frame that is an input frame on disk, whatever
    the spelling: same resolved path or same file (device and inode; symlinks, hard links).
    With --overwrite-input a frame may replace its own input (True: the run overwrites its
    inputs, and ``_check_overwrite_input``'s rules apply), never another frame's."""
    hits = coinciding({g: inp.path(g) for g in existing}, {f: out.path(f) for f in writes})
    for f, g in hits:
        if not settings.overwrite_input or f != g:
            same = "is" if f == g else f"is input frame {g},"
            allow = ("pass --overwrite-input to allow it" if f == g else
                     "--overwrite-input allows a frame to replace only its own input")
            raise BadInputError(
                f"{printable(out.path(f))}: output frame {f} {same} the same file as "
                f"{printable(inp.path(g))} (output pattern {printable(out)}): refusing to "
                f"overwrite the input frames ({allow})")
    folder = out.directory if str(out.directory) else "."
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{printable(folder)}: cannot create the output folder "
                          f"({exc.strerror})") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{printable(folder)}: output folder is not writable")
    return bool(hits)


def check_output_is_not_input(settings: Settings, writes: list[int]) -> None:
    """``quieten farm``, before any chunk runs: no output frame of ``writes`` is an input frame
    on disk (the check each chunk's run makes, for the whole shot at once)."""
    inp, out = FramePattern(settings.input), FramePattern(settings.output)
    _check_output(settings, inp, out, inp.existing_frames(), writes)


@dataclass
class Job:
    """What one run is asked to do: the shot's frames and step, the frames requested, the ones
    to denoise and the ones whose complete output is kept."""
    inp: FramePattern
    out: FramePattern
    existing: list[int]
    shot: list[int]
    step: int
    requested: list[int]
    todo: list[int]
    skipped: list[int]
    overwrites_input: bool = False  # an output frame is its own input (--overwrite-input)


def _remove_stale_temps(out: FramePattern, frames: list[int]) -> None:
    """Delete temp files a killed run left beside the frames this run is about to write: only
    those whose writer is gone (``atomic.remove_stale_temp``: the lock its writer held can be
    taken; the age rule, STALE_TEMP_S, where there are no locks: docs/farm.md). A live
    writer's temp is never touched, whatever PID namespace or container it runs in."""
    folder = out.directory if str(out.directory) else None
    names = {out.path(f).name for f in frames}
    try:
        entries = os.listdir(folder or ".")
    except OSError:
        return
    for entry in entries:
        if not entry.startswith(atomic.TEMP_PREFIX):
            continue
        for n in names:
            if entry.startswith(f"{atomic.TEMP_PREFIX}{n}."):
                if atomic.remove_stale_temp(folder or ".", entry, n, STALE_TEMP_S):
                    log.info("removed %s, left by an interrupted run", printable(entry))
                break


# ----------------------------------------------------------------- the farm contract (docs/farm.md)
MISSING_HANDLES_ATTRIBUTE = "quieten.missing_handles"  # frames a --allow-missing-handles run lacked
STALE_TEMP_S = 3600.0  # a temp whose lock cannot tell (no locks, another host) is stale after this


def shot_frames(s: Settings, inp: FramePattern, existing: list[int]) -> tuple[list[int], int]:
    """(the shot's frames, its step): from ``--shot-range`` / ``[shot] range`` when given, else
    the frames on disk (said in the log: a handle frame not rendered yet is then invisible)."""
    if s.shot_range is not None:
        shot = parse_frames(s.shot_range)
        step = sequence_step(shot)
        log.info("shot range %s (step %d) from the settings", frames_text(shot), step)
        return shot, step
    if not existing:
        raise BadInputError(f"{inp}: no frames found")
    step = sequence_step(existing)
    for a, b in zip(existing, existing[1:]):
        if b - a > step:
            raise BadInputError(f"{inp.path(a + step)}: frame missing in the middle of the "
                                f"sequence ({existing[0]}-{existing[-1]}x{step})")
    log.info("shot range %d-%dx%d from the frames on disk (no --shot-range or [shot] range: "
             "a frame whose handles are not rendered yet is denoised without them)",
             existing[0], existing[-1], step)
    return existing, step


def _existing_output_problem(path, record: dict, inp: FramePattern) -> str | None:
    """None when ``--skip-existing`` may keep ``path``; else why it is redone ('absent' when
    there is no file): it must decode whole and carry this version's and these settings'
    record, and no handle frame it was denoised without may exist now."""
    if not path.is_file():
        return "absent"
    problem = exr.output_problem(path)
    if problem is not None:
        return f"incomplete or unreadable ({problem})"
    attr = exr.recorded_attribute(path)
    if attr is None:
        return "it carries no quieten record (not written by quieten)"
    if attr.get("version") != __version__:
        return f"written by quieten {attr.get('version')}, this is {__version__}"
    if attr.get("settings") != record:
        theirs = attr.get("settings") or {}
        diff = sorted(k for k in set(theirs) | set(record) if theirs.get(k) != record.get(k))
        return f"written with other settings ({', '.join(diff)})"
    lacked = exr.read_header(path).parts[0].header.get(MISSING_HANDLES_ATTRIBUTE)
    if lacked:
        lacked = lacked.decode() if isinstance(lacked, bytes) else str(lacked)
        now = [int(g) for g in lacked.split(",") if g.strip() and inp.path(int(g)).is_file()]
        if now:
            return f"denoised without handle frame(s) {frames_text(now)}, which exist now"
    return None


def _check_overwrite_input(inp: FramePattern, requested: list[int], reads: list[int]) -> None:
    """--overwrite-input is safe only when every frame read is read before this run replaces
    it: no handle frame outside the run (another run may have replaced it already) and no
    input that a quieten run has already replaced."""
    outside = sorted(set(reads) - set(requested))
    if outside:
        raise BadInputError(
            f"--overwrite-input: frame(s) {frames_text(outside)} are read as handles but not "
            "written by this run, and another run over them may already have replaced them "
            "with denoised frames; denoise the whole shot in one run, or write to another "
            "output pattern")
    for g in reads:
        path = inp.path(g)
        if exr.QUIETEN_ATTRIBUTE in exr.read_header(path).parts[0].header:
            raise BadInputError(
                f"{path}: --overwrite-input, but this input was written by quieten (header "
                f"attribute {exr.QUIETEN_ATTRIBUTE!r}): it is already denoised (an earlier "
                "overwrite run); restore the renders first")


def make_job(s: Settings) -> Job:
    """The frames: the shot's range and step, the requested ones (each on disk and in the
    shot), and which of them a --skip-existing run keeps (complete, same settings)."""
    inp, out = FramePattern(s.input), FramePattern(s.output)
    existing = inp.existing_frames()
    for g in existing:  # a FIFO named like a frame would block the header scan forever
        exr.check_regular_file(inp.path(g))
    have = set(existing)
    shot, step = shot_frames(s, inp, existing)
    requested = parse_frames(s.frames) if s.frames else list(shot)
    missing = [f for f in requested if f not in have]
    if missing:
        on_disk = f"{existing[0]}-{existing[-1]}" if existing else "none"
        raise BadInputError(f"{inp.path(missing[0])}: requested frame {missing[0]} does not "
                            f"exist (frames on disk: {on_disk})")
    outside = [f for f in requested if f not in set(shot)]
    if outside:
        raise BadInputError(f"{inp.path(outside[0])}: requested frame {outside[0]} is not a "
                            f"frame of the shot range {frames_text(shot)}")
    overwrites = _check_output(s, inp, out, existing, requested)
    record = json.loads(s.record())
    todo, skipped = [], []
    for f in requested:
        why = _existing_output_problem(out.path(f), record, inp) if s.skip_existing else "-"
        if why is None:
            skipped.append(f)
        else:
            if why not in ("-", "absent"):
                log.warning("frame %d: existing output %s is redone: %s", f,
                            printable(out.path(f)), printable(why))
            todo.append(f)
    if skipped:
        log.info("skipping %d frame(s) whose output exists: %s", len(skipped),
                 frames_text(skipped))
    _remove_stale_temps(out, todo)
    return Job(inp, out, existing, shot, step, requested, todo, skipped, overwrites)


def job_windows(job: Job, s: Settings, radius: int) -> tuple[dict, list[int], dict]:
    """Each frame to denoise -> the frames of its window on disk (the frames of the shot
    range within r steps, each of which must be on disk unless --allow-missing-handles),
    the order frames are first needed in, and each frame's missing handles."""
    have, in_shot, step = set(job.existing), set(job.shot), job.step
    span = {f: [f + k * step for k in range(-radius, radius + 1)
                if f + k * step in in_shot] for f in job.todo}
    absent = {f: [g for g in span[f] if g not in have] for f in job.todo}
    absent = {f: a for f, a in absent.items() if a}
    if absent:
        f0 = min(absent)
        g0 = absent[f0][0]
        if not s.allow_missing_handles:
            raise BadInputError(
                f"{job.inp.path(g0)}: handle frame {g0} of frame {f0} is missing (shot range "
                f"{frames_text(job.shot)}); render it first, or pass --allow-missing-handles "
                "to denoise without it (the output then differs from a run that has it)")
        gone = sorted({g for a in absent.values() for g in a})
        log.warning("--allow-missing-handles: handle frame(s) %s of the shot range are not "
                    "on disk; frame(s) %s are denoised without them (recorded in their "
                    "header as %s)", frames_text(gone), frames_text(sorted(absent)),
                    MISSING_HANDLES_ATTRIBUTE)
    needed = {f: [g for g in span[f] if g in have] for f in job.todo}
    load_order: list[int] = []
    for f in job.todo:
        load_order += [g for g in needed[f] if g not in load_order]
    if job.overwrites_input:
        _check_overwrite_input(job.inp, job.requested, load_order)
    return needed, load_order, absent
