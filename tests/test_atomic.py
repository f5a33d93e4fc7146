"""One atomic writer (quieten.atomic) for frames, review pages and config files: one temp-name
scheme, which the farm contract's cleanup (temp_owner, temp_is_stale) reads for all three."""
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
def test_temp_names_its_writer_and_a_failed_rename_leaves_nothing(tmp_path, monkeypatch, kind):
    write = _writers(tmp_path)[kind]
    target = tmp_path / "out" / f"t.{kind}"
    target.parent.mkdir()
    seen = []

    def refuse(src, dst):
        seen.append(os.path.basename(src))
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic.os, "replace", refuse)
    with pytest.raises(OutputError, match="cannot write"):
        write(target)
    (temp,) = seen
    assert atomic.temp_owner(temp, target.name) == (atomic.host_name(), os.getpid())
    assert os.listdir(target.parent) == []   # the temp is removed, no target appears


@pytest.mark.parametrize("kind", ["frame", "report", "config"])
def test_written_whole_with_the_umask_mode(tmp_path, kind):
    target = tmp_path / f"t.{kind}"
    _writers(tmp_path)[kind](target)
    assert target.stat().st_size > 0
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~atomic.umask()
    assert not [n for n in os.listdir(tmp_path) if n.startswith(atomic.TEMP_PREFIX)]


def test_a_dead_writers_config_temp_is_stale(tmp_path):
    dead = 2 ** 22 + 12345  # above the default pid_max: no such process
    entry = f"{atomic.TEMP_PREFIX}shot.toml.{atomic.host_name()}.{dead}.abc"
    (tmp_path / entry).write_text("")
    assert atomic.temp_is_stale(tmp_path, entry, "shot.toml", 3600.0)
    assert not atomic.temp_is_stale(tmp_path, entry, "other.toml", 3600.0)
