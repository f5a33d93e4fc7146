"""The chunk-copying writer (quieten.chunk_copy): a multi-part output whose untouched parts keep
the input's header attributes and chunks byte for byte, read back by OpenEXR equal to what the
re-encoding writer ($QUIETEN_CHUNK_COPY=0) writes, pixel for pixel and header for header; the
re-encoding writer for whatever the copier does not handle, never a wrong file."""
import logging
import os
import struct
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from quieten import chunk_copy, exr, synthetic
from quieten.errors import BadInputError
from quieten.exr import read_exr, write_exr_atomic

pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")

RNG = np.random.default_rng(31)
CODECS = [c for c in OpenEXR.Compression.__members__.values()
          if c != OpenEXR.NUM_COMPRESSION_METHODS]
DRIFTING = {OpenEXR.DWAA_COMPRESSION, OpenEXR.DWAB_COMPRESSION}


def channels(h, w, prefix):
    """HALF, FLOAT and UINT channels in a sane range (lossy codecs read NaN/inf specially)."""
    return {f"{prefix}.R": (RNG.random((h, w)) * 4).astype(np.float16),
            f"{prefix}.G": (RNG.random((h, w)) * 4).astype(np.float32),
            f"{prefix}.B": (RNG.random((h, w)) * 4).astype(np.float16),
            f"{prefix}.Z": (RNG.random((h, w)) * 100).astype(np.float32),
            f"{prefix}.id": RNG.integers(0, 2 ** 32, (h, w), dtype=np.uint32)}


def tiled(x, y, **header):
    t = OpenEXR.TileDescription()
    t.xSize, t.ySize = x, y
    return {"type": OpenEXR.tiledimage, "tiles": t, **header}


def window(x0, y0, w, h):
    return (np.array([x0, y0], np.int32), np.array([x0 + w - 1, y0 + h - 1], np.int32))


def write_parts(path, parts):
    """parts = [(name, header, (h, w))]; each part's channels from :func:`channels`."""
    objs = []
    for name, header, (h, w) in parts:
        header = {"dataWindow": window(0, 0, w, h), "displayWindow": window(-3, -2, 40, 24)} | header
        objs.append(OpenEXR.Part(header, channels(h, w, name), name))
    OpenEXR.File(objs).write(str(path))
    return path


def plain(value):
    """A header value as comparable plain data (numpy arrays, channels, tile descriptions)."""
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return ("array", value.dtype.str, value.tolist())
    if isinstance(value, OpenEXR.Channel):
        return ("channel", value.name, value.xSampling, value.ySampling, value.pLinear)
    if isinstance(value, OpenEXR.TileDescription):
        return ("tiles", value.xSize, value.ySize, value.mode, value.roundingMode)
    if isinstance(value, float) and np.isnan(value):
        return "nan"
    return value


def assert_same_file(a, b):
    """Read back by OpenEXR: the same parts, headers and pixels (bit for bit)."""
    ia, ib = read_exr(a), read_exr(b)
    assert len(ia.parts) == len(ib.parts)
    for pa, pb in zip(ia.parts, ib.parts):
        assert {k: plain(v) for k, v in pa.header.items()} == \
            {k: plain(v) for k, v in pb.header.items()}, pa.name
        assert sorted(pa.channels) == sorted(pb.channels)
        for name in pa.channels:
            x, y = pa.pixels(name), pb.pixels(name)
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), (pa.name, name)


def both_writers(image, tmp_path, monkeypatch, caplog, **kw):
    """The output written by the copier and by the re-encoding writer, and the copier's log."""
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="quieten"):
        copied = write_exr_atomic(image, tmp_path / "copied.exr", **kw)
    said = caplog.text
    monkeypatch.setenv(chunk_copy.ENV_CHUNK_COPY, "0")
    encoded = write_exr_atomic(image, tmp_path / "encoded.exr", **kw)
    monkeypatch.delenv(chunk_copy.ENV_CHUNK_COPY)
    return copied, encoded, said


