"""Frame patterns and frame ranges.

Patterns
--------
A pattern is a path with exactly one frame token in its file name:

=========  =====================================================================
token      digits (zero padded to at least this many; longer numbers are kept)
=========  =====================================================================
``#``      4 -- a lone ``#`` follows fileseq's default / Shake / RV (``#`` = 4)
``##``...  one digit per ``#`` (Nuke): ``####`` = 4, ``##`` = 2, ``######`` = 6
``@``...   one digit per ``@`` (fileseq and Nuke agree): ``@`` = 1, ``@@@`` = 3
``%04d``   printf: 4; ``%d`` = 1 (no padding)
``$F4``    Houdini: 4; ``$F`` = 1 (no padding)
=========  =====================================================================

Why the ``#`` rule is mixed: fileseq's default style reads every ``#`` as 4 digits, so
``####`` would mean 16 digits, while the Nuke convention (and this project's interface) has
``####`` = 4. fileseq's ``PAD_STYLE_HASH1`` gives ``####`` = 4 but a lone ``#`` = 1, which
surprises RV/Shake users, who write ``#`` for 4. So: a lone ``#`` is 4, runs count digits.
The width of every token is computed by :func:`fileseq.getPaddingNum` with the right style.

Where fileseq is not used: locating the token. ``fileseq.FileSequence`` only recognises a token
right before the extension; ``shot_####_v2.exr`` parses as a file with no frame number at all.
Here the token is found by hand anywhere in the file name, and a name with no token or with
two tokens is refused. Folder names are taken literally (``/mnt/nas@2/`` is a folder, not a
frame token). Formatting negative frames follows printf:
``-1`` with 4 digits is ``-001`` (as ``fileseq.padFrameRange`` and ``%04d`` do).

Ranges
------
:func:`parse_frames` uses :class:`fileseq.FrameSet`: ``1001-1100``, ``1001-1100x2`` (every 2nd),
``1,5,9``, and mixes such as ``1-10,20,30-40x5``; also fileseq's ``y`` (the frames ``x`` skips)
and ``:`` (staggered) forms and negative frames (``-5--1``). The result is sorted and unique.
Subframes (``1.5``) and empty specs are refused.
"""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

import fileseq

from quieten.errors import BadInputError

# A frame token: printf (%d, %04d), Houdini ($F, $F4), or a run of # or @.
_TOKEN = re.compile(r"%0?(\d*)d|\$F(\d*)|#+|@+")

# FrameSet's own cap is 10 million frames; a shot is far shorter, and a typo such as
# 1-1000000 should fail fast rather than allocate a huge list.
MAX_FRAMES = 1_000_000


