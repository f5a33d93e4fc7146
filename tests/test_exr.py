"""EXR reading and writing: pixel types, parts, layers, tiling, windows, headers, compressions,
bit-exact passthrough, atomic writes and the errors users see."""
import os
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from quieten import atomic, exr
from quieten.errors import BadInputError, OutputError
from quieten.exr import read_exr, read_header, require_same_size, write_exr_atomic

# The test data holds NaNs on purpose; numpy warns when tests do arithmetic on them.
pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")

H, W = 24, 40  # small: the suite must stay fast on 2 cores
RNG = np.random.default_rng(20240611)

# Half bit patterns a passthrough must keep: quiet NaN with payload, signalling NaN, negative
# NaN, +-inf, -0, the smallest subnormal, the largest finite.
HALF_SPECIALS = np.array([0x7E01, 0x7C01, 0xFE33, 0x7C00, 0xFC00, 0x8000, 0x0001, 0x7BFF],
                         dtype=np.uint16).view(np.float16)
FLOAT_SPECIALS = np.array([0x7FC00001, 0x7F800001, 0xFFC12345, 0x7F800000, 0x80000000, 0x00000001],
                          dtype=np.uint32).view(np.float32)


def half(shape=(H, W), scale=4.0):
    a = (RNG.standard_normal(shape) * scale).astype(np.float16)
    a.flat[:len(HALF_SPECIALS)] = HALF_SPECIALS
    return a


def single(shape=(H, W), scale=4.0):
    a = (RNG.standard_normal(shape) * scale).astype(np.float32)
    a.flat[:len(FLOAT_SPECIALS)] = FLOAT_SPECIALS
    return a


def uint(shape=(H, W)):
    return RNG.integers(0, 2**32, shape, dtype=np.uint32)


def write_raw(path, parts, multipart=None):
    """Write with the bindings directly: parts = [(name, header, {channel: array})]."""
    if len(parts) == 1 and not multipart:
        _, header, channels = parts[0]
        OpenEXR.File(dict(header), dict(channels)).write(str(path))
    else:
        OpenEXR.File([OpenEXR.Part(dict(h), dict(c), n) for n, h, c in parts]).write(str(path))
    return path


def raw_headers(path):
    """Every part's attributes as on disk: name -> (type name, value bytes), from the EXR
    header layout, independent of the bindings (so type changes such as double->float show)."""
    data = Path(path).read_bytes()
    multipart = bool(struct.unpack("<I", data[4:8])[0] & 0x1000)
    pos, parts = 8, []
    while True:
        attrs = {}
        while True:
            end = data.index(b"\0", pos)
            name = data[pos:end].decode()
            pos = end + 1
            if not name:
                break
            end = data.index(b"\0", pos)
            kind = data[pos:end].decode()
            size = struct.unpack("<i", data[end + 1:end + 5])[0]
            attrs[name] = (kind, data[end + 5:end + 5 + size])
            pos = end + 5 + size
        parts.append(attrs)
        if not multipart or data[pos] == 0:
            return parts


def bits(a):
    return np.ascontiguousarray(a).view(np.uint8).tobytes()


def assert_bit_exact(a, b):
    assert a.dtype == b.dtype and a.shape == b.shape
    assert bits(a) == bits(b)


def round_trip(src, tmp_path, **kw):
    out = tmp_path / "out.exr"
    write_exr_atomic(read_exr(src), out, **kw)
    return out


# ---- pixel types and passthrough --------------------------------------------------------------

def test_every_pixel_type_round_trips_bit_exact(tmp_path):
    channels = {"R": half(), "G": single(), "B": uint(), "Z": single(), "id": uint(),
                "diffuse.R": half(), "diffuse.G": half(), "diffuse.B": half()}
    src = write_raw(tmp_path / "in.exr", [(None, {"compression": OpenEXR.ZIP_COMPRESSION}, channels)])
    image = read_exr(src)
    assert image.parts[0].channel_types["R"] == OpenEXR.HALF
    assert image.parts[0].channel_types["G"] == OpenEXR.FLOAT
    assert image.parts[0].channel_types["B"] == OpenEXR.UINT
    out = round_trip(src, tmp_path)
    back = read_exr(out)
    for name, original in channels.items():
        assert_bit_exact(back.parts[0].pixels(name), original)  # NaN payloads and -0 included
    assert not back.multipart


