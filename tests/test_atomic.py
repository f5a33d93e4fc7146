"""One atomic writer (quieten.atomic) for frames, review pages and config files: one temp-name
scheme and one lock (flock, held by the writer until the rename), which the farm contract's
cleanup (remove_stale_temp) reads for all three."""
import fcntl
import os
import stat

import pytest

from quieten import atomic, config, exr, report, synthetic
from quieten.errors import OutputError


def _writers(tmp_path):
    """Each of the three writers, as a function of its target path."""
    shot = synthetic.make_shot(8, 6, 1, seed=1)
    src = shot.write(tmp_path / "src", reference=False, truth=False)["noisy"]
    image = exr.read_exr(str(src).replace("####", "0001"))
    return {"frame": lambda p: exr.write_exr_atomic(image, p),
            "report": lambda p: report.write_text_atomic(p, "<html></html>\n"),
            "config": lambda p: config.write_config(p, "[input]\n", overwrite=True)}


@pytest.mark.parametrize("kind", ["frame", "report", "config"])
def test_temp_is_locked_by_its_writer_and_a_failed_rename_leaves_nothing(tmp_path, monkeypatch,
                                                                        kind):
    write = _writers(tmp_path)[kind]
    target = tmp_path / "out" / f"t.{kind}"
    target.parent.mkdir()
    seen = []

    def refuse(src, dst):
        seen.append(os.path.basename(src))
        # at the rename the writer still holds the lock: a cleanup cannot take it, nor delete
        assert not atomic.remove_stale_temp(target.parent, seen[0], target.name, 0.0)
        fd = os.open(src, os.O_RDWR)
        try:
            with pytest.raises(BlockingIOError):
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        finally:
            os.close(fd)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", refuse)
    with pytest.raises(OutputError, match="cannot write"):
        write(target)
    (temp,) = seen
    assert temp.startswith(atomic.temp_prefix(target.name))
    assert f".{atomic.host_name()}.{atomic.TEMP_LOCKED}." in temp and str(os.getpid()) not in temp
    assert os.listdir(target.parent) == []   # the temp is removed, no target appears


@pytest.mark.parametrize("kind", ["frame", "report", "config"])
def test_written_whole_with_the_umask_mode(tmp_path, kind):
    target = tmp_path / f"t.{kind}"
    _writers(tmp_path)[kind](target)
    assert target.stat().st_size > 0
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~atomic.umask()
    assert not [n for n in os.listdir(tmp_path) if n.startswith(atomic.TEMP_PREFIX)]


def test_a_dead_writers_config_temp_is_removed_a_live_ones_kept(tmp_path):
    # a temp nobody holds the lock of (its writer is gone) goes; a locked one stays, whatever
    # its age; a temp of another target is not this cleanup's
    dead = atomic.temp_prefix("shot.toml") + "abc"
    live = atomic.temp_prefix("shot.toml") + "def"
    (tmp_path / dead).write_text("")
    (tmp_path / live).write_text("")
    fd = os.open(tmp_path / live, os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        assert not atomic.remove_stale_temp(tmp_path, dead, "other.toml", 0.0)
        assert atomic.remove_stale_temp(tmp_path, dead, "shot.toml", 3600.0)
        assert not atomic.remove_stale_temp(tmp_path, live, "shot.toml", 0.0)
    finally:
        os.close(fd)
    assert not (tmp_path / dead).exists() and (tmp_path / live).exists()