def raw_parts(path):
    """(attributes, chunk payloads without the part number) of each part, from the file."""
    data = Path(path).read_bytes()
    _, parts = chunk_copy.read_layout(data)
    return [(p.attributes, [data[s + 4:e] for _, s, e in sorted(p.chunks)]) for p in parts]


def assert_untouched_parts_copied(src, out, untouched, written=("quieten",)):
    """Every input attribute of the untouched parts with the same type and bytes but those the
    writer sets (``written``: added, or replaced once), and their chunks byte for byte."""
    before, after = raw_parts(src), raw_parts(out)
    for i in untouched:
        (attrs_in, chunks_in), (attrs_out, chunks_out) = before[i], after[i]
        names = {n.decode() for n in attrs_out}
        assert names == {n.decode() for n in attrs_in} | set(written)
        assert all(attrs_out[n] == v for n, v in attrs_in.items() if n.decode() not in written)
        assert chunks_out == chunks_in


# ---- Cycles layout ---------------------------------------------------------------------------

def test_cycles_shot_copies_every_part_not_denoised(tmp_path, monkeypatch, caplog):
    shot = synthetic.make_shot(37, 23, 1, camera="pan", seed=5)
    pattern = shot.write(tmp_path / "in", "s.####.exr", layout="cycles", guides=True,
                         light_aovs=True, reference=False, truth=False)["noisy"]
    src = Path(str(pattern).replace("####", "0001"))
    image = read_exr(src)
    for layer in ("ViewLayer.Combined", "ViewLayer.Diffuse Direct"):
        image.set_pass(layer, image.get_pass(layer) * 0.5)
    image.add_channel("quieten.confidence", np.ones((23, 37), np.float32), part=0)
    copied, encoded, said = both_writers(image, tmp_path, monkeypatch, caplog, settings={"r": 1},
                                         extra_attributes={"quieten.inputs": "[]"})
    n = len(image.parts)
    assert f"{n - 2} of {n} parts copied" in said
    assert_same_file(copied, encoded)
    assert copied.read_bytes() == encoded.read_bytes()  # new attributes at their sorted place
    touched = {image.locate(p)[0].index for p in ("ViewLayer.Combined", "ViewLayer.Diffuse Direct")}
    assert_untouched_parts_copied(src, copied, [i for i in range(n) if i not in touched],
                                  written=("quieten", "quieten.inputs"))
    back = read_exr(copied)
    assert "quieten.confidence" in back.parts[0].channels  # the added channel was encoded


def test_rewriting_a_quieten_output_replaces_its_attributes(tmp_path, monkeypatch, caplog):
    src = write_parts(tmp_path / "in.exr", [("a", {"quieten": "old", "note": "kept"}, (9, 7)),
                                            ("b", {"quieten": "old"}, (9, 7))])
    image = read_exr(src)
    image.set_channels(["a.R"], np.zeros((1, 9, 7), np.float32), 0)
    copied, encoded, said = both_writers(image, tmp_path, monkeypatch, caplog, settings={"x": 2})
    assert "1 of 2 parts copied" in said
    assert_same_file(copied, encoded)
    assert '"x": 2' in read_exr(copied).parts[1].header["quieten"]
    assert_untouched_parts_copied(src, copied, [1])  # replaced: the layout refuses a duplicate


# ---- codecs, pixel types, tiles, sizes -------------------------------------------------------