def test_set_pass_keeps_pixel_types_and_untouched_channels(tmp_path):
    channels = {"R": half(), "G": single(), "B": uint(), "A": half(), "Z": single(),
                "other.R": half(), "other.G": half(), "other.B": half()}
    src = write_raw(tmp_path / "in.exr", [(None, {"compression": OpenEXR.PIZ_COMPRESSION}, channels)])
    image = read_exr(src)
    rgba = image.get_pass(None)
    assert rgba.shape == (4, H, W) and rgba.dtype == np.float32
    new = RNG.uniform(0, 1000, size=rgba.shape).astype(np.float32)
    new[2, 0, :3] = [-5.0, 4.6e9, np.nan]        # uint: clipped low, clipped high, NaN -> 0
    image.set_pass("rgba", new)
    back = read_exr(round_trip_image(image, tmp_path))
    part = back.parts[0]
    assert_bit_exact(part.pixels("R"), new[0].astype(np.float16))   # numpy's float16 rounding
    assert_bit_exact(part.pixels("G"), new[1])
    expected_b = np.rint(np.nan_to_num(new[2].astype(np.float64), nan=0)).clip(0, 2**32 - 1)
    assert_bit_exact(part.pixels("B"), expected_b.astype(np.uint32))
    assert part.pixels("B")[0, :3].tolist() == [0, 2**32 - 1, 0]
    for name in ("Z", "other.R", "other.G", "other.B"):
        assert_bit_exact(part.pixels(name), channels[name])


def round_trip_image(image, tmp_path, name="set.exr", **kw):
    return write_exr_atomic(image, tmp_path / name, **kw)


def test_uint_pass_is_exact_below_2_24(tmp_path):
    ids = np.arange(H * W, dtype=np.uint32).reshape(H, W) * 997  # ids up to ~1e6, exact in float32
    src = write_raw(tmp_path / "in.exr", [(None, {}, {"id.X": ids})])
    assert np.array_equal(read_exr(src).get_pass("id")[0], ids.astype(np.float32))


# ---- multi-part, multilayer ---------------------------------------------------------------------

def blender_like(path, with_custom=True):
    common = {"compression": OpenEXR.ZIP_COMPRESSION, "BlenderMultiChannel": "Blender V2.55.1 and newer",
              "cycles.ViewLayer.samples": "16", "RenderTime": "00:02.55"}
    if with_custom:
        common["cryptomatte/f834d0a/manifest"] = '{"Cube": "3f800000", "name with space": "40000000"}'
    parts = [
        ("ViewLayer.Combined", common, {f"ViewLayer.Combined.{c}": half() for c in "RGBA"}),
        ("ViewLayer.Vector", common, {f"ViewLayer.Vector.{c}": single() for c in "XYZW"}),
        ("ViewLayer.Diffuse Direct", common, {f"ViewLayer.Diffuse Direct.{c}": half() for c in "RGB"}),
        ("ViewLayer.Object Index", common, {"ViewLayer.Object Index.X": single()}),
        ("ids", {"compression": OpenEXR.RLE_COMPRESSION}, {"objid": uint()}),
    ]
    return write_raw(path, parts), parts


