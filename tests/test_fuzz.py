"""Fuzzing the inputs a farm hands quieten: EXR files, option strings, frame ranges.

Bounded (max_examples, no deadline) so the file stays well under 40 s. The rule each time:
BadInputError (the one-line user error, exit 2) or a valid result, never another exception,
a crash of the bindings or a hang.
"""
import struct

import numpy as np
import OpenEXR
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from quieten import exr
from quieten.errors import BadInputError
from quieten.frames import parse_frames

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))

CHANNEL_NAMES = st.sampled_from(["R", "G", "B", "A", "Z", "Pref.R", "Pref.G", "motion.X",
                                 "motion.Y", "id", "diffuse.R", "a.b.c", "Y", "RY", "x" * 40])
DTYPES = st.sampled_from([np.float16, np.float32, np.uint32])
COMPRESSIONS = st.sampled_from([OpenEXR.NO_COMPRESSION, OpenEXR.ZIP_COMPRESSION,
                                OpenEXR.PIZ_COMPRESSION, OpenEXR.RLE_COMPRESSION,
                                OpenEXR.ZIPS_COMPRESSION])


def _write(path, names, dtype, h, w, compression, seed):
    rng = np.random.default_rng(seed)
    chans = {n: (rng.random((h, w)) * 100).astype(dtype) for n in names}
    OpenEXR.File({"compression": compression, "type": OpenEXR.scanlineimage}, chans).write(str(path))


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _read_or_bad_input(path):
    try:
        img = exr.read_exr(path)
    except BadInputError:
        return None
    # a file that reads must also serve the calls the pipeline makes
    for layer in img.layers():
        img.get_pass(layer)
    return img


@FUZZ
@given(names=st.lists(CHANNEL_NAMES, min_size=1, max_size=6, unique=True), dtype=DTYPES,
       h=st.integers(1, 9), w=st.integers(1, 9), compression=COMPRESSIONS,
       seed=st.integers(0, 2 ** 16))
def test_reader_on_valid_random_files(fuzz_dir, names, dtype, h, w, compression, seed):
    path = fuzz_dir / "valid.exr"
    _write(path, names, dtype, h, w, compression, seed)
    img = exr.read_exr(path)
    assert img.shape == (h, w)
    assert sorted(img.parts[0].channel_types) == sorted(names)


@FUZZ
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)),
                                                max_size=8),
       compression=COMPRESSIONS, seed=st.integers(0, 2 ** 16))
def test_reader_on_corrupted_bytes(fuzz_dir, cut, flips, compression, seed):
    path = fuzz_dir / "corrupt.exr"
    _write(path, ["R", "G", "B", "Pref.R"], np.float16, 6, 7, compression, seed)
    data = bytearray(path.read_bytes())
    for where, value in flips:
        data[min(int(where * len(data)), len(data) - 1)] = value
    data = data[: max(int(cut * len(data)), 0)] if cut < 0.999 else data
    path.write_bytes(bytes(data))
    _read_or_bad_input(path)


@FUZZ
@given(attr_name=st.binary(min_size=0, max_size=12), attr_type=st.binary(min_size=0, max_size=10),
       size=st.integers(-2 ** 31, 2 ** 31 - 1), payload=st.binary(max_size=40))
def test_reader_on_random_header_attributes(fuzz_dir, attr_name, attr_type, size, payload):
    # a valid file with a random attribute spliced in right after the magic and version
    path = fuzz_dir / "header.exr"
    _write(path, ["R"], np.float32, 2, 2, OpenEXR.NO_COMPRESSION, 0)
    data = path.read_bytes()
    spliced = (data[:8] + attr_name.replace(b"\0", b"") + b"\0" + attr_type.replace(b"\0", b"")
               + b"\0" + struct.pack("<i", size) + payload + data[8:])
    path.write_bytes(spliced)
    _read_or_bad_input(path)
    try:
        exr.read_header(path)
    except BadInputError:
        pass


OPTION = st.one_of(
    st.sampled_from(["--radius", "--window", "--alpha", "--beta", "--id-threshold", "--read",
                     "--blur-mode", "--mu", "--stats", "--id-mode", "--motion-convention",
                     "--zero-motion", "--max-memory", "--max-device-memory", "--frames", "--pass", "--id", "--motion",
                     "--no-spatial", "--skip-existing", "--overwrite-input", "-o"]),
    st.text(alphabet="-0123456789.eExabcnNiIfF#%$ ", max_size=8))


@FUZZ
@given(tokens=st.lists(OPTION, max_size=8))
def test_cli_parser_and_settings(tokens):
    from quieten import cli
    try:  # the path main() takes: parse, the typed flags over the defaults, validate
        ns = cli.parse(["denoise", "in.####.exr", "-o", "out.####.exr", *tokens])
        s = cli.denoise_settings(ns)
    except BadInputError:
        return
    except SystemExit as exc:  # only --help/--version exit; neither is generated here
        raise AssertionError(f"argparse exited ({exc.code}) on {tokens}") from None
    # what validated is in range
    assert 0 <= s.radius and s.window % 2 == 1 and 0.0 <= s.alpha <= 1.0 and s.beta >= 0


@FUZZ
@given(spec=st.text(alphabet="0123456789-x,:@ #", max_size=14))
def test_parse_frames(spec):
    try:
        frames = parse_frames(spec)
    except BadInputError:
        return
    assert all(isinstance(f, int) for f in frames)


@FUZZ
@given(n=st.integers(-10 ** 6, 10 ** 6), m=st.integers(0, 200), step=st.integers(1, 50))
def test_parse_frames_ranges_match_python(n, m, step):
    assert parse_frames(f"{n}-{n + m}x{step}") == list(range(n, n + m + 1, step))
