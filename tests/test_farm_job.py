"""``quieten farm-job``: the job files of Deadline, OpenCue and Tractor (docs/farm.md).

What is asserted and why: each file is parsed in its own syntax (Deadline's key=value job and
plugin info, OpenCue's job spec with xml.etree, Tractor's .alf run by tclsh with Job, Task and
RemoteCmd defined to print what they are given); the tasks each manager would make (Deadline:
Frames in ChunkSize runs, <STARTFRAME>/<ENDFRAME> substituted; OpenCue: the layer's range in
chunks, #FRAME_START#/#FRAME_END#; Tractor: its tasks' commands) hold every frame of the shot
exactly once; each task's dependencies (Deadline: the render job's frames a+start..b+end;
OpenCue: its FRAME_ON_FRAME list; Tractor: the whole render job) cover the r frames beyond each
end of the task; and the tasks' commands, run here one after the other, write the bytes of one
whole-shot run (the farm contract), for each manager. A Cycles-layout synthetic shot (7 frames,
40x24, no layout flags: recognised), radius 2, chunks of 3.
"""
import shlex
import shutil
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from quieten import synthetic
from quieten.cli import main
from quieten.frames import FramePattern, parse_frames

FRAMES, R, CHUNK = 7, 2, 3


@pytest.fixture(scope="module")
def shot(tmp_path_factory, device):
    tmp = tmp_path_factory.mktemp("farm_job")
    s = synthetic.make_shot(40, 24, FRAMES, camera="pan", spp=4, seed=11)
    paths = s.write(tmp / "in", "s.####.exr", layout="cycles", reference=False, truth=False)
    whole = tmp / "whole" / "s.####.exr"
    assert main(["denoise", str(paths["noisy"]), "-o", str(whole), "--radius", str(R)]) == 0
    return tmp, Path(paths["noisy"]), whole


def _write(tmp, inp, out, manager, *extra):
    jobs = tmp / f"jobs_{manager}"
    rc = main(["farm-job", str(inp), "-o", str(out), "--radius", str(R), "--chunk-size",
               str(CHUNK), "--manager", manager, "--render-job", "render42", "--render-layer",
               "beauty", "--job-dir", str(jobs), "--executable", "/opt/q/bin/quieten", *extra])
    assert rc == 0
    return jobs


def _keyvalue(path):
    out = {}
    for line in path.read_text().splitlines():
        key, eq, value = line.partition("=")
        assert eq and key.strip() == key and key not in out, line
        out[key] = value
    return out


def _chunks(frames, size):
    return [frames[i:i + size] for i in range(0, len(frames), size)]


def _deadline(jobs):
    info = _keyvalue(next(jobs.glob("*.job_info.txt")))
    plugin = _keyvalue(next(jobs.glob("*.plugin_info.txt")))
    assert info["Plugin"] == "CommandLine" and plugin["Executable"] == "/opt/q/bin/quieten"
    assert info["JobDependencies"] == "render42" and info["IsFrameDependent"] == "true"
    start, end = int(info["FrameDependencyOffsetStart"]), int(info["FrameDependencyOffsetEnd"])
    tasks = []
    for c in _chunks(parse_frames(info["Frames"]), int(info["ChunkSize"])):
        args = plugin["Arguments"].replace("<STARTFRAME>", str(c[0])).replace("<ENDFRAME>", str(c[-1]))
        tasks.append((c, shlex.split(args), set(range(c[0] + start, c[-1] + end + 1))))
    return tasks


def _opencue(jobs):
    root = ET.parse(next(jobs.glob("*.cue.xml"))).getroot()
    layer = root.find("job/layers/layer")
    deps = {}
    for d in root.findall("depends/depend"):
        assert d.get("type") == "FRAME_ON_FRAME" and d.findtext("onjob") == "render42"
        assert d.findtext("onlayer") == "beauty" and d.findtext("deplayer") == layer.get("name")
        deps.setdefault(int(d.findtext("depframe")), set()).add(int(d.findtext("onframe")))
    tasks = []
    for c in _chunks(parse_frames(layer.findtext("range")), int(layer.findtext("chunk"))):
        cmd = layer.findtext("cmd").replace("#FRAME_START#", str(c[0])).replace("#FRAME_END#", str(c[-1]))
        tasks.append((c, shlex.split(cmd)[1:], deps.get(c[0], set())))
    return tasks