def test_multipart_passes_by_layer_and_part(tmp_path):
    src, parts = blender_like(tmp_path / "mp.exr")
    image = read_exr(src)
    assert image.multipart and [p.name for p in image.parts] == [n for n, _, _ in parts]
    vector = image.get_pass("ViewLayer.Vector")
    assert vector.shape == (4, H, W)
    for i, c in enumerate("XYZW"):  # documented XYZW order, not the file's alphabetical order
        assert_bit_exact(vector[i], parts[1][2][f"ViewLayer.Vector.{c}"])
    assert image.get_pass("ViewLayer.Diffuse Direct").shape == (3, H, W)
    assert image.get_pass("ViewLayer.Object Index").shape == (1, H, W)
    assert image.get_pass("objid").shape == (1, H, W)          # a channel of a part by full name
    assert image.get_pass("ids").shape == (1, H, W)            # a part by its name
    assert list(image.layers()) == ["ViewLayer.Combined", "ViewLayer.Vector",
                                    "ViewLayer.Diffuse Direct", "ViewLayer.Object Index", ""]


def test_multipart_passthrough_and_set(tmp_path):
    src, parts = blender_like(tmp_path / "mp.exr")
    image = read_exr(src)
    diffuse = image.get_pass("ViewLayer.Diffuse Direct")
    image.set_pass("ViewLayer.Diffuse Direct", diffuse * 0.5)
    out = round_trip_image(image, tmp_path, settings={"radius": 2})
    back = read_exr(out)
    for part, (name, _, channels) in zip(back.parts, parts):
        assert part.name == name
        for cname, original in channels.items():
            if name == "ViewLayer.Diffuse Direct":
                assert_bit_exact(part.pixels(cname), (original.astype(np.float32) * 0.5).astype(np.float16))
            else:
                assert_bit_exact(part.pixels(cname), original)
    assert back.parts[4].compression == OpenEXR.RLE_COMPRESSION


def test_nuke_style_parts_with_same_channels(tmp_path):
    # each part holds plain R,G,B: the default layer is the first part, others by part name
    a, b = {c: half() for c in "RGB"}, {c: half() for c in "RGB"}
    src = write_raw(tmp_path / "nk.exr", [("rgba", {}, a), ("diffuse", {}, b)])
    image = read_exr(src)
    assert_bit_exact(image.get_pass(None)[0], a["R"].astype(np.float32))
    assert_bit_exact(image.get_pass("diffuse")[2], b["B"].astype(np.float32))
    assert set(image.layers()) == {"rgba", "diffuse"}
    with pytest.raises(BadInputError, match="several parts"):
        image.get_pass("R")


def test_channel_api_used_by_the_pipeline(tmp_path):
    # pass_channels / get_channels / set_channels: denoise RGB of an RGBA pass, alpha untouched
    a, b = {c: half() for c in "RGBA"}, {c: half() for c in "RGB"}
    src = write_raw(tmp_path / "nk.exr", [("rgba", {}, a), ("diffuse", {}, b)])
    image = read_exr(src)
    assert image.shape == (H, W)
    names = image.pass_channels(None)
    assert names == ["R", "G", "B", "A"]
    rgb = image.get_channels(names[:3])                          # first part holding them
    assert_bit_exact(rgb[1], a["G"].astype(np.float32))
    part, diffuse_names = image.locate("diffuse")
    assert_bit_exact(image.get_channels(diffuse_names, part.index)[0], b["R"].astype(np.float32))
    image.set_channels(names[:3], np.zeros((3, H, W), np.float32))
    image.set_channels(diffuse_names, np.ones((3, H, W), np.float32), part="diffuse")
    back = read_exr(round_trip_image(image, tmp_path))
    assert not back.parts[0].pixels("R").any() and np.all(back.parts[1].pixels("B") == 1)
    assert_bit_exact(back.parts[0].pixels("A"), a["A"])
    with pytest.raises(BadInputError, match="no channel 'Q'"):
        image.get_channels(["Q"])
    with pytest.raises(ValueError, match="shape"):
        image.set_channels(["R"], np.zeros((2, H, W), np.float32))


