"""Reading and writing EXR files with the official ``OpenEXR`` bindings (3.3+).

What is supported: scanline and tiled (one level), single- and multi-part, HALF / FLOAT / UINT
channels, data window different from the display window, every compression the library
offers. Deep files, mipmapped / ripmapped tiled files and subsampled channels are refused when
read (``BadInputError``): the bindings (3.5) cannot write them back.

Reading cost: the bindings (3.5) read a whole file at once (every part, every channel; decoding
is multithreaded), there is no per-part or per-channel read. :func:`read_header` reads only
the headers (well under a millisecond) and is what size checks and ``config --init`` should use.

Pass addressing (see :mod:`quieten.channels` for the channel order of a layer):

* a layer name (``''``/``'rgb'``/None for the default layer, ``diffuse``,
  ``ViewLayer.Diffuse Direct``) is looked up in every part; a layer found in exactly one part
  is that pass. The default layer found in several parts means the first such part whose
  default layer is R,G,B(A) (an aux part of Z, id before the beauty's part is skipped; when no
  default layer is colour but a named layer is, the error lists the colour passes); any other
  layer found in several parts is ambiguous and must be addressed by part name;
* a part name (``ViewLayer.Combined`` also happens to be Blender's layer name; Nuke-style parts
  ``diffuse`` holding ``R,G,B``) selects that part's default layer, or its only layer;
* a full channel name (``forward.valid``) is a one-channel pass.

Writing (:func:`write_exr_atomic`) writes the loaded file back through the same bindings
objects, so every channel that :meth:`ExrImage.set_pass` did not touch is handed to the encoder
with the very bits it was decoded to (half NaN payloads included: numpy float16 arrays are
never converted), with its pixel type and pLinear flag, and each part keeps its
header dict as read (compression, windows, tiling, line order, every custom attribute, typed
as on disk: double stays double, rational, timecode, keycode and opaque attributes pass
through). It adds a ``quieten`` string attribute to every part. A multi-part file read unchanged
from disk has the parts no stage changed copied (:mod:`quieten.chunk_copy`: their attributes and
compressed chunks byte for byte) and only the others encoded; anything that writer does not
handle is encoded whole, as it says in a debug line.

Lossy compressions: what is encoded is the re-encoding of the decoded pixels, so an untouched
channel of an encoded part is bit-exact in the output when re-encoding is idempotent. Measured with OpenEXR 3.5 (and tested): lossless codecs (NONE, RLE,
ZIPS, ZIP, PIZ, ZSTD, HTJ2K256, HTJ2K32, LJ2K) are bit-exact; PXR24 (lossy for FLOAT) and
B44/B44A (lossy for HALF) are idempotent, so untouched channels are bit-exact too; DWAA/DWAB are
not: their lossy channels (R, G, B, Y, BY, RY of HALF/FLOAT type) drift a little on every
re-encode. The output compression is a policy (:data:`COMPRESSIONS`, ``--compression``):
``lossless-when-needed`` (quieten's default) writes DWAA/DWAB parts with ZIP so that every
untouched channel and every part not denoised keeps its bits, ``keep`` keeps every part's codec
(the encoded DWA parts drift; copied ones do not), a codec name writes every part with that codec. :func:`write_exr_atomic`'s
own default is ``keep`` (a plain round trip).

Single-part files: the writer always stores a ``type`` attribute; a single-part file read
without one is written without one (the attribute is removed from the written header and the
offset table shifted, :func:`_strip_type_attribute`).
"""
from __future__ import annotations

import copy
import contextlib
import io
import ctypes
import json
import logging
import os
import stat
import sys
import tempfile
import threading
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import OpenEXR

from quieten import atomic, chunk_copy
from quieten import channels as chan
from quieten.errors import BadInputError, OutputError, printable
from quieten.version import __version__

log = logging.getLogger(__name__)

QUIETEN_ATTRIBUTE = "quieten"

# Codecs whose re-encoding of decoded pixels is not idempotent (see the module docstring).
DRIFTING_COMPRESSIONS = frozenset({OpenEXR.DWAA_COMPRESSION, OpenEXR.DWAB_COMPRESSION})
LOSSLESS_REPLACEMENT = OpenEXR.ZIP_COMPRESSION

# Output compression policies (``--compression``): name -> None (a rule) or the codec of every part.
KEEP, WHEN_NEEDED = "keep", "lossless-when-needed"
COMPRESSIONS = {
    WHEN_NEEDED: None, KEEP: None,
    "none": OpenEXR.NO_COMPRESSION, "rle": OpenEXR.RLE_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION, "zip": OpenEXR.ZIP_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION, "zstd": OpenEXR.ZSTD_COMPRESSION,
    "pxr24": OpenEXR.PXR24_COMPRESSION, "b44": OpenEXR.B44_COMPRESSION,
    "b44a": OpenEXR.B44A_COMPRESSION, "dwaa": OpenEXR.DWAA_COMPRESSION,
    "dwab": OpenEXR.DWAB_COMPRESSION,
}