TCL = r"""
proc Job {args} {
    array set o $args
    puts "JOB\x1f$o(-title)\x1f[expr {[info exists o(-afterjids)] ? $o(-afterjids) : {}}]"
    uplevel #0 $o(-subtasks)
}
proc Task {args} {
    array set o $args
    puts "TASK\x1f$o(-title)"
    uplevel #0 $o(-cmds)
}
proc RemoteCmd {cmd args} { puts "CMD\x1f[join $cmd \x1f]" }
source [lindex $argv 0]
"""


def _tractor(jobs, tmp):
    tclsh = shutil.which("tclsh")
    if tclsh is None:
        pytest.skip("no tclsh (Debian: apt-get install tcl)")
    script = tmp / "read_alf.tcl"
    script.write_text(TCL)
    run = subprocess.run([tclsh, str(script), str(next(jobs.glob("*.alf")))], capture_output=True,
                         text=True, timeout=30)
    assert run.returncode == 0, run.stderr
    lines = [ln.split("\x1f") for ln in run.stdout.splitlines()]
    assert lines[0][0] == "JOB" and lines[0][2] == "render42"  # waits for the whole render job
    tasks = []
    for kind, *rest in lines[1:]:
        if kind == "CMD":
            assert rest[0] == "/opt/q/bin/quieten"
            spec = rest[rest.index("--frames") + 1]
            tasks.append((parse_frames(spec), rest[1:], set(range(1, FRAMES + 1))))
    assert sum(1 for ln in lines if ln[0] == "TASK") == len(tasks)
    return tasks


@pytest.mark.parametrize("manager", ["deadline", "opencue", "tractor"])
def test_job_files_parse_cover_the_shot_and_run_as_one_whole_shot_run(shot, manager):
    tmp, inp, whole = shot
    out = tmp / f"out_{manager}" / "s.####.exr"
    jobs = _write(tmp, inp, out, manager)
    tasks = {"deadline": _deadline, "opencue": _opencue,
             "tractor": lambda j: _tractor(j, tmp)}[manager](jobs)
    frames = [f for c, _, _ in tasks for f in c]
    assert sorted(frames) == list(range(1, FRAMES + 1)) and len(set(frames)) == len(frames)
    for c, args, deps in tasks:  # the renders of r frames beyond each end come first
        window = {g for g in range(c[0] - R, c[-1] + R + 1) if 1 <= g <= FRAMES}
        assert window <= deps, (c, sorted(deps))
        assert args[0] == "denoise" and args[-1] == "--skip-existing"
        assert str(inp) in args and str(out) in args
    for _, args, _ in tasks:
        assert main(args) == 0
    for f in range(1, FRAMES + 1):
        assert FramePattern(out).path(f).read_bytes() == FramePattern(whole).path(f).read_bytes(), f


def test_passed_on_flags_quoting_and_bad_input(shot, capsys):
    """Typed denoise flags reach the task (names with spaces quoted in each syntax); farm-job's
    own options, --frames and --skip-existing do not; --overwrite-input is refused."""
    from quieten import farm_job
    tmp, inp, _ = shot
    out = tmp / "q" / "s.####.exr"
    args = farm_job.passed_on(["farm-job", str(inp), "-o", "rel/x.####.exr", "--pass",
                               "ViewLayer.Combined", "--frames", "2-5", "--skip-existing",
                               "--manager=tractor", "--chunk-size", "2", "--radius", "1"], str(inp))
    assert args == [str(inp), "-o", str(Path("rel/x.####.exr").resolve()), "--pass",
                    "ViewLayer.Combined", "--radius", "1"]
    assert shlex.split(farm_job.command_line(["a b", 'c"d', "e"])) == ["a b", 'c"d', "e"]
    for word in ("plain", "two words", "un{balanced", "$x [y]", "a\\b"):
        tcl = subprocess.run(["tclsh"], input=f"puts [lindex [list {farm_job.tcl_word(word)}] 0]",
                             capture_output=True, text=True)
        assert tcl.stdout.rstrip("\n") == word, (word, farm_job.tcl_word(word))
    jobs = _write(tmp, inp, out, "deadline", "--frames", "2-6")
    info = _keyvalue(next(jobs.glob("*.job_info.txt")))
    assert info["Frames"] == "2-6" and info["ChunkSize"] == str(CHUNK)
    capsys.readouterr()
    assert main(["farm-job", str(inp), "-o", str(out), "--manager", "deadline",
                 "--overwrite-input"]) == 2
    assert "--overwrite-input" in capsys.readouterr().err
    assert main(["farm-job", str(inp), "-o", str(out), "--manager", "deadline",
                 "--frames", "5-12"]) == 2
    assert "not a frame of the shot range" in capsys.readouterr().err
    assert main(["farm-job", str(inp), "-o", str(out), "--manager", "slurm"]) == 2
