"""`quieten farm` on a real Dask LocalCluster of two worker processes (skipped without Dask)."""
import shutil
import subprocess
import sys

import OpenEXR
import pytest

from quieten import errors, synthetic
from quieten.errors import BadInputError
from quieten.farm import frames_text, run_farm, split_chunks
from quieten.frames import FramePattern
from quieten.shot.run import denoise
from quieten.settings import Settings


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("farm")
    s = synthetic.make_shot(32, 24, 6, camera="pan", spp=8, seed=11)
    return s.write(d, "f.####.exr", layout="simple", reference=False, truth=False)["noisy"]


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    # the configuration the brief asks for: separate processes, one thread each, so every
    # worker opens its own OpenCL context in its own process
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as c:
        yield c


def _pixels(path):
    """Every channel of every part, as raw bytes: the whole image, not just the denoised pass."""
    f = OpenEXR.File(str(path), separate_channels=True)
    return {(i, name): ch.pixels.tobytes() for i, p in enumerate(f.parts)
            for name, ch in p.channels.items()}


def test_chunks_cover_the_frames_and_round_trip_as_specs():
    from quieten.frames import parse_frames
    frames = list(range(1001, 1012))
    chunks = split_chunks(frames, 4)
    assert chunks == [[1001, 1002, 1003, 1004], [1005, 1006, 1007, 1008], [1009, 1010, 1011]]
    # a stepped shot stays stepped: the spec the worker gets parses back to the same frames
    stepped = split_chunks(list(range(1, 20, 2)), 3)
    assert [parse_frames(frames_text(c)) for c in stepped] == stepped
    with pytest.raises(BadInputError, match="chunk-size"):
        split_chunks(frames, 0)


def test_missing_dask_is_a_clear_bad_input_error(shot, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(BadInputError, match=r"pip install quieten\[farm\]"):
        run_farm(Settings(input=str(shot), output=str(tmp_path / "o.####.exr")), 2)


def test_farm_output_equals_single_process_run_bit_for_bit(shot, cluster, tmp_path, device):
    common = dict(input=str(shot), ident="Pref", motion="motion", radius=2)
    single = tmp_path / "single" / "o.####.exr"
    denoise(Settings(output=str(single), **common), device=device)
    farmed = tmp_path / "farm" / "o.####.exr"
    res = run_farm(Settings(output=str(farmed), **common), chunk_size=2,
                   scheduler=cluster.scheduler_address)
    assert res.ok and res.exit_code == errors.EXIT_OK and res.workers == 2
    assert [c.frames for c in res.chunks] == [[1, 2], [3, 4], [5, 6]]
    assert res.written == [1, 2, 3, 4, 5, 6] and all(c.attempts == 1 for c in res.chunks)
    # same device kind in every process (PoCL here): chunking and the farm change nothing, so
    # the bound is exact equality of every channel's bytes
    for f in range(1, 7):
        a, b = _pixels(FramePattern(single).path(f)), _pixels(FramePattern(farmed).path(f))
        assert a.keys() == b.keys() and a == b, f"frame {f} differs between farm and single run"
    # rerun with skip-existing: every chunk succeeds without writing anything
    again = run_farm(Settings(output=str(farmed), skip_existing=True, **common), chunk_size=2,
                     scheduler=cluster.scheduler_address)
    assert again.ok and again.written == [] and again.skipped == [1, 2, 3, 4, 5, 6]


@pytest.fixture()
def broken_shot(shot, tmp_path):
    """The shot with frame 6 truncated to half its size (a render killed mid-write)."""
    d = tmp_path / "broken"
    d.mkdir()
    for f in range(1, 7):
        shutil.copy(FramePattern(shot).path(f), d / f"f.{f:04d}.exr")
    bad = d / "f.0006.exr"
    data = bad.read_bytes()
    bad.write_bytes(data[:len(data) // 2])
    return d / "f.####.exr"


def test_a_failing_chunk_is_reported_with_its_frames_and_the_others_complete(
        broken_shot, cluster, tmp_path):
    out = tmp_path / "o.####.exr"
    # radius 1: only chunk 5-6 reads frame 6 (chunk 3-4 reads 2..5 as its context)
    res = run_farm(Settings(input=str(broken_shot), output=str(out), radius=1), chunk_size=2,
                   scheduler=cluster.scheduler_address, retries=1)
    assert not res.ok and res.exit_code == errors.EXIT_BAD_INPUT
    ok = {c.spec: c for c in res.chunks if c.ok}
    assert set(ok) == {"1-2", "3-4"} and res.written == [1, 2, 3, 4]
    (failed,) = res.failed
    assert failed.frames == [5, 6] and failed.spec == "5-6"
    assert failed.exit_code == errors.EXIT_BAD_INPUT and "f.0006.exr" in failed.error
    assert failed.attempts == 2  # the first try and one retry
    assert 6 not in failed.written
    assert sorted(FramePattern(out).existing_frames()) == [1, 2, 3, 4] + failed.written


def test_cli_exit_status_and_chunk_lines_with_its_own_local_cluster(broken_shot, tmp_path):
    pytest.importorskip("distributed")
    out = tmp_path / "cli" / "o.####.exr"
    run = subprocess.run([sys.executable, "-m", "quieten.farm", str(broken_shot), "-o", str(out),
                          "--radius", "1", "--chunk-size", "2", "--workers", "2",
                          "--retries", "0"], capture_output=True, text=True,
                         timeout=600)  # a hang guard: two workers' first builds, loaded CI
    assert run.returncode == errors.EXIT_BAD_INPUT, run.stderr
    err = run.stderr
    assert "on 2 worker(s) (local cluster)" in err
    for spec in ("1-2", "3-4"):
        assert f"frames {spec} started" in err and f"frames {spec} finished in" in err
    assert "chunk 3/3 frames 5-6 FAILED (exit 2) after 1 attempt(s)" in err
    assert "failed chunk 3/3: frames 5-6, exit 2" in err and "f.0006.exr" in err
    assert "frame 4 written" in err  # the workers' per-frame lines reach the farm's log