@pytest.mark.parametrize("codec", CODECS, ids=lambda c: c.name)
def test_every_codec_copied_as_written(tmp_path, monkeypatch, caplog, codec):
    src = write_parts(tmp_path / "in.exr", [("beauty", {"compression": codec}, (23, 37)),
                                            ("aov", {"compression": codec}, (23, 37)),
                                            ("ids", {"compression": OpenEXR.ZIP_COMPRESSION},
                                             (23, 37))])
    image = read_exr(src)
    decoded = read_exr(src)
    image.set_channels(["beauty.R", "beauty.G"], np.full((2, 23, 37), 0.25, np.float32), 0)
    copied, encoded, said = both_writers(image, tmp_path, monkeypatch, caplog)
    assert "2 of 3 parts copied" in said
    assert_untouched_parts_copied(src, copied, [1, 2])
    if codec not in DRIFTING:
        assert_same_file(copied, encoded)
    if codec not in DRIFTING | {OpenEXR.B44_COMPRESSION, OpenEXR.B44A_COMPRESSION}:
        # an input the library wrote: its attributes sorted, its chunks what it re-encodes to
        assert copied.read_bytes() == encoded.read_bytes()
    back = read_exr(copied)
    for name in back.parts[1].channels:  # DWA included: copied, so not re-encoded, exact
        assert back.parts[1].pixels(name).tobytes() == decoded.parts[1].pixels(name).tobytes()
    # lossless-when-needed: DWA parts are re-encoded as ZIP by both writers, the rest copied
    copied, encoded, said = both_writers(read_exr(src), tmp_path, monkeypatch, caplog,
                                         lossless=True)
    assert_same_file(copied, encoded)


@pytest.mark.parametrize("order", [OpenEXR.INCREASING_Y, OpenEXR.DECREASING_Y])
def test_tiled_and_scanline_parts_odd_sizes_and_windows(tmp_path, monkeypatch, caplog, order):
    parts = [("beauty", tiled(16, 8, compression=OpenEXR.PIZ_COMPRESSION), (23, 37)),
             ("tiles", tiled(5, 3, compression=OpenEXR.ZIP_COMPRESSION,
                             lineOrder=OpenEXR.RANDOM_Y, dataWindow=window(-7, 5, 37, 23)),
              (23, 37)),
             ("lines", {"compression": OpenEXR.ZIPS_COMPRESSION, "lineOrder": order,
                        "dataWindow": window(3, -2, 37, 23)}, (23, 37)),
             ("pixel", {"compression": OpenEXR.RLE_COMPRESSION}, (1, 1)),
             ("one", tiled(4, 4, compression=OpenEXR.NO_COMPRESSION), (1, 1))]
    src = write_parts(tmp_path / "in.exr", parts)
    image = read_exr(src)
    image.set_channels(["beauty.Z"], np.zeros((1, 23, 37), np.float32), 0)
    copied, encoded, said = both_writers(image, tmp_path, monkeypatch, caplog)
    assert "4 of 5 parts copied" in said
    assert_same_file(copied, encoded)
    assert_untouched_parts_copied(src, copied, [1, 2, 3, 4])


@pytest.mark.parametrize("lone", [{}, tiled(2, 2, lineOrder=OpenEXR.RANDOM_Y)], ids=["lines", "tiles"])
def test_a_lone_re_encoded_part_among_many(tmp_path, monkeypatch, caplog, lone):
    # one part to encode: the bindings get a spare 1x1 part (its name taken by a real part here)
    src = write_parts(tmp_path / "in.exr", [("quieten.spare", lone, (3, 5)), ("b", {}, (4, 3))])
    image = read_exr(src)
    image.set_channels(["quieten.spare.R"], np.ones((1, 3, 5), np.float32), 0)
    copied, encoded, said = both_writers(image, tmp_path, monkeypatch, caplog)
    assert "1 of 2 parts copied" in said
    assert_same_file(copied, encoded)


# ---- what the copier leaves to the re-encoding writer ----------------------------------------

def fallback_reason(image, tmp_path, caplog):
    caplog.clear()
    with caplog.at_level(logging.DEBUG, logger="quieten"):
        out = write_exr_atomic(image, tmp_path / "fallback.exr")
    lines = [r.getMessage() for r in caplog.records if "every part re-encoded" in r.getMessage()]
    assert len(lines) == 1, caplog.text
    return out, lines[0]


def test_single_part_and_every_part_changed_are_re_encoded(tmp_path, caplog):
    single = tmp_path / "single.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION}, channels(5, 4, "x")).write(str(single))
    assert "not a multi-part file" in fallback_reason(read_exr(single), tmp_path, caplog)[1]
    src = write_parts(tmp_path / "in.exr", [("a", {}, (5, 4)), ("b", {}, (5, 4))])
    image = read_exr(src)
    image.parts[1].header["note"] = 1.5  # not a string: that part is encoded, and so all are
    image.set_channels(["a.R"], np.zeros((1, 5, 4), np.float32), 0)
    assert "every part changed" in fallback_reason(image, tmp_path, caplog)[1]


