"""The Python API's file form: ``quieten.denoise(input, output, **knobs)`` runs what ``quieten
denoise`` runs, with the same settings, validation, messages and bytes (docs/api.md).

Keywords are turned into the command line they stand for and parsed by the denoise options
themselves (quieten.args), so a bad value gets the CLI's own message: what it cannot spell
(True for a ``--no-...`` flag, None, an empty list) is set as a typed flag would set it.
"""
from __future__ import annotations

import argparse
import dataclasses
import difflib
import os
from dataclasses import dataclass, field
from typing import Any

from quieten.args import UsageError, add_denoise_args, denoise_settings
from quieten.config import explicit_args
from quieten.device import Device
from quieten.errors import BadInputError, OutputError
from quieten.settings import Settings, knobs, stage4
from quieten.shot.run import RunResult, ShotDenoiser

LIST_KNOBS = ("passes", "guides", "light_aovs")  # repeatable flags


def _knob_table() -> dict[str, Any]:
    """Keyword -> its knob, for every knob ``quieten denoise`` has (not ``quieten farm``'s)."""
    return {f.name: (f, k) for f, k in knobs() if k.group != "farm"}


KNOBS = _knob_table()
# the parameters denoise() names itself; every other keyword is a knob
OWN = ("input", "output", "frames", "device", "config", "progress", "auto")


class _KeywordParser(argparse.ArgumentParser):
    """The denoise options, their errors raised (quieten.args.UsageError), nothing printed."""

    def error(self, message):
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _KeywordParser(prog="quieten denoise", add_help=False)
    add_denoise_args(p)
    return p


def unknown_keyword(name: str, allowed, caller: str) -> TypeError:
    """Python's own wording for an unknown keyword, with the close knob names."""
    close = difflib.get_close_matches(name, list(allowed), n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(map(repr, close))}?" if close else ""
    return TypeError(f"{caller}() got an unexpected keyword argument {name!r}{hint} (the knobs "
                     "are the fields of quieten.settings.Settings: docs/api.md)")


def _as_list(name: str, flag: str, value) -> list[str]:
    items = [value] if isinstance(value, (str, os.PathLike)) else list(value)
    for item in items:
        if not isinstance(item, (str, os.PathLike)):
            raise BadInputError(f"option {flag}: {item!r} is not a layer name")
    return [os.fspath(item) for item in items]


def _frames_text(frames) -> str:
    if isinstance(frames, (str, int)):
        return str(frames)
    return ",".join(str(int(f)) for f in frames)


def keyword_argv(values: dict[str, Any]) -> tuple[list[str], dict[str, Any]]:
    """(the denoise flags ``values`` stand for, the values set directly as typed flags)."""
    argv, direct = [], {}
    for name, value in values.items():
        f, k = KNOBS[name]
        flag = k.flag or name
        if isinstance(f.default, bool):
            if not isinstance(value, bool):
                raise BadInputError(f"option {flag}: {value!r} is not True or False")
            direct[name] = value
        elif value is None or k.flag is None:
            direct[name] = value
        elif name in LIST_KNOBS:
            items = _as_list(name, flag, value)
            if items:
                argv += [f"{flag}={item}" for item in items]
            else:
                direct[name] = []
        else:
            argv.append(f"{flag}={_frames_text(value) if name == 'frames' else value}")
    return argv, direct


def settings_from_keywords(input, output, *, frames=None, config=None, device=None,
                           auto: bool = True, knob_values: dict[str, Any] | None = None,
                           caller: str = "denoise") -> Settings:
    """The Settings ``quieten denoise`` runs with for these keywords: defaults < ``config``
    (else the recognised layout, unless ``auto=False`` as --no-auto) < the keywords given.
    ``TypeError`` for a keyword that is no knob; ``BadInputError`` with the CLI's message for
    a bad value."""
    knob_values = dict(knob_values or {})
    for name in knob_values:
        if name not in KNOBS or name in OWN:
            raise unknown_keyword(name, [*KNOBS, *OWN], caller)
    if not isinstance(auto, bool):
        raise BadInputError(f"option --no-auto: auto={auto!r} is not True or False")
    given = {k: v for k, v in (("frames", frames), ("device", device)) if v is not None}
    argv, direct = keyword_argv({**knob_values, **given})
    if output is not None:
        argv.append(f"--output={os.fspath(output)}")
    if input is not None:
        argv += ["--", os.fspath(input)]
    parser = _parser()
    ns = parser.parse_args(argv)
    ns.explicit = explicit_args(parser, argv) | set(direct)
    for name, value in direct.items():
        setattr(ns, name, value)
    ns.config = os.fspath(config) if config is not None else None
    ns.auto = auto
    return denoise_settings(ns)