def test_multilayer_single_part(tmp_path):
    channels = {"R": half(), "G": half(), "B": half(), "A": half(),
                "ViewLayer.Diffuse Direct.R": half(), "ViewLayer.Diffuse Direct.G": half(),
                "ViewLayer.Diffuse Direct.B": half(), "ViewLayer.Vector.X": single(),
                "ViewLayer.Vector.Y": single(), "ViewLayer.Vector.Z": single(),
                "ViewLayer.Vector.W": single(), "depth.Z": single()}
    src = write_raw(tmp_path / "ml.exr", [(None, {}, channels)])
    image = read_exr(src)
    assert not image.multipart
    assert image.locate("ViewLayer.Diffuse Direct")[1] == [
        "ViewLayer.Diffuse Direct.R", "ViewLayer.Diffuse Direct.G", "ViewLayer.Diffuse Direct.B"]
    assert image.get_pass("depth").shape == (1, H, W)
    image.set_pass("ViewLayer.Diffuse Direct", np.zeros((3, H, W), np.float32))
    back = read_exr(round_trip_image(image, tmp_path))
    assert not back.parts[0].pixels("ViewLayer.Diffuse Direct.G").any()
    for name in ("R", "A", "ViewLayer.Vector.W", "depth.Z"):
        assert_bit_exact(back.parts[0].pixels(name), channels[name])


# ---- tiling, windows, subsampling -------------------------------------------------------------

def tiles(x, y):
    t = OpenEXR.TileDescription()
    t.xSize, t.ySize = x, y
    return t


def window(x0, y0, w, h):
    return (np.array([x0, y0], np.int32), np.array([x0 + w - 1, y0 + h - 1], np.int32))


def test_tiled_with_offset_data_window(tmp_path):
    header = {"type": OpenEXR.tiledimage, "tiles": tiles(16, 8),
              "compression": OpenEXR.ZIPS_COMPRESSION, "lineOrder": OpenEXR.RANDOM_Y,
              "dataWindow": window(-7, 5, W, H), "displayWindow": window(0, 0, 64, 48)}
    channels = {"R": half(), "G": half(), "B": half(), "Z": single()}
    src = write_raw(tmp_path / "tiled.exr", [(None, header, channels)])
    image = read_exr(src)
    part = image.parts[0]
    assert part.data_window == ((-7, 5), (-7 + W - 1, 5 + H - 1))
    assert part.display_window == ((0, 0), (63, 47))
    assert image.data_window_shape() == (H, W) and image.get_pass().shape == (3, H, W)
    image.set_pass(None, image.get_pass() + 1)
    out = round_trip_image(image, tmp_path)
    back = read_exr(out).parts[0]
    assert back.header["type"] == OpenEXR.tiledimage
    assert (back.header["tiles"].xSize, back.header["tiles"].ySize) == (16, 8)
    assert back.data_window == part.data_window and back.display_window == part.display_window
    assert_bit_exact(back.pixels("Z"), channels["Z"])
    before, after = raw_headers(src)[0], raw_headers(out)[0]
    for name in ("tiles", "dataWindow", "displayWindow", "compression", "lineOrder", "channels"):
        assert after[name] == before[name]


def test_tiled_multipart_mixed_with_scanline(tmp_path):
    tiled = {"type": OpenEXR.tiledimage, "tiles": tiles(8, 8), "compression": OpenEXR.PIZ_COMPRESSION}
    src = write_raw(tmp_path / "mix.exr", [("beauty", tiled, {c: half() for c in "RGBA"}),
                                           ("aov", {"type": OpenEXR.scanlineimage}, {"aov.Z": single()})])
    out = round_trip(src, tmp_path)
    assert [p.header["type"] for p in read_exr(out).parts] == [OpenEXR.tiledimage, OpenEXR.scanlineimage]
    for a, b in zip(read_exr(src).parts, read_exr(out).parts):
        for name in a.channel_types:
            assert_bit_exact(a.pixels(name), b.pixels(name))


