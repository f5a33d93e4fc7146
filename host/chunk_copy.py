"""Writing a multi-part EXR by copying the compressed chunks of the parts no stage changed.

A Cycles frame has 12 parts and quieten denoises one or a few of them; re-encoding the other
11 cost most of a small frame's EXR time (docs/benchmarks.md, "Speed: per-frame costs"). This
writer builds the output from the input file's own bytes: each untouched part keeps its header
(attribute by attribute, byte for byte, with quieten's string attributes added or replaced),
its offset table rewritten to the new positions and its chunks byte for byte; only the parts
that changed (a denoised pass, an added channel, a codec the output policy changes) are
encoded, by the OpenEXR bindings into memory, and their headers and chunks spliced in. Added
attributes go where the library puts them (sorted by name), so a file the library wrote, with
a lossless codec, comes out with the bytes the re-encoding writer gives (tested).

The layout (https://openexr.com/en/latest/OpenEXRFileLayout.html): magic, version (2 with the
multi-part bit 0x1000, and 0x400 for names over 31 bytes), one header per part (attributes
``name\\0type\\0int32 size, value`` up to an empty name), an empty header, one offset table per
part (``chunkCount`` uint64 file positions), then the chunks, each starting with its part
number: scanline ``int32 y, int32 size, data``, tiled ``int32 tx, ty, lx, ly, int32 size,
data``.

What it does not handle returns a reason (:func:`write_copying`) and the caller re-encodes the
whole file: single-part files (their one part holds the denoised pass), images not read from a
file or whose file changed since (size, times, inode or CRC-32 differ), deep parts, mip/rip
levels, a version field with unknown flags, an offset table or chunk that does not match the
part's data window and codec, an attribute changed to anything but a string.
"""
from __future__ import annotations

import dataclasses
import io
import logging
import mmap
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import OpenEXR

log = logging.getLogger(__name__)

ENV_CHUNK_COPY = "QUIETEN_CHUNK_COPY"  # "0": every part re-encoded, as before this writer
MAGIC = b"\x76\x2f\x31\x01"
MULTIPART, LONG_NAMES = 0x1000, 0x400
SCANLINE, TILED = b"scanlineimage", b"tiledimage"


class LayoutError(ValueError):
    """The file's container is not one this writer copies from (the reason is the message)."""


def enabled() -> bool:
    return os.environ.get(ENV_CHUNK_COPY, "").strip() != "0"


# ---- the input as it was read ---------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Source:
    """The file an image was decoded from, as it was then: the copier uses it only when it is
    unchanged (same stat identity and CRC-32 of every byte)."""
    path: Path
    identity: tuple
    crc: int


def file_identity(path: os.PathLike) -> tuple:
    return _identity(os.stat(path))


def _identity(st: os.stat_result) -> tuple:
    return (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)


def snapshot(path: os.PathLike, identity_before: tuple) -> Source | None:
    """``path``'s Source, or None when it changed since ``identity_before`` (taken before the
    decode: what was decoded is then what is read here)."""
    with open(path, "rb") as fh:
        crc = zlib.crc32(fh.read())
    after = file_identity(path)
    return Source(Path(path), after, crc) if after == identity_before else None


def _unchanged_bytes(source: Source) -> bytes | None:
    with open(source.path, "rb") as fh:
        data = fh.read()
        identity = _identity(os.fstat(fh.fileno()))
    if identity != source.identity or zlib.crc32(data) != source.crc:
        return None
    return data


# ---- parsing a multi-part file's container ----------------------------------------------------

@dataclasses.dataclass
class PartLayout:
    """One part: its attributes (name -> (type, value)) in file order, raw, and its chunks as
    (table index, start, end) byte ranges of the file, the part-number prefix included."""
    attributes: dict[bytes, tuple[bytes, bytes]]
    chunks: list[tuple[int, int, int]]


def _cstring(data: bytes, pos: int) -> tuple[bytes, int]:
    end = data.find(b"\0", pos)
    if end < 0:
        raise LayoutError("a header runs past the end of the file")
    return data[pos:end], end + 1