ENV_EXR_THREADS = "QUIETEN_EXR_THREADS"  # OpenEXR's thread count for use_cpus(None); 0: none


def _env_threads() -> int:
    text = os.environ[ENV_EXR_THREADS].strip()
    if not text.isdigit():
        raise BadInputError(f"{ENV_EXR_THREADS}={text!r}: a thread count (0 or more) is needed")
    return int(text)


def use_cpus(n: int | None = None) -> int:
    """Let OpenEXR decode and encode a file's chunks on ``n`` threads (None: $QUIETEN_EXR_THREADS
    when set, else as many as the CPUs this process may run on, ``os.sched_getaffinity``, which a
    farm's CPU set limits); returns
    the count set. The bindings start with 0, every chunk in the calling thread: a 33 MB
    10-channel ZIP frame at 1080p took 0.2 s to read and 0.6 s to write on this project's
    2-core machine, 0.11 s and 0.33 s on 2 threads (5dd71a4:docs/benchmarks.md, "Stage
    speed against peak"). The bytes written do not depend on it (tests/test_exr_threads.py)."""
    if n is None and os.environ.get(ENV_EXR_THREADS, "").strip():
        n = _env_threads()
    if n is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    n = max(0, int(n or 0))
    OpenEXR.set_global_thread_count(n)
    return n


def output_compression(codec, policy: str = KEEP):
    """The codec a part read with ``codec`` is written with under ``policy``."""
    if policy not in COMPRESSIONS:
        raise BadInputError(f"option --compression: {policy!r} is not one of "
                            f"{', '.join(COMPRESSIONS)}")
    if policy == KEEP:
        return codec
    if policy == WHEN_NEEDED:
        return LOSSLESS_REPLACEMENT if codec in DRIFTING_COMPRESSIONS else codec
    return COMPRESSIONS[policy]


def codec_name(codec) -> str:
    return getattr(codec, "name", str(codec)).replace("_COMPRESSION", "")


_DTYPES = {
    OpenEXR.HALF: np.dtype(np.float16),
    OpenEXR.FLOAT: np.dtype(np.float32),
    OpenEXR.UINT: np.dtype(np.uint32),
}


def _is_colour(channel_types, layer: str) -> bool:
    try:
        names = chan.layer_channels(channel_types, layer)
    except BadInputError:
        return False
    return [chan.split_channel(n)[1].upper() for n in names[:3]] == ["R", "G", "B"]


def _window(box) -> tuple[tuple[int, int], tuple[int, int]]:
    (x0, y0), (x1, y1) = box
    return (int(x0), int(y0)), (int(x1), int(y1))