def parse_frames(spec: str | int) -> list[int]:
    """Frames of a range spec, sorted and unique; ``BadInputError`` on a bad spec."""
    text = str(spec).strip()
    if not text:
        raise BadInputError("frame range is empty (expected e.g. 1001-1100, 1001-1100x2, 1,5,9)")
    try:
        frame_set = fileseq.FrameSet(text)
    except (fileseq.ParseException, fileseq.MaxSizeException, ValueError, TypeError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise BadInputError(f"bad frame range {text!r}: {first}") from None
    if len(frame_set) > MAX_FRAMES:
        raise BadInputError(f"bad frame range {text!r}: {len(frame_set)} frames (at most {MAX_FRAMES})")
    frames = []
    for frame in frame_set:
        if int(frame) != frame:
            raise BadInputError(f"bad frame range {text!r}: subframe {frame} (frames are integers)")
        frames.append(int(frame))
    if not frames:
        raise BadInputError(f"frame range {text!r} has no frames")
    return sorted(set(frames))


def _token_width(token: str) -> int:
    if token == "#":
        return fileseq.getPaddingNum(token, pad_style=fileseq.PAD_STYLE_HASH4)
    return fileseq.getPaddingNum(token, pad_style=fileseq.PAD_STYLE_HASH1)


class FramePattern:
    """A frame-numbered path such as ``/renders/shot A/beauty.####.exr``.

    ``prefix`` + frame number (zero padded to ``padding`` digits) + ``suffix`` is the file name;
    ``directory`` is the folder (kept as given; spaces are fine).
    """

    def __init__(self, pattern: str | os.PathLike):
        text = os.fspath(pattern)
        path = Path(text)
        name = path.name
        tokens = list(_TOKEN.finditer(name))
        if not tokens:
            raise BadInputError(
                f"{text}: no frame number token in the file name "
                "(use #### or @@@@, %04d or $F4)")
        if len(tokens) > 1:
            found = ", ".join(t.group(0) for t in tokens)
            raise BadInputError(f"{text}: more than one frame token in the file name ({found})")
        token = tokens[0]
        self.pattern = text
        self.directory = path.parent
        self.prefix = name[:token.start()]
        self.suffix = name[token.end():]
        self.token = token.group(0)
        self.padding = _token_width(self.token)
        self._match = re.compile(
            "^" + re.escape(self.prefix) + r"(-?\d+)" + re.escape(self.suffix) + "$")

    def __repr__(self) -> str:
        return f"FramePattern({self.pattern!r})"

    def __str__(self) -> str:
        return self.pattern

    def frame_text(self, frame: int) -> str:
        """The frame number as it appears in file names (printf ``%0Nd``)."""
        return f"{int(frame):0{self.padding}d}"

    def path(self, frame: int) -> Path:
        return self.directory / f"{self.prefix}{self.frame_text(frame)}{self.suffix}"

    def existing_frames(self) -> list[int]:
        """Frames whose file exists, sorted; a name with other padding (``01001`` for ``####``)
        does not count, since :meth:`path` would never name it."""
        folder = self.directory if str(self.directory) else Path(".")
        try:
            names = os.listdir(folder)
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise BadInputError(f"{folder}: cannot list folder ({exc.strerror})") from None
        frames = []
        for name in names:
            match = self._match.match(name)
            if match and self.frame_text(int(match.group(1))) == match.group(1):
                frames.append(int(match.group(1)))
        return sorted(frames)


def _file_keys(path: Path, folders: dict) -> set:
    """Every way ``path`` can name a file another path names too: its resolved path (through
    symlinked folders and a symlinked file), the resolved directory entry a rename replaces,
    and (device, inode) when it exists (a hard link). ``folders`` caches resolved folders."""
    if path.parent not in folders:
        folders[path.parent] = os.path.realpath(path.parent)
    keys = {("path", os.path.realpath(path)),
            ("path", os.path.join(folders[path.parent], path.name))}
    try:
        st = os.stat(path)
    except OSError:  # absent (or unreadable): no identity to share
        return keys
    return keys | {("inode", st.st_dev, st.st_ino)}


def coinciding(reads: dict[int, Path], writes: dict[int, Path]) -> list[tuple[int, int]]:
    """(written frame, read frame) for each path of ``writes`` that names the same file as a
    path of ``reads`` (frame -> path): compared by resolved path and by file identity, never
    by spelling (``%d``, ``####`` and ``@`` name one file for frames 1000 and up)."""
    owner, folders = {}, {}
    for g, path in sorted(reads.items()):
        for key in _file_keys(Path(path), folders):
            owner.setdefault(key, g)
    hits = []
    for f, path in sorted(writes.items()):
        found = [owner[k] for k in _file_keys(Path(path), folders) if k in owner]
        if found:
            hits.append((f, f if f in found else min(found)))
    return hits


def frames_text(frames: list[int]) -> str:
    """A frame-range spec parse_frames reads back to exactly ``frames`` (1-10, 1-9x2, 1,5,9)."""
    return str(fileseq.FrameSet(frames))


def sequence_step(frames: list[int]) -> int:
    """The step of a sorted frame list: the gcd of its gaps (1 for fewer than two frames)."""
    if len(frames) < 2:
        return 1
    return math.gcd(*[b - a for a, b in zip(frames, frames[1:])]) or 1