def _attributes(data: bytes, pos: int) -> tuple[dict, int]:
    attrs = {}
    while True:
        name, pos = _cstring(data, pos)
        if not name:
            return attrs, pos
        kind, pos = _cstring(data, pos)
        if pos + 4 > len(data):
            raise LayoutError("a header runs past the end of the file")
        (size,) = struct.unpack_from("<i", data, pos)
        if size < 0 or pos + 4 + size > len(data):
            raise LayoutError(f"attribute {name!r} has a bad size")
        if name in attrs:
            raise LayoutError(f"attribute {name!r} appears twice")
        attrs[name] = (kind, data[pos + 4:pos + 4 + size])
        pos += 4 + size


def _value(attrs: dict, name: bytes, kind: bytes, fmt: str | None = None):
    """The attribute ``name`` of type ``kind``, unpacked by ``fmt`` (None: its raw bytes)."""
    if name not in attrs or attrs[name][0] != kind or (
            fmt is not None and len(attrs[name][1]) != struct.calcsize("<" + fmt)):
        raise LayoutError(f"no {kind.decode()} attribute {name.decode()}")
    return attrs[name][1] if fmt is None else struct.unpack("<" + fmt, attrs[name][1])


def read_layout(data: bytes) -> tuple[int, list[PartLayout]]:
    """(version field, parts) of a multi-part file's bytes; ``LayoutError`` for anything else or
    a container whose tables and chunks do not agree with the headers."""
    if data[:4] != MAGIC or len(data) < 8:
        raise LayoutError("not an EXR file")
    (version,) = struct.unpack_from("<I", data, 4)
    if version & 0xFF != 2 or version & ~(0xFF | MULTIPART | LONG_NAMES) or not version & MULTIPART:
        raise LayoutError(f"version field 0x{version:x} (only multi-part image files are copied)")
    headers, pos = [], 8
    while data[pos:pos + 1] != b"\0":
        attrs, pos = _attributes(data, pos)
        headers.append(attrs)
        if pos >= len(data):
            raise LayoutError("the headers run past the end of the file")
    pos += 1
    counts = [_value(h, b"chunkCount", b"int", "i")[0] for h in headers]
    table_end = pos + 8 * sum(counts)
    if not counts or min(counts) < 1 or table_end > len(data):
        raise LayoutError("the offset tables run past the end of the file")
    parts = []
    for index, (attrs, count) in enumerate(zip(headers, counts)):
        offsets = struct.unpack_from(f"<{count}Q", data, pos)
        pos += 8 * count
        parts.append(PartLayout(attrs, _chunks(data, index, attrs, offsets, table_end)))
    _check_disjoint(parts, table_end)
    return version, parts