class ExrPart:
    """One part: its header dict (as the bindings read it) and its channels."""

    def __init__(self, part, index: int, types: dict | None = None):
        self._part = part
        self.index = index
        self._kept: dict | None = None  # the pixels as they were (ExrImage.as_read)
        self.header: dict = part.header  # the bindings' own dict: edits go into the write
        self.name: str | None = self.header.get("name")
        # name -> pixel type (OpenEXR.HALF/FLOAT/UINT), in header order. Header-only reads
        # carry no pixels, from which the bindings derive the type, so the caller passes them.
        if types is None:
            types = {name: c.type() for name, c in part.channels.items()}
        self.channel_types = {c.name: types.get(c.name) for c in self.header["channels"]}

    @property
    def data_window(self) -> tuple[tuple[int, int], tuple[int, int]]:
        return _window(self.header["dataWindow"])

    @property
    def display_window(self) -> tuple[tuple[int, int], tuple[int, int]]:
        return _window(self.header["displayWindow"])

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the data window."""
        (x0, y0), (x1, y1) = self.data_window
        return (y1 - y0 + 1, x1 - x0 + 1)

    @property
    def compression(self):
        return self.header["compression"]

    @property
    def channels(self) -> dict:
        """name -> ``OpenEXR.Channel`` (``.pixels`` is the numpy array, dtype = pixel type)."""
        return self._part.channels

    def pixels(self, name: str) -> np.ndarray:
        if self._kept is not None:
            return self._kept[name]
        return self._part.channels[name].pixels

    def label(self) -> str:
        return self.name if self.name is not None else f"part {self.index}"


class ExrImage:
    """A loaded EXR file (or only its headers, from :func:`read_header`)."""

    def __init__(self, path: Path, exr_file, pixels: bool, types: list[dict] | None = None):
        self.path = Path(path)
        self._file = exr_file
        self.parts = [ExrPart(p, i, types[i] if types else None)
                      for i, p in enumerate(exr_file.parts)]
        self.has_pixels = pixels
        self.modified: set[tuple[int, str]] = set()  # (part index, channel) set by set_pass
        # a single-part file read without a `type` attribute is written without one
        self.had_type = True
        # the multi-part file decoded, as it was then: the writer copies untouched parts from it
        self.source: chunk_copy.Source | None = None

    def as_read(self) -> "ExrImage":
        """A read-only view of the pixels as they are now: what set_channels/add_channel later
        store into this image (new arrays) does not change it (bands read a frame's inputs
        after its denoised pass is stored into it)."""
        view = copy.copy(self)
        view.parts = []
        for p in self.parts:
            kept = copy.copy(p)
            kept._kept = {name: c.pixels for name, c in p._part.channels.items()}
            view.parts.append(kept)
        return view

    # ---- naming -------------------------------------------------------------------------
    @property
    def multipart(self) -> bool:
        return len(self.parts) > 1

    def part(self, name_or_index: str | int) -> ExrPart:
        if isinstance(name_or_index, int):
            return self.parts[name_or_index]
        for p in self.parts:
            if p.name == name_or_index:
                return p
        names = ", ".join(repr(p.name) for p in self.parts)
        raise BadInputError(f"{self.path}: no part {name_or_index!r}; parts: {names}")

    def layers(self) -> dict[str, list[str]]:
        """pass name -> channels (documented order first), over all parts. A layer that several
        parts hold (Nuke-style parts each with R,G,B) is listed under each part's name."""
        per_part = [chan.list_layers(p.channel_types) for p in self.parts]
        counts: dict[str, int] = {}
        for layers in per_part:
            for layer in layers:
                counts[layer] = counts.get(layer, 0) + 1
        result: dict[str, list[str]] = {}
        for part, layers in zip(self.parts, per_part):
            for layer, names in layers.items():
                key = layer
                if counts[layer] > 1 and part.name is not None and (layer == "" or len(layers) == 1):
                    key = part.name
                result.setdefault(key, names)
        return result

    def describe_passes(self) -> str:
        """One-line list of the passes, for error messages."""
        items = []
        for layer, names in self.layers().items():
            comps = ",".join(chan.split_channel(n)[1] for n in names)
            items.append(f"{layer!r} ({printable(comps)})")
        return ", ".join(items) if items else "none"

    def locate(self, layer: str | None) -> tuple[ExrPart, list[str]]:
        """The part and ordered channel names of a pass; ``BadInputError`` listing the passes
        that exist when it is absent."""
        hits = []
        for p in self.parts:
            if chan.resolve_layer(p.channel_types, layer) is not None or (
                    layer is not None and layer in p.channel_types):
                hits.append(p)
        if len(hits) > 1 and layer not in chan.DEFAULT_ALIASES:
            names = ", ".join(repr(p.label()) for p in hits)
            raise BadInputError(
                f"{self.path}: pass {layer!r} is in several parts ({names}); address it by part name")
        if hits and layer in chan.DEFAULT_ALIASES:
            colour = [p for p in hits if _is_colour(p.channel_types, "")]
            if colour:  # an aux part (Z, id) before the beauty's part is not the default pass
                return colour[0], self._channels_of(colour[0], layer)
            others = self.colour_passes()
            if others:
                default = ", ".join(printable(n) for n in chan.list_layers(
                    hits[0].channel_types).get("", []))
                raise BadInputError(
                    f"{self.path}: the default layer ({hits[0].label()}: {default}) holds no "
                    f"R,G,B; colour passes: {', '.join(map(repr, others))}: name one with --pass")
        if hits:
            return hits[0], self._channels_of(hits[0], layer)
        named = [p for p in self.parts if p.name is not None and p.name == layer]
        if named:
            p = named[0]
            layers = chan.list_layers(p.channel_types)
            inner = "" if "" in layers else (next(iter(layers)) if len(layers) == 1 else None)
            if inner is not None:
                return p, self._channels_of(p, inner)
            raise BadInputError(
                f"{self.path}: part {layer!r} holds several layers ({', '.join(map(repr, layers))}); "
                "address one of them")
        shown = "'' (default layer)" if layer in chan.DEFAULT_ALIASES else repr(layer)
        raise BadInputError(f"{self.path}: no pass {shown}; passes: {self.describe_passes()}")

    def colour_passes(self) -> list[str]:
        """The pass names whose channels start with R,G,B, in file order."""
        out = []
        for name in self.layers():
            if name == "":
                if any(_is_colour(p.channel_types, "") for p in self.parts):
                    out.append(name)
                continue
            try:
                names = self.locate(name)[1]
            except BadInputError:
                continue
            if [chan.split_channel(n)[1].upper() for n in names[:3]] == ["R", "G", "B"]:
                out.append(name)
        return out

    def _channels_of(self, part: ExrPart, layer: str | None) -> list[str]:
        try:
            return chan.layer_channels(part.channel_types, layer)
        except BadInputError as exc:
            raise BadInputError(f"{self.path}: {exc}") from None

    # ---- pixels -------------------------------------------------------------------------
    def _need_pixels(self):
        if not self.has_pixels:
            raise RuntimeError(f"{self.path}: only the header was read (use read_exr)")

    def data_window_shape(self, layer: str | None = None) -> tuple[int, int]:
        """(height, width) of the data window of the part holding ``layer``."""
        return self.locate(layer)[0].shape

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of part 0's data window (the main image; parts of a multi-part file
        may differ: use :meth:`data_window_shape` for a given pass)."""
        return self.parts[0].shape

    def pass_channels(self, layer: str | None) -> list[str]:
        """The ordered channel names of a pass (see :meth:`locate` for its part)."""
        return self.locate(layer)[1]

    def _part_holding(self, names: list[str], part: str | int | None) -> ExrPart:
        if part is not None:
            chosen = self.part(part)
            missing = [n for n in names if n not in chosen.channel_types]
            if missing:
                raise BadInputError(f"{self.path}: {chosen.label()} has no channel {missing[0]!r}")
            return chosen
        for candidate in self.parts:  # file order: the first part holding them all
            if all(n in candidate.channel_types for n in names):
                return candidate
        missing = next(n for n in names if not any(n in p.channel_types for p in self.parts))
        raise BadInputError(f"{self.path}: no channel {missing!r}; passes: {self.describe_passes()}")

    def get_pass(self, layer: str | None = None,
                 rows: tuple[int, int] | None = None) -> np.ndarray:
        """The pass as a new ``(C, H, W)`` float32 array (H, W: its part's data window, or its
        rows ``rows[0]:rows[1]`` of it).

        HALF converts exactly; UINT is exact up to 2**24 (read ids above that with
        ``part.pixels(name)``)."""
        part, names = self.locate(layer)
        return self.get_channels(names, part.index, rows)

    def get_channels(self, names: list[str], part: str | int | None = None,
                     rows: tuple[int, int] | None = None) -> np.ndarray:
        """Channels as a new ``(C, H, W)`` float32 array. ``part`` (name or index) defaults to
        the first part holding all of them: pass it for files whose parts repeat channel names
        (Nuke-style parts each with R,G,B); :meth:`locate` gives the part of a pass. ``rows``:
        only data-window rows ``rows[0]:rows[1]`` (a band, without converting the whole part)."""
        self._need_pixels()
        chosen = self._part_holding(list(names), part)
        y0, y1 = (0, chosen.shape[0]) if rows is None else rows
        out = np.empty((len(names), y1 - y0, chosen.shape[1]), dtype=np.float32)
        for i, name in enumerate(names):
            out[i] = chosen.pixels(name)[y0:y1]
        return out

    def set_pass(self, layer: str | None, values: np.ndarray) -> None:
        """Store ``values`` ``(C, H, W)`` into the pass's channels; see :meth:`set_channels`."""
        part, names = self.locate(layer)
        self.set_channels(names, values, part.index)

    def set_channels(self, names: list[str], values: np.ndarray,
                     part: str | int | None = None) -> None:
        """Store ``values`` ``(C, H, W)`` into channels, each keeping its pixel type: HALF
        rounds as numpy's float32->float16 (to nearest even, overflow to inf), FLOAT is stored
        as is, UINT is rounded and clipped to 0..2**32-1 with NaN as 0. ``part`` as for
        :meth:`get_channels`."""
        self._need_pixels()
        names = list(names)
        chosen = self._part_holding(names, part)
        values = np.asarray(values)
        if values.ndim == 2 and len(names) == 1:
            values = values[None]
        if values.shape != (len(names),) + chosen.shape:
            raise ValueError(f"{self.path}: channels {names} need shape "
                             f"{(len(names),) + chosen.shape}, got {values.shape}")
        for name, plane in zip(names, values):
            channel = chosen.channels[name]
            dtype = channel.pixels.dtype
            if dtype == np.uint32:
                plane = np.clip(np.nan_to_num(np.rint(plane.astype(np.float64)), nan=0.0),
                                0, 2**32 - 1)
            channel.pixels = np.ascontiguousarray(plane.astype(dtype))
            self.modified.add((chosen.index, name))

    def add_channel(self, name: str, plane: np.ndarray, part: int = 0,
                    dtype=np.float16) -> None:
        """Add (or replace) channel ``name`` in ``part`` (an output AOV such as
        ``quieten.confidence``); ``plane`` is ``(H, W)`` of that part's data window."""
        self._need_pixels()
        target = self.parts[part]
        plane = np.asarray(plane)
        if plane.shape != target.shape:
            raise ValueError(f"{self.path}: channel {name} needs shape {target.shape}, "
                             f"got {plane.shape}")
        target.channels[name] = OpenEXR.Channel(name, np.ascontiguousarray(plane.astype(dtype)))
        self.modified.add((target.index, name))