def test_a_policy_that_changes_a_codec_re_encodes_that_part(tmp_path, monkeypatch, caplog):
    src = write_parts(tmp_path / "in.exr", [("a", {"compression": OpenEXR.PIZ_COMPRESSION}, (5, 4)),
                                            ("b", {"compression": OpenEXR.DWAA_COMPRESSION}, (5, 4)),
                                            ("c", {"compression": OpenEXR.ZIP_COMPRESSION}, (5, 4))])
    image = read_exr(src)
    image.set_channels(["a.R"], np.zeros((1, 5, 4), np.float32), 0)
    copied, encoded, said = both_writers(image, tmp_path, monkeypatch, caplog,
                                         compression="lossless-when-needed")
    assert "1 of 3 parts copied" in said
    assert read_exr(copied).parts[1].compression == OpenEXR.ZIP_COMPRESSION
    assert_same_file(copied, encoded)
    assert_untouched_parts_copied(src, copied, [2])


@pytest.mark.parametrize("damage", ["same size", "truncated", "removed"])
def test_an_input_changed_after_it_was_read_is_not_copied(tmp_path, caplog, damage):
    src = write_parts(tmp_path / "in.exr", [("a", {}, (9, 7)), ("b", {}, (9, 7))])
    image = read_exr(src)
    want = read_exr(src)
    stat = src.stat()
    data = bytearray(src.read_bytes())
    if damage == "same size":  # a chunk's bytes, the file's times put back
        data[-20:] = bytes(20)
        src.write_bytes(bytes(data))
        os.utime(src, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    elif damage == "truncated":
        src.write_bytes(bytes(data[:len(data) // 2]))
    else:
        src.unlink()
    out, why = fallback_reason(image, tmp_path, caplog)
    assert "changed since it was read" in why or "No such file" in why
    for a, b in zip(read_exr(out).parts, want.parts):  # what was decoded, not the damage
        for name in a.channels:
            assert a.pixels(name).tobytes() == b.pixels(name).tobytes()


def test_a_broken_offset_table_fails_loudly_or_is_not_copied(tmp_path, caplog):
    src = write_parts(tmp_path / "in.exr", [("a", {}, (40, 7)), ("b", {}, (40, 7))])
    data = bytearray(src.read_bytes())
    _, layout = chunk_copy.read_layout(bytes(data))
    table = min(s for p in layout for _, s, _ in p.chunks) - 8  # part b's last entry
    data[table:table + 8] = struct.pack("<Q", len(data) + 100)
    bad = tmp_path / "bad.exr"
    bad.write_bytes(bytes(data))
    with pytest.raises(chunk_copy.LayoutError):
        chunk_copy.read_layout(bytes(data))
    try:
        image = read_exr(bad)
    except BadInputError:
        return  # the reader refuses it: nothing is written
    out, why = fallback_reason(image, tmp_path, caplog)
    assert "offset table" in why
    for a, b in zip(read_exr(out).parts, image.parts):
        for name in a.channels:
            assert a.pixels(name).tobytes() == b.pixels(name).tobytes()


def test_every_truncation_of_the_container_is_refused(tmp_path):
    src = write_parts(tmp_path / "in.exr", [("a", tiled(4, 4), (9, 7)), ("b", {}, (9, 7))])
    data = src.read_bytes()
    chunk_copy.read_layout(data)
    for cut in range(0, len(data), 7):
        with pytest.raises(chunk_copy.LayoutError):
            chunk_copy.read_layout(data[:cut])


def test_the_switch_turns_the_copier_off(tmp_path, monkeypatch, caplog):
    src = write_parts(tmp_path / "in.exr", [("a", {}, (5, 4)), ("b", {}, (5, 4))])
    monkeypatch.setenv(chunk_copy.ENV_CHUNK_COPY, "0")
    assert "QUIETEN_CHUNK_COPY=0" in fallback_reason(read_exr(src), tmp_path, caplog)[1]
