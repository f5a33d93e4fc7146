"""A command's own peak resident memory, for the tests that bound it.

ru_maxrss from os.wait4 of a child forked from pytest is at least pytest's resident size at the
fork (Linux keeps the pre-exec high-water mark across exec), so a late test in a long session
measured pytest, not the child. A small fresh launcher process spawns the command and reports
its grandchild's ru_maxrss instead."""
import os
import subprocess
import sys
import tempfile

_LAUNCHER = (
    "import os, subprocess, sys\n"
    "p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL)\n"
    "_, st, ru = os.wait4(p.pid, 0)\n"
    "print(ru.ru_maxrss * 1024, flush=True)\n"
    "sys.exit(os.waitstatus_to_exitcode(st) & 255)\n")


def peak_run(args: list[str], timeout: float = 600) -> tuple[int, int, str]:
    """(exit status, peak RSS bytes, stderr) of ``python -m quieten ARGS``."""
    with tempfile.TemporaryFile() as err:
        p = subprocess.run([sys.executable, "-c", _LAUNCHER, sys.executable, "-m", "quieten",
                            *args], stdout=subprocess.PIPE, stderr=err, timeout=timeout)
        err.seek(0)
        text = err.read().decode("utf-8", "replace")
    return p.returncode, int(p.stdout.split()[-1]), text