def test_subsampled_channels_refused(tmp_path):
    # the bindings read them but cannot write them beside full-size channels: refuse up front.
    # The file: one 2x2-subsampled channel of the subsampled size under an explicit H x W data
    # window (OpenEXR 3.5 infers the window from the array when the header has none, and then
    # refuses the sampling; 3.3 took the window from the sampling)
    box = (np.array([0, 0], np.int32), np.array([W - 1, H - 1], np.int32))
    src = write_raw(tmp_path / "sub.exr", [(None, {"dataWindow": box, "displayWindow": box},
                                            {"C": OpenEXR.Channel("C", half((H // 2, W // 2)), 2, 2)})])
    on_disk = OpenEXR.File(str(src), separate_channels=True).channels()["C"]
    assert (on_disk.xSampling, on_disk.ySampling, on_disk.pixels.shape) == (2, 2, (H // 2, W // 2))
    for reader in (read_exr, read_header):
        with pytest.raises(BadInputError, match=r"sub.exr: subsampled channels .*C \(2x2\)"):
            reader(src)


# ---- headers ---------------------------------------------------------------------------------

def craft_attributes(path, attrs):
    """A file with attributes the bindings cannot write (double, rational, timecode, keycode,
    opaque): write string placeholders of the same byte length, then patch their type names."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION}
    patches = []
    for i, (name, kind, value) in enumerate(attrs):
        placeholder = (f"q{i}" + "_" * 64)[:len(name) + len(kind) - len("string")]
        header[placeholder] = "~" * len(value)
        patches.append((placeholder, name, kind, value))
    write_raw(path, [(None, header, {"R": half()})])
    data = bytearray(Path(path).read_bytes())
    for placeholder, name, kind, value in patches:
        old = placeholder.encode() + b"\0string\0" + struct.pack("<i", len(value)) + b"~" * len(value)
        new = name.encode() + b"\0" + kind.encode() + b"\0" + struct.pack("<i", len(value)) + value
        at = data.index(old)
        data[at:at + len(old)] = new
    Path(path).write_bytes(bytes(data))
    return path


def test_every_header_attribute_passes_through_typed(tmp_path):
    src = craft_attributes(tmp_path / "attrs.exr", [
        ("framesPerSecond", "rational", struct.pack("<iI", 24000, 1001)),
        ("exposureD", "double", struct.pack("<d", 1 / 3)),
        ("timeCode", "timecode", struct.pack("<II", 0x01020304, 0)),
        ("keyCode", "keycode", struct.pack("<7i", 1, 2, 3, 4, 5, 4, 64)),
        ("studioBlob", "studioType", b"\x01\x02\x03"),
        ("camPos", "v2d", struct.pack("<2d", 1 / 3, 2 / 3)),
    ])
    image = read_exr(src)
    assert image.parts[0].header["framesPerSecond"] == pytest.approx(24000 / 1001)
    out = round_trip(src, tmp_path)
    before, after = raw_headers(src)[0], raw_headers(out)[0]
    assert set(after) - set(before) == {"quieten"}
    for name, value in before.items():
        assert after[name] == value, name  # same type name and the same bytes


def test_custom_strings_and_blender_attributes_pass_through(tmp_path):
    src, _ = blender_like(tmp_path / "mp.exr")
    out = round_trip(src, tmp_path, settings={"radius": 2, "passes": ["ViewLayer.Combined"]},
                     extra_attributes={"quieten.note": "test run"})
    before, after = raw_headers(src), raw_headers(out)
    assert len(before) == len(after) == 5
    for b, a in zip(before, after):
        assert set(a) - set(b) == {"quieten", "quieten.note"}
        for name, value in b.items():
            assert a[name] == value, name
        assert a["quieten"][0] == "string"
    header = read_header(out).parts[0].header
    assert header["cryptomatte/f834d0a/manifest"].startswith('{"Cube"')
    assert '"version": "0.1.0"' in header["quieten"] and '"radius": 2' in header["quieten"]


def test_writing_leaves_the_image_header_as_read(tmp_path):
    src, _ = blender_like(tmp_path / "mp.exr")
    image = read_exr(src)
    write_exr_atomic(image, tmp_path / "a.exr", settings={"a": 1})
    assert "quieten" not in image.parts[0].header  # a second write starts from the input again


# ---- compressions ----------------------------------------------------------------------------

ALL_COMPRESSIONS = [c for c in OpenEXR.Compression.__members__.values()
                    if c != OpenEXR.NUM_COMPRESSION_METHODS]
DRIFTING = {OpenEXR.DWAA_COMPRESSION, OpenEXR.DWAB_COMPRESSION}


@pytest.mark.parametrize("compression", ALL_COMPRESSIONS, ids=lambda c: c.name)
def test_every_compression_passthrough(tmp_path, compression):
    # values in a sane range (lossy codecs read NaN/inf specially; those are tested with ZIP above)
    channels = {"R": (RNG.random((H, W)) * 4).astype(np.float16),
                "G": (RNG.random((H, W)) * 4).astype(np.float32),
                "B": (RNG.random((H, W)) * 4).astype(np.float16),
                "Z": (RNG.random((H, W)) * 100).astype(np.float32),
                "id": uint(), "diffuse.R": (RNG.random((H, W)) * 4).astype(np.float16)}
    src = write_raw(tmp_path / "in.exr", [(None, {"compression": compression}, channels)])
    image = read_exr(src)
    decoded = {n: image.parts[0].pixels(n).copy() for n in channels}
    image.set_pass("diffuse", np.full((1, H, W), 0.25, np.float32))
    out = write_exr_atomic(image, tmp_path / "out.exr")
    back = read_exr(out).parts[0]
    assert back.compression == compression
    written = back.pixels("diffuse.R").astype(np.float64)
    # the set pass was written: exactly, or within 1% where DWA's lossy DCT re-encodes it
    assert np.all(np.abs(written - 0.25) <= (0.0025 if compression in DRIFTING else 0))
    assert_bit_exact(back.pixels("id"), channels["id"])  # uint is lossless in every codec
    for name in ("R", "G", "B", "Z"):
        if compression in DRIFTING:
            continue
        # lossless codecs, and PXR24/B44/B44A whose re-encode is idempotent: bit-exact
        assert_bit_exact(back.pixels(name), decoded[name])
    if compression in DRIFTING:
        # DWA re-encodes R,G,B lossily: the drift is bounded by what the first encode lost
        # (measured ~0.5x of it); Z (no colour name) is stored losslessly and stays exact.
        assert_bit_exact(back.pixels("Z"), decoded["Z"])
        for name in ("R", "G", "B"):
            first = np.abs(decoded[name].astype(np.float64) - channels[name]).max()
            drift = np.abs(back.pixels(name).astype(np.float64) - decoded[name]).max()
            assert drift <= first
        lossless = read_exr(write_exr_atomic(read_exr(src), tmp_path / "zip.exr", lossless=True)).parts[0]
        assert lossless.compression == OpenEXR.ZIP_COMPRESSION
        for name in ("R", "G", "B", "Z", "diffuse.R"):
            assert_bit_exact(lossless.pixels(name), decoded[name])


# ---- atomic writes ---------------------------------------------------------------------------

def leftovers(folder):
    return [p.name for p in Path(folder).iterdir() if p.name.startswith(atomic.TEMP_PREFIX)]


@pytest.mark.parametrize("exc", [RuntimeError("disk full"), KeyboardInterrupt()])
def test_failed_write_keeps_old_file_and_no_temp(tmp_path, monkeypatch, exc):
    src, _ = blender_like(tmp_path / "in.exr")
    target = tmp_path / "out.exr"
    write_raw(target, [(None, {}, {"R": half()})])
    old = target.read_bytes()

    def half_written(image, filename):
        Path(filename).write_bytes(b"\x76\x2f\x31\x01" + b"\0" * 100)  # a truncated EXR
        raise exc

    monkeypatch.setattr(exr, "_write_file", half_written)
    with pytest.raises(OutputError if isinstance(exc, Exception) else KeyboardInterrupt):
        write_exr_atomic(read_exr(src), target)
    assert target.read_bytes() == old
    assert leftovers(tmp_path) == []
    new_target = tmp_path / "new.exr"
    with pytest.raises(OutputError if isinstance(exc, Exception) else KeyboardInterrupt):
        write_exr_atomic(read_exr(src), new_target)
    assert not new_target.exists() and leftovers(tmp_path) == []


def test_unwritable_folder_is_output_error(tmp_path):
    src, _ = blender_like(tmp_path / "in.exr")
    with pytest.raises(OutputError, match="missing-folder"):
        write_exr_atomic(read_exr(src), tmp_path / "missing-folder" / "out.exr")


def test_write_replaces_and_keeps_mode(tmp_path):
    src, _ = blender_like(tmp_path / "in.exr")
    target = tmp_path / "out.exr"
    write_raw(target, [(None, {}, {"R": half()})])
    os.chmod(target, 0o640)
    write_exr_atomic(read_exr(src), target)
    assert read_header(target).multipart and (target.stat().st_mode & 0o777) == 0o640


def test_killed_writer_leaves_old_or_new_file(tmp_path):
    # A real kill -9 in the middle of writes: the target is always a complete EXR.
    target = tmp_path / "out.exr"
    script = textwrap.dedent(f"""
        import sys, numpy as np, OpenEXR
        from quieten.exr import read_exr, write_exr_atomic
        OpenEXR.File({{"compression": OpenEXR.ZIP_COMPRESSION}},
                     {{"R": np.random.default_rng(0).random((1024, 1024), dtype=np.float32)}}
                     ).write({str(tmp_path / "big.exr")!r})
        image = read_exr({str(tmp_path / "big.exr")!r})
        print("ready", flush=True)
        while True:
            write_exr_atomic(image, {str(target)!r})
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"ready"
        deadline = time.monotonic() + 20
        while not target.exists() and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.15)  # somewhere in the middle of a later write
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    assert read_exr(target).get_pass("R").shape == (1, 1024, 1024)


# ---- headers only, sizes, errors ---------------------------------------------------------------

def test_read_header_has_types_and_no_pixels(tmp_path):
    src, _ = blender_like(tmp_path / "mp.exr")
    header = read_header(src)
    assert not header.has_pixels
    assert header.parts[0].channel_types["ViewLayer.Combined.R"] == OpenEXR.HALF
    assert header.parts[1].channel_types["ViewLayer.Vector.X"] == OpenEXR.FLOAT
    assert header.parts[4].channel_types["objid"] == OpenEXR.UINT
    assert header.locate("ViewLayer.Vector")[1][3] == "ViewLayer.Vector.W"
    assert header.data_window_shape("ViewLayer.Combined") == (H, W)


def test_different_sizes_refused(tmp_path):
    a = write_raw(tmp_path / "a.exr", [(None, {}, {"R": half(), "G": half(), "B": half()})])
    b = write_raw(tmp_path / "b.exr", [(None, {}, {c: half((H + 2, W)) for c in "RGB"})])
    shifted = write_raw(tmp_path / "c.exr", [(None, {"dataWindow": window(1, 0, W, H),
                                                      "displayWindow": window(0, 0, W + 1, H)},
                                              {c: half() for c in "RGB"})])
    require_same_size(read_header(a), read_header(a))
    with pytest.raises(BadInputError) as err:
        require_same_size(read_header(a), read_header(b))
    assert "a.exr" in str(err.value) and "b.exr" in str(err.value)
    assert f"{W}x{H}" in str(err.value) and f"{W}x{H + 2}" in str(err.value)
    with pytest.raises(BadInputError, match="data window"):  # same size, shifted window
        require_same_size(read_header(a), read_header(shifted))


def test_absent_pass_lists_passes(tmp_path):
    src, _ = blender_like(tmp_path / "mp.exr")
    with pytest.raises(BadInputError) as err:
        read_exr(src).get_pass("ViewLayer.Glossy Direct")
    message = str(err.value)
    assert str(src) in message and "'ViewLayer.Glossy Direct'" in message
    assert "'ViewLayer.Combined' (R,G,B,A)" in message and "'ViewLayer.Vector' (X,Y,Z,W)" in message
    assert "\n" not in message


@pytest.mark.parametrize("reader", [read_exr, read_header])
def test_missing_folder_and_not_exr(tmp_path, reader):
    with pytest.raises(BadInputError, match="no such file") as err:
        reader(tmp_path / "nope.0001.exr")
    assert "nope.0001.exr" in str(err.value)
    with pytest.raises(BadInputError, match="is a folder"):
        reader(tmp_path)
    text = tmp_path / "notes.exr"
    text.write_text("not an image")
    with pytest.raises(BadInputError, match="notes.exr: not an OpenEXR file"):
        reader(text)


@pytest.mark.parametrize("keep", [0.95, 0.6, 0.3, 0.05])
def test_truncated_exr(tmp_path, keep, capfd):
    src, _ = blender_like(tmp_path / "mp.exr")
    data = src.read_bytes()
    cut = tmp_path / "cut.exr"
    cut.write_bytes(data[:int(len(data) * keep)])
    with pytest.raises(BadInputError, match="cut.exr: corrupt") as err:
        read_exr(cut)
    assert "\n" not in str(err.value)
    # the library's own lines are filtered: the user sees only our one-line message
    printed = capfd.readouterr()
    assert "EXR_ERR" not in printed.err and "Warning" not in printed.out + printed.err


def test_other_output_survives_the_filter(tmp_path, capfd):
    src, _ = blender_like(tmp_path / "mp.exr")
    print("before", flush=True)
    read_exr(src)
    print("after", flush=True)
    assert capfd.readouterr().out == "before\nafter\n"


def test_corrupt_chunk(tmp_path):
    # EXR has no checksums: only damage that breaks decoding is detectable, so use a smooth
    # (compressible) image whose chunks are real zlib streams, not stored raw.
    ramp = np.add.outer(np.arange(64.0), np.arange(64.0)).astype(np.float32)
    src = write_raw(tmp_path / "in.exr", [(None, {"compression": OpenEXR.ZIP_COMPRESSION},
                                           {"R": ramp})])
    data = bytearray(src.read_bytes())
    data[len(data) // 2:len(data) // 2 + 64] = bytes(range(64))
    bad = tmp_path / "bad.exr"
    bad.write_bytes(bytes(data))
    with pytest.raises(BadInputError, match="bad.exr: corrupt"):
        read_exr(bad)


# ---- real renderer output ----------------------------------------------------------------------

def test_real_cycles_frame(shared_data, tmp_path):
    src = shared_data / "cycles" / "fast_object" / "noisy_016spp" / "fast_object.0001.exr"
    image = read_exr(src)
    assert len(image.parts) == 12
    assert image.get_pass("ViewLayer.Combined").shape == (4, 180, 320)
    assert image.locate("ViewLayer.Vector")[1] == [f"ViewLayer.Vector.{c}" for c in "XYZW"]
    assert image.get_pass("ViewLayer.Diffuse Direct").shape == (3, 180, 320)
    assert image.parts[image.locate("ViewLayer.Object Index")[0].index].channel_types[
        "ViewLayer.Object Index.X"] == OpenEXR.FLOAT
    combined = image.get_pass("ViewLayer.Combined")
    image.set_pass("ViewLayer.Combined", combined)  # a no-op denoise must be bit-exact too
    out = write_exr_atomic(image, tmp_path / "out.0001.exr", settings={"radius": 1})
    original, back = read_exr(src), read_exr(out)
    for a, b in zip(original.parts, back.parts):
        for name in a.channel_types:
            assert_bit_exact(a.pixels(name), b.pixels(name))
    for before, after in zip(raw_headers(src), raw_headers(out)):
        assert set(after) - set(before) == {"quieten"}
        assert all(after[k] == v for k, v in before.items())
    assert read_header(out).parts[0].header["BlenderMultiChannel"].startswith("Blender")
