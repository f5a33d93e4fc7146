"""Frame patterns (tokens, padding, disk scans) and frame range parsing."""
import os

import pytest

from quieten.errors import BadInputError
from quieten.frames import FramePattern, coinciding, parse_frames


@pytest.mark.parametrize("spec, frames", [
    ("1001-1005", [1001, 1002, 1003, 1004, 1005]),
    ("1001-1010x2", [1001, 1003, 1005, 1007, 1009]),
    ("1,5,9", [1, 5, 9]),
    ("1-3,20,30-40x5", [1, 2, 3, 20, 30, 35, 40]),
    ("9,1,5,5", [1, 5, 9]),            # sorted and unique
    ("5-1", [1, 2, 3, 4, 5]),           # a descending range gives the same frames
    ("-3--1", [-3, -2, -1]),            # negative frames
    ("1-10y3", [2, 3, 5, 6, 8, 9]),     # fileseq's "the frames x3 skips"
    ("1-5:2", [1, 2, 3, 4, 5]),         # staggered order, then sorted
    (" 1, 5 ", [1, 5]),
    (7, [7]),
])
def test_parse_frames(spec, frames):
    assert parse_frames(spec) == frames


@pytest.mark.parametrize("spec", ["", "  ", "abc", "1-", "1-10x0", "1-10x-2", "1.5", "1-3,x",
                                  "0-5000000"])
def test_parse_frames_bad(spec):
    with pytest.raises(BadInputError, match="frame range"):
        parse_frames(spec)


@pytest.mark.parametrize("pattern, frame, name", [
    ("shot.####.exr", 7, "shot.0007.exr"),
    ("shot.####.exr", 12345, "shot.12345.exr"),   # wider numbers are not cut
    ("shot.####.exr", -1, "shot.-001.exr"),       # printf %04d semantics
    ("shot.#.exr", 7, "shot.0007.exr"),           # lone '#' = 4 (fileseq default / RV)
    ("shot.##.exr", 7, "shot.07.exr"),            # runs: one digit per '#'
    ("shot.######.exr", 7, "shot.000007.exr"),
    ("shot.@.exr", 7, "shot.7.exr"),
    ("shot.@@@.exr", 7, "shot.007.exr"),
    ("shot.%04d.exr", 7, "shot.0007.exr"),
    ("shot.%d.exr", 7, "shot.7.exr"),
    ("shot.$F4.exr", 7, "shot.0007.exr"),
    ("shot.$F.exr", 7, "shot.7.exr"),
    ("shot_####_v2.exr", 7, "shot_0007_v2.exr"),  # token not before the extension
    ("shot.####", 7, "shot.0007"),
])
def test_pattern_path(pattern, frame, name):
    assert FramePattern(pattern).path(frame).name == name


def test_pattern_with_spaces_and_folder_tokens(tmp_path):
    # '@' in a folder name is literal; only the file name carries the token.
    folder = tmp_path / "shot A" / "nas@2"
    pattern = FramePattern(folder / "my beauty.####.exr")
    assert pattern.path(1001) == folder / "my beauty.1001.exr"


@pytest.mark.parametrize("pattern", ["beauty.exr", "a.####.####.exr", "a.%04d.$F4.exr"])
def test_pattern_bad(pattern):
    with pytest.raises(BadInputError, match="frame"):
        FramePattern(pattern)


def test_existing_frames(tmp_path):
    folder = tmp_path / "renders with space"
    folder.mkdir()
    for name in ["s.1001.exr", "s.1003.exr", "s.0999.exr", "s.10000.exr",
                 "s.01002.exr",        # other padding: path() would never name it
                 "s.1004.exr.tmp", "t.1005.exr", "s.abcd.exr"]:
        (folder / name).write_bytes(b"")
    pattern = FramePattern(folder / "s.####.exr")
    assert pattern.existing_frames() == [999, 1001, 1003, 10000]
    assert FramePattern(tmp_path / "missing" / "s.####.exr").existing_frames() == []


def test_existing_frames_unpadded(tmp_path):
    for frame in (1, 10, 100):
        (tmp_path / f"s.{frame}.exr").write_bytes(b"")
    (tmp_path / "s.010.exr").write_bytes(b"")
    assert FramePattern(tmp_path / "s.@.exr").existing_frames() == [1, 10, 100]


def test_coinciding_compares_files_not_spellings(tmp_path):
    (tmp_path / "a").mkdir()
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "a")
    base = FramePattern(tmp_path / "a" / "s.####.exr")
    reads = {f: base.path(f) for f in (1, 1001)}

    def hits(pattern, frames=(1, 1001)):
        return coinciding(reads, {f: FramePattern(pattern).path(f) for f in frames})
    assert hits(tmp_path / "a" / "s.%04d.exr") == [(1, 1), (1001, 1001)]   # other token
    assert hits(link / "s.$F4.exr") == [(1, 1), (1001, 1001)]               # symlinked folder
    assert hits(tmp_path / "a" / ".." / "a" / "s.####.exr") == [(1, 1), (1001, 1001)]
    assert hits(tmp_path / "a" / "s.%d.exr") == [(1001, 1001)]   # 1 digit: only from 1000 up
    assert hits(tmp_path / "a" / "s.###.exr") == [(1001, 1001)]  # other padding, likewise
    assert hits(tmp_path / "a" / "t.####.exr") == []
    assert hits(tmp_path / "s.####.exr") == []
    base.path(1).write_bytes(b"x")  # a hard link under another name: the same file
    os.link(base.path(1), tmp_path / "h.0007.exr")
    assert hits(tmp_path / "h.####.exr", (7,)) == [(7, 1)]
    (tmp_path / "l.0008.exr").symlink_to(base.path(1001))  # a symlinked file, its target absent
    assert hits(tmp_path / "l.####.exr", (8,)) == [(8, 1001)]