# ---- reading --------------------------------------------------------------------------------

def check_regular_file(path: str | os.PathLike) -> None:
    """``BadInputError`` naming ``path`` unless it is a regular file (through symlinks), decided
    by ``os.stat`` without opening it: opening a FIFO blocks until a writer comes, forever."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise BadInputError(f"{printable(path)}: no such file") from None
    except OSError as exc:
        raise OutputError(f"{printable(path)}: cannot read ({exc.strerror})") from None
    if stat.S_ISDIR(mode):
        raise BadInputError(f"{printable(path)}: is a folder, not an EXR file")
    if not stat.S_ISREG(mode):
        kind = _FILE_KINDS.get(stat.S_IFMT(mode), "special file")
        raise BadInputError(f"{printable(path)}: is a {kind}, not a regular file (not opened: "
                            "only EXR files are read)")


_FILE_KINDS = {stat.S_IFIFO: "FIFO (named pipe)", stat.S_IFSOCK: "socket",
               stat.S_IFCHR: "character device", stat.S_IFBLK: "block device"}


def _check_readable(path: Path) -> None:
    check_regular_file(path)
    try:
        with open(path, "rb") as fh:
            magic = fh.read(4)
    except OSError as exc:
        raise OutputError(f"{path}: cannot read ({exc.strerror})") from None
    if magic != b"\x76\x2f\x31\x01":
        raise BadInputError(f"{path}: not an OpenEXR file")


# For a damaged file the C library prints its own lines to stderr ("x.exr: (EXR_ERR_...) ...")
# and the bindings print "Warning: Exception raised reading ..." through Python's sys.stdout.
# Users must see one line: ours.
_LIBRARY_NOISE = (b"(EXR_ERR_", b"Warning: Exception raised reading")
_capture_lock = threading.Lock()


@contextlib.contextmanager
def _library_output_filtered():
    """Capture fds 1 and 2 and sys.stdout/sys.stderr around a read, then replay every line
    the library did not print.

    The lock keeps concurrent reads from swapping the fds under each other; the bindings decode
    with their own threads, so serialising the Python-level calls costs little."""
    with _capture_lock:
        streams = [(1, sys.stdout), (2, sys.stderr)]
        for _, stream in streams:
            _flush(stream)
        saved = [(fd, os.dup(fd), tempfile.TemporaryFile()) for fd, _ in streams]
        python_out, python_err = io.StringIO(), io.StringIO()
        try:
            for fd, _, capture in saved:
                os.dup2(capture.fileno(), fd)
            sys.stdout, sys.stderr = python_out, python_err
            yield
        finally:
            sys.stdout, sys.stderr = streams[0][1], streams[1][1]
            for (_, stream), buffer in zip(streams, (python_out, python_err)):
                kept_text = "".join(line for line in buffer.getvalue().splitlines(keepends=True)
                                    if not any(n.decode() in line for n in _LIBRARY_NOISE))
                if kept_text and stream is not None:
                    stream.write(kept_text)  # another thread's print during a read, delayed
            for _, stream in streams:
                _flush(stream)  # Python-level writes of other threads go out with the replay
            _flush_c_stdio()
            for fd, original, capture in saved:
                os.dup2(original, fd)
                os.close(original)
                capture.seek(0)
                kept = [line for line in capture.read().splitlines(keepends=True)
                        if not any(noise in line for noise in _LIBRARY_NOISE)]
                capture.close()
                if kept:
                    os.write(fd, b"".join(kept))


try:
    _LIBC = ctypes.CDLL(None)
except OSError:  # not on a platform with a C library handle: nothing to flush
    _LIBC = None


def _flush_c_stdio() -> None:
    # std::cout writes land in C stdio's buffer (synced with stdio); when stdout is a file or
    # a pipe that buffer would empty after the fds are restored, so flush it into the capture.
    try:
        _LIBC.fflush(None)
    except (OSError, AttributeError):  # _LIBC is None, or no fflush
        pass


def _flush(stream) -> None:
    try:
        stream.flush()
    except (AttributeError, ValueError, OSError):
        pass


def _open(path: Path, header_only: bool):
    try:
        with _library_output_filtered():
            return OpenEXR.File(str(path), separate_channels=True, header_only=header_only)
    except UnicodeDecodeError as exc:  # a name or string attribute that is not UTF-8
        _check_names_utf8(path, 64)  # names the attribute or channel when it can
        bad = exc.object[exc.start:exc.start + 1].hex() if isinstance(exc.object, bytes) else "?"
        raise BadInputError(f"{path}: corrupt EXR header (a channel name or string attribute is "
                            f"not UTF-8 text: byte 0x{bad})") from None
    except Exception as exc:  # the bindings raise RuntimeError/ValueError with a bare message
        raise BadInputError(f"{path}: corrupt or truncated EXR ({_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return printable(text.splitlines()[0]) if text else type(exc).__name__


def _check_layout(path: Path, exr_file) -> None:
    if not exr_file.parts:
        raise BadInputError(f"{path}: corrupt or truncated EXR (no readable part)")
    for i, part in enumerate(exr_file.parts):
        header = part.header
        storage = header.get("type")
        if storage in (OpenEXR.deepscanline, OpenEXR.deeptile):
            raise BadInputError(f"{path}: part {i} is a deep image; deep EXRs are not supported")
        sub = [f"{printable(c.name)} ({c.xSampling}x{c.ySampling})" for c in header["channels"]
               if (c.xSampling, c.ySampling) != (1, 1)]
        if sub:
            raise BadInputError(
                f"{path}: subsampled channels are not supported ({', '.join(sub)}); the OpenEXR "
                "bindings cannot write them beside full-resolution channels")
        tiles = header.get("tiles")
        if tiles is not None and tiles.mode != OpenEXR.ONE_LEVEL:
            raise BadInputError(
                f"{path}: part {i} is a {tiles.mode.name} tiled image; only one-level tiled "
                "EXRs are supported (the OpenEXR bindings cannot write mip/rip levels)")


class _HeaderStream:
    """A file's header read forwards in 64 KiB blocks: NUL-terminated strings found with one
    search instead of a Python call per byte (every frame's header is walked: shot_canvas)."""
    BLOCK = 1 << 16

    def __init__(self, fh, start: int):
        fh.seek(start)
        self.fh, self.start, self.buf, self.pos = fh, start, bytearray(), 0

    def _more(self) -> bool:
        block = self.fh.read(self.BLOCK)
        self.buf += block
        return bool(block)

    def cstring(self) -> bytes:
        """The string up to the next NUL, which is passed (EOFError at the end of the file)."""
        while (end := self.buf.find(b"\0", self.pos)) < 0:
            if not self._more():
                raise EOFError
        out, self.pos = bytes(self.buf[self.pos:end]), end + 1
        return out

    def read(self, n: int) -> bytes:
        """Up to ``n`` bytes (fewer at the end of the file), as a file's read gives them."""
        if n < 0:  # a negative size field: the header is damaged
            raise ValueError("negative attribute size")
        while len(self.buf) < self.pos + n and self._more():
            pass
        out = bytes(self.buf[self.pos:self.pos + n])
        self.pos += len(out)
        return out

    def skip(self, n: int) -> None:
        """Past ``n`` bytes, without reading them when they lie beyond the block in hand."""
        if n < 0:
            raise ValueError("negative attribute size")
        if self.pos + n <= len(self.buf):
            self.pos += n
            return
        self.start += self.pos + n
        self.fh.seek(self.start)
        self.buf, self.pos = bytearray(), 0

    def tell(self) -> int:
        return self.start + self.pos


def _raw_channel_types(path: Path, n_parts: int) -> list[dict]:
    """Pixel type of every channel of every part, parsed from the ``chlist`` attributes.

    The bindings give no pixel types without pixels; the header layout is fixed by the EXR
    spec: attributes ``name\\0 type\\0 int32 size, value`` up to an empty name, one header
    per part, and a chlist value is ``name\\0 int32 type, 4 bytes, int32 xs, int32 ys`` up to ``\\0``.
    """
    by_code = {0: OpenEXR.UINT, 1: OpenEXR.HALF, 2: OpenEXR.FLOAT}

    result = []
    try:
        with open(path, "rb") as raw:
            fh = _HeaderStream(raw, 8)
            for _ in range(n_parts):
                types = {}
                while fh.cstring():  # an attribute name; only the channel lists matter
                    kind = fh.cstring()
                    size = int.from_bytes(fh.read(4), "little", signed=True)
                    if kind != b"chlist":
                        fh.skip(size)
                        continue
                    value = fh.read(size)
                    pos = 0
                    while pos < len(value) and value[pos] != 0:
                        end = value.index(b"\0", pos)
                        code = int.from_bytes(value[end + 1:end + 5], "little")
                        types[value[pos:end].decode("utf-8", "replace")] = by_code.get(code)
                        pos = end + 17
                result.append(types)
    except (EOFError, ValueError, OSError):
        raise BadInputError(f"{path}: corrupt EXR header") from None
    return result


def _single_part_layout(path: Path) -> tuple[list[str], int] | None:
    """(attribute names, end offset of the header) of a single-part file, or None for a
    multi-part file or one whose header cannot be walked (``_raw_channel_types`` layout)."""
    names = []
    try:
        with open(path, "rb") as raw:
            fh = _HeaderStream(raw, 4)
            flags = int.from_bytes(fh.read(4), "little")
            if flags & 0x1000 or flags & 0x800:  # multi-part or deep ("non-image")
                return None
            while name := fh.cstring():
                fh.cstring()
                size = int.from_bytes(fh.read(4), "little", signed=True)
                if size < 0:
                    return None
                fh.skip(size)
                names.append(name.decode("utf-8", "replace"))
            return names, fh.tell()
    except (OSError, EOFError):
        return None


def _strip_type_attribute(filename: str) -> None:
    """Remove the ``type`` attribute from a single-part file just written: its bytes are cut
    from the header and every chunk offset (absolute file positions) moves back by as many.
    The offset table starts where the header ends and the first chunk starts where it ends, so
    its length is read from the offsets themselves (the smallest one is the table's end)."""
    with open(filename, "rb") as fh:
        data = bytearray(fh.read())
    layout = _single_part_layout(Path(filename))
    if layout is None or "type" not in layout[0]:
        return
    pos = 8
    while True:  # find the attribute's byte range
        start = pos
        end_name = data.index(b"\0", pos)
        name = bytes(data[pos:end_name])
        end_type = data.index(b"\0", end_name + 1)
        size = int.from_bytes(data[end_type + 1:end_type + 5], "little", signed=True)
        pos = end_type + 5 + size
        if name == b"type":
            cut = (start, pos)
            break
    header_end = layout[1]
    offsets, table_end, q = [], None, header_end
    while table_end is None or q < table_end:
        value = int.from_bytes(data[q:q + 8], "little")
        offsets.append(value)
        table_end = value if table_end is None else min(table_end, value)
        q += 8
    n = cut[1] - cut[0]
    for i, value in enumerate(offsets):
        data[header_end + 8 * i:header_end + 8 * i + 8] = (value - n).to_bytes(8, "little")
    del data[cut[0]:cut[1]]
    with open(filename, "wb") as fh:
        fh.write(data)


def _check_names_utf8(path: Path, n_parts: int) -> None:
    """``BadInputError`` naming the first attribute name, channel name or string attribute of
    the headers that is not UTF-8 text (the bindings then raise a bare decode error or drop
    the part); the walk is :func:`_raw_channel_types`'s."""
    def check(raw: bytes, what: str) -> None:
        try:
            raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            shown = printable(raw.decode("utf-8", "backslashreplace"))
            raise BadInputError(f"{path}: corrupt EXR header ({what} {shown!r} is not UTF-8 "
                                f"text: byte 0x{raw[exc.start]:02x})") from None
    try:
        with open(path, "rb") as raw:
            fh = _HeaderStream(raw, 4)
            multipart = bool(int.from_bytes(fh.read(4), "little") & 0x1000)
            for part in range(n_parts if multipart else 1):
                name = fh.cstring()
                if not name:  # the empty header that ends a multi-part file's headers
                    return
                while name:
                    check(name, f"part {part}: attribute name")
                    kind = fh.cstring()
                    size = int.from_bytes(fh.read(4), "little", signed=True)
                    value = fh.read(max(size, 0))
                    if kind == b"chlist":
                        pos = 0
                        while pos < len(value) and value[pos] != 0:
                            end = value.index(b"\0", pos)
                            check(value[pos:end], f"part {part}: channel name")
                            pos = end + 17
                    elif kind == b"string":
                        check(value, f"part {part}: attribute {name.decode('utf-8', 'replace')}")
                    name = fh.cstring()
    except (EOFError, ValueError, OSError):
        return  # a damaged layout: the bindings' own message says more


def read_header(path: str | os.PathLike) -> ExrImage:
    """Headers only (fast): names, pixel types, windows, attributes; no pixels."""
    path = Path(path)
    _check_readable(path)
    exr_file = _open(path, header_only=True)
    _check_layout(path, exr_file)
    types = _raw_channel_types(path, len(exr_file.parts))
    return ExrImage(path, exr_file, pixels=False, types=types)


def read_exr(path: str | os.PathLike) -> ExrImage:
    """Read a whole EXR file; ``BadInputError`` naming the file when it is missing, not an EXR,
    truncated or corrupt (the bindings only warn on stderr and return fewer parts or channels
    for a damaged file, so every part and channel of the header is checked to be present).
    EXR has no checksums: damage inside an uncompressed chunk decodes and goes unnoticed."""
    path = Path(path)
    _check_readable(path)
    header = _open(path, header_only=True)
    _check_layout(path, header)
    identity = chunk_copy.file_identity(path)
    exr_file = _open(path, header_only=False)
    if len(exr_file.parts) != len(header.parts):
        _check_names_utf8(path, len(header.parts))
        raise BadInputError(
            f"{path}: corrupt or truncated EXR ({len(exr_file.parts)} of "
            f"{len(header.parts)} parts readable)")
    image = ExrImage(path, exr_file, pixels=True)
    layout = _single_part_layout(path) if len(image.parts) == 1 else None
    image.had_type = layout is None or "type" in layout[0]
    for part in image.parts:
        for name in part.channel_types:
            channel = part.channels.get(name)
            if channel is None or channel.pixels is None:
                raise BadInputError(
                    f"{path}: corrupt or truncated EXR (channel {name!r} of {part.label()} unreadable)")
    if image.multipart and chunk_copy.enabled():  # switched off: no second read for the CRC
        image.source = chunk_copy.snapshot(path, identity)
    return image


def require_same_size(reference: ExrImage, other: ExrImage, layer: str | None = None) -> None:
    """``BadInputError`` naming both files and sizes when the pass's data windows differ."""
    a, b = reference.data_window_shape(layer), other.data_window_shape(layer)
    wa, wb = reference.locate(layer)[0].data_window, other.locate(layer)[0].data_window
    if wa != wb:
        raise BadInputError(
            f"{other.path}: frame size {b[1]}x{b[0]} (data window {wb}) differs from "
            f"{reference.path}: {a[1]}x{a[0]} (data window {wa})")


# ---- writing --------------------------------------------------------------------------------

def quieten_attribute(settings: Mapping | str | None = None) -> str:
    """The ``quieten`` attribute text: JSON with the version and the run's settings."""
    if isinstance(settings, str):
        return settings
    record = {"version": __version__}
    if settings:
        record["settings"] = dict(settings)
    return json.dumps(record, sort_keys=True, default=str)


def write_exr_atomic(image: ExrImage, path: str | os.PathLike,
                     extra_attributes: Mapping | None = None, *,
                     settings: Mapping | str | None = None, lossless: bool = False,
                     compression: str | None = None) -> Path:
    """Write ``image`` to ``path`` through a temp file in the target folder and ``os.replace``.

    Every part gets ``quieten`` = :func:`quieten_attribute` (``settings``) plus any
    ``extra_attributes``. On any failure (including KeyboardInterrupt) the temp file is removed
    and an existing ``path`` is left untouched; ``OutputError`` names the file. A process killed
    outright (SIGKILL) can leave a ``.quieten-tmp-*`` file beside the target, never a truncated
    target. ``compression`` is a :data:`COMPRESSIONS` policy (default ``keep``;
    ``lossless=True`` means ``lossless-when-needed``: DWAA/DWAB parts as ZIP).
    """
    policy = compression or (WHEN_NEEDED if lossless else KEEP)
    if not image.has_pixels:
        raise ValueError(f"{image.path}: only the header was read; cannot write it")
    path = Path(path)
    attributes = {QUIETEN_ATTRIBUTE: quieten_attribute(settings)}
    attributes.update(extra_attributes or {})
    saved = [dict(p.header) for p in image.parts]
    try:
        with atomic.replacing(path) as tmp_name:
            for part in image.parts:
                part.header.update(attributes)
                part.header["compression"] = output_compression(part.compression, policy)
            _write_file(image, tmp_name)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write ({exc.strerror or _first_line(exc)})") from None
    except Exception as exc:
        raise OutputError(f"{path}: cannot write ({_first_line(exc)})") from None
    finally:
        for part, header in zip(image.parts, saved):  # the image stays as it was read
            part.header.clear()
            part.header.update(header)
    return path


# ---- temp files and finished outputs (farm contract, docs/farm.md) ---------------------------

def output_problem(path: str | os.PathLike) -> str | None:
    """Why the finished output ``path`` cannot be kept by ``--skip-existing``, or None: it must
    decode whole (every part and channel: a 0-byte or truncated file fails) and carry the
    ``quieten`` attribute the writer stores. The caller compares the recorded settings."""
    try:
        read_exr(path)
    except BadInputError as exc:
        return str(exc)
    return None


def recorded_attribute(path: str | os.PathLike) -> dict | None:
    """The parsed ``quieten`` attribute of ``path``'s first part (None when absent or not JSON)."""
    try:
        header = read_header(path).parts[0].header
    except BadInputError:
        return None
    text = header.get(QUIETEN_ATTRIBUTE)
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    try:
        value = json.loads(text) if isinstance(text, str) else None
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def _write_file(image: ExrImage, filename: str) -> None:
    """The one call that writes (tests replace it to simulate a failure mid-write): the
    untouched parts' chunks copied from the input (quieten.chunk_copy), else every part encoded."""
    why_not = chunk_copy.write_copying(image, filename)
    if why_not is None:
        return
    log.debug("%s: every part re-encoded (chunk copy: %s)", image.path, why_not)
    image._file.write(filename)
    if not image.had_type and len(image.parts) == 1:
        _strip_type_attribute(filename)


def in_memory(channels: dict[str, np.ndarray], path: str | os.PathLike = "<memory>") -> ExrImage:
    """A one-part image of ``channels`` (name -> (H, W) float16 or float32: HALF or FLOAT) held
    in memory, as read_exr gives a file's (quieten.arrays: a compositor's frames)."""
    first = next(iter(channels.values()))
    h, w = first.shape
    box = ((0, 0), (w - 1, h - 1))
    header = {"dataWindow": box, "displayWindow": box, "compression": OpenEXR.NO_COMPRESSION,
              "type": OpenEXR.scanlineimage}
    exr_file = OpenEXR.File(header, {n: np.ascontiguousarray(a) for n, a in channels.items()})
    part = exr_file.parts[0]
    part.header["channels"] = list(part.channels.values())  # as a file's header lists them
    return ExrImage(Path(path), exr_file, pixels=True)