@dataclass(frozen=True)
class PassFacts:
    """One denoised pass as the log's ``pass ...`` line states it."""
    name: str                      # '' is the default layer
    channels: tuple[str, ...]      # the pass's own, then its light AOVs'
    radius: int
    stage4: str | None             # 'nlm' | 'goddard' | None (off)
    light_aovs: tuple[str, ...]


@dataclass(frozen=True)
class DenoiseResult:
    """What :func:`denoise` did and the plan's facts its log lines state (``log_lines``)."""
    written: tuple[int, ...]
    skipped: tuple[int, ...]
    requested: tuple[int, ...]
    seconds: float                              # the whole run
    frame_seconds: dict[int, float]             # each written frame's denoising (device + host)
    settings: Settings
    device: str | None                          # None when every frame was skipped
    passes: tuple[PassFacts, ...] = ()
    identifier: str | None = None
    id_mode: str | None = None                  # 'distance' | 'exact' | 'auto' (per window)
    motion: str | None = None
    motion_convention: str | None = None
    backward: str | None = None                 # 'renderer' | 'derived' | None (no motion)
    guides: tuple[tuple[str, str], ...] = ()    # (layer, kind)
    window: int | None = None                   # frames in a window: 2r+1
    frame_size: tuple[int, int] | None = None   # (width, height)
    launches: dict[str, int] = field(default_factory=dict)
    io_seconds: dict[str, float] = field(default_factory=dict)  # reader/writer threads' sums
    log_lines: tuple[str, ...] = ()             # the plan's lines, as logged

    @property
    def complete(self) -> bool:
        return set(self.written) | set(self.skipped) >= set(self.requested)


def result_of(run: RunResult, settings: Settings, device: Device | None) -> DenoiseResult:
    base = dict(written=tuple(run.written), skipped=tuple(run.skipped),
                requested=tuple(run.requested), seconds=run.seconds,
                frame_seconds=dict(run.frame_seconds), settings=settings,
                io_seconds=dict(run.io_seconds),
                device=device.info.name if device is not None and run.plan else None,
                launches=dict(run.launches))
    plan = run.plan
    if plan is None:
        return DenoiseResult(**base)
    passes = tuple(PassFacts(p.name, tuple(p.channels), p.settings.radius, stage4(p.settings),
                             tuple(a.name for a in p.aovs)) for p in plan.passes)
    motion = plan.motion is not None
    return DenoiseResult(
        **base, passes=passes, identifier=plan.ident,
        id_mode=("auto" if plan.id_auto else plan.id_mode) if plan.ident else None,
        motion=plan.motion, motion_convention=settings.motion_convention if motion else None,
        backward=("renderer" if plan.backward_given else "derived") if motion else None,
        guides=tuple((g.layer, g.kind) for g in plan.guides), window=2 * plan.radius + 1,
        frame_size=(plan.width, plan.height), log_lines=tuple(plan.describe()))


def _silent(done: int, total: int) -> None:
    """A library run prints no progress unless asked."""


def denoise(input, output, *, frames=None, config=None, device=None, progress=None,
            auto: bool = True, **knob_values) -> DenoiseResult:
    """Denoise the frames of ``input`` into ``output`` as ``quieten denoise`` does (docs/api.md).

    ``frames``: a range such as '1001-1100' or a list of frames; ``config``: a shot's TOML file
    (as --config); ``device``: a spec as --device takes, or a quieten.device.Device (reused);
    ``progress``: a callable(done, total) or a quieten.progress.Progress; ``auto=False`` as
    --no-auto; every other keyword a knob of quieten.settings.Settings (``radius=1``).
    Raises ``quieten.errors.BadInputError`` (exit_code 2), ``DeviceError`` (3) or
    ``OutputError`` (4), with the CLI's message; ``TypeError`` for a keyword that is no knob."""
    opened = device if isinstance(device, Device) else None
    settings = settings_from_keywords(input, output, frames=frames, config=config,
                                      device=None if opened else device, auto=auto,
                                      knob_values=knob_values)
    runner = ShotDenoiser(settings, opened)
    run = runner.run(_silent if progress is None else progress)
    result = result_of(run, settings, runner.device)
    if not result.complete:  # the command's exit status 4
        missing = sorted(set(result.requested) - set(result.written) - set(result.skipped))
        exc = OutputError(f"{len(missing)} requested frame(s) not written: {missing[:10]}")
        exc.result = result
        raise exc
    return result


def replace_settings(settings: Settings, **changes) -> Settings:
    """``settings`` with ``changes``, validated (the in-memory form's layers)."""
    return dataclasses.replace(settings, **changes).validate()