def _chunks(data: bytes, index: int, attrs: dict, offsets, table_end: int) -> list:
    """Each chunk's byte range, checked against the part's geometry: scanline blocks at equal
    steps of y from the data window's top covering it, one-level tiles in row-major order."""
    kind = _value(attrs, b"type", b"string")
    x0, y0, x1, y1 = _value(attrs, b"dataWindow", b"box2i", "4i")
    width, height = x1 - x0 + 1, y1 - y0 + 1
    if width < 1 or height < 1:
        raise LayoutError("an empty data window")
    if kind == TILED:
        tx, ty, mode = _value(attrs, b"tiles", b"tiledesc", "IIB")
        if mode & 0x0F != 0 or tx < 1 or ty < 1:
            raise LayoutError("a tiled part with mip or rip levels")
        nx = -(-width // tx)
        expected = [(i % nx, i // nx, 0, 0) for i in range(nx * -(-height // ty))]
        head = 24
    elif kind == SCANLINE:
        head, expected = 12, None
    else:
        raise LayoutError(f"a part of type {kind!r} (deep data is not copied)")
    if expected is not None and len(offsets) != len(expected):
        raise LayoutError("chunkCount does not match the tiles")
    chunks, ys = [], []
    for i, start in enumerate(offsets):
        if start < table_end or start + head > len(data):
            raise LayoutError(f"offset table entry {i} points outside the chunks")
        fields = struct.unpack_from(f"<{head // 4}i", data, start)
        if fields[0] != index:
            raise LayoutError(f"chunk {i} carries part number {fields[0]}")
        if expected is not None and fields[1:5] != expected[i]:
            raise LayoutError(f"chunk {i} holds tile {fields[1:5]}")
        ys.append(fields[1])
        end = start + head + fields[-1]
        if fields[-1] < 0 or end > len(data):
            raise LayoutError(f"chunk {i} runs past the end of the file")
        chunks.append((i, start, end))
    if expected is None:
        _check_scanlines(ys, y0, height)
    return chunks


def _check_scanlines(ys: list[int], y0: int, height: int) -> None:
    step = ys[1] - ys[0] if len(ys) > 1 else height
    if ys[0] != y0 or step < 1 or len(ys) != -(-height // step) or any(
            y != y0 + i * step for i, y in enumerate(ys)):
        raise LayoutError("the scanline blocks do not cover the data window in equal steps")


def _check_disjoint(parts: list[PartLayout], table_end: int) -> None:
    ranges = sorted((s, e) for p in parts for _, s, e in p.chunks)
    last = table_end
    for start, end in ranges:
        if start < last:
            raise LayoutError("two chunks overlap")
        last = end


# ---- writing --------------------------------------------------------------------------------

def _string_attribute(name: str, value: str) -> tuple[bytes, tuple[bytes, bytes]]:
    return name.encode("utf-8"), (b"string", value.encode("utf-8"))


def _header_bytes(attrs: dict) -> bytes:
    return b"".join(name + b"\0" + kind + b"\0" + struct.pack("<i", len(value)) + value
                    for name, (kind, value) in attrs.items()) + b"\0"


def _same(a, b) -> bool:
    """Header values equal as the bindings give them (numpy arrays and tuples of them too)."""
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if hasattr(a, "shape") or hasattr(b, "shape"):
        return getattr(a, "shape", None) == getattr(b, "shape", None) and bool((a == b).all())
    if isinstance(a, OpenEXR.Channel) and isinstance(b, OpenEXR.Channel):
        return (a.name, a.xSampling, a.ySampling, a.pLinear) == (
            b.name, b.xSampling, b.ySampling, b.pLinear)
    try:
        return type(a) is type(b) and bool(a == b)
    except Exception:  # noqa: BLE001  a type without a usable equality: not the same
        return False


def copied_header(part, as_read: dict, layout: PartLayout) -> dict | None:
    """The part's header as the input file holds it plus the attributes the writer set (each
    a string, as ``write_exr_atomic`` sets them), or None when the part must be re-encoded:
    a channel set, an attribute that is not a string, a removed attribute or a changed codec."""
    header = part.header
    if set(as_read) - set(header) or set(part.channels) != {c.name for c in header["channels"]}:
        return None
    attrs = dict(layout.attributes)
    for key, value in header.items():
        if key in as_read and _same(value, as_read[key]):
            continue
        if not isinstance(value, str) or key == "name":
            return None
        name, typed = _string_attribute(key, value)
        attrs = _with_attribute(attrs, name, typed)
    return attrs


def _with_attribute(attrs: dict, name: bytes, typed: tuple) -> dict:
    """``attrs`` with ``name`` replaced in place, or inserted before the first greater name:
    the library writes a header's attributes sorted by name, so its files keep their bytes."""
    if name in attrs:
        return {n: (typed if n == name else v) for n, v in attrs.items()}
    items = list(attrs.items())
    at = next((i for i, (n, _) in enumerate(items) if n > name), len(items))
    return dict(items[:at] + [(name, typed)] + items[at:])


def _encoded(image, indices: list[int]) -> tuple[int, list[PartLayout], bytes]:
    """The parts ``indices`` encoded by the bindings into a multi-part file in memory: its
    version field, its parts parsed and its bytes. A 1x1 scanline spare part makes a lone
    part's file multi-part (its header then as in the full file)."""
    parts = [OpenEXR.Part(dict(image.parts[i].header), dict(image.parts[i].channels),
                          image.parts[i].name) for i in indices]
    if len(parts) == 1:
        header = dict(image.parts[indices[0]].header)
        for key in ("channels", "tiles", "chunkCount"):
            header.pop(key, None)
        (x0, y0), _ = image.parts[indices[0]].data_window
        header.update(type=OpenEXR.scanlineimage, compression=OpenEXR.NO_COMPRESSION,
                      lineOrder=OpenEXR.INCREASING_Y, dataWindow=((x0, y0), (x0, y0)))
        spare = "quieten.spare" if image.parts[indices[0]].name != "quieten.spare" else "spare"
        parts.append(OpenEXR.Part(header, {"Z": np.zeros((1, 1), np.float16)}, spare))
    buffer = io.BytesIO()
    OpenEXR.File(parts).write(buffer)
    data = buffer.getvalue()
    return read_layout(data) + (data,)


def write_copying(image, filename: str) -> str | None:
    """Write ``image`` (headers already carrying the output's attributes and codecs) to
    ``filename``, copying every untouched part's chunks from its source file; None when written,
    else why not (nothing is written then: the caller re-encodes every part)."""
    if not enabled():
        return f"${ENV_CHUNK_COPY}=0"
    source = getattr(image, "source", None)
    if source is None or len(image.parts) < 2:
        return "not a multi-part file read unchanged from disk"
    try:
        data = _unchanged_bytes(source)
    except OSError as exc:  # gone or unreadable: the pixels in memory are still whole
        return f"{source.path}: {exc.strerror or exc}"
    if data is None:
        return f"{source.path} changed since it was read"
    try:
        pieces, copied = _output_pieces(image, data)
        if pieces is None:
            return "every part changed"
        with open(filename, "wb") as fh:  # piece by piece: no second copy of the file in memory
            fh.writelines(pieces)
        with open(filename, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as out:
            read_layout(out)  # the container written must parse as one this writer copies from
    except LayoutError as exc:
        return str(exc)
    except Exception as exc:  # noqa: BLE001  the whole re-encode then says what is wrong
        return f"{type(exc).__name__}: {exc}"
    log.debug("%s: %d of %d parts copied", source.path, copied, len(image.parts))
    return None


def _output_pieces(image, data: bytes) -> tuple[list | None, int]:
    """(the output file's pieces in order, parts copied); (None, 0) when no part can be copied."""
    version, layouts = read_layout(data)
    as_read = OpenEXR.File(io.BytesIO(data), separate_channels=True, header_only=True)
    if len(layouts) != len(image.parts) or len(as_read.parts) != len(layouts):
        raise LayoutError("the file's parts differ from the image's")
    changed = {index for index, _ in image.modified}
    headers = [None if i in changed else copied_header(p, as_read.parts[i].header, layouts[i])
               for i, p in enumerate(image.parts)]
    fresh = [i for i, h in enumerate(headers) if h is None]
    if len(fresh) == len(headers):
        return None, 0
    return _assemble(data, version, layouts, headers, fresh, image), len(headers) - len(fresh)


def _assemble(data: bytes, version: int, layouts, headers, fresh: list[int], image) -> list:
    """The output file's pieces: magic, version, headers, offset tables and chunks, the copied
    parts' from ``data``, the others' from their new encoding."""
    sources = [(data, layouts[i], headers[i]) for i in range(len(headers))]
    if fresh:
        new_version, encoded, new_data = _encoded(image, fresh)
        version |= new_version & LONG_NAMES
        for j, i in enumerate(fresh):
            sources[i] = (new_data, encoded[j], encoded[j].attributes)
    if any(len(n) > 31 or len(k) > 31 for _, _, h in sources for n, (k, _) in h.items()):
        version |= LONG_NAMES
    head = [MAGIC, struct.pack("<I", version)]
    head += [_header_bytes(h) for _, _, h in sources] + [b"\0"]
    at = sum(map(len, head)) + 8 * sum(len(p.chunks) for _, p, _ in sources)
    tables, body = [], []
    for index, (blob, part, _) in enumerate(sources):
        offsets = [0] * len(part.chunks)
        for i, start, end in sorted(part.chunks, key=lambda c: c[1]):  # the file's own order
            offsets[i] = at
            body += [struct.pack("<i", index), memoryview(blob)[start + 4:end]]
            at += end - start
        tables.append(struct.pack(f"<{len(offsets)}Q", *offsets))
    return head + tables + body
