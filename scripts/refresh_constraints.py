"""Write constraints.txt: the exact version of every package quieten's test extras pull in, as
installed in the environment the suite last passed in (the bootstrap installs with ``pip -c``).

    .venv/bin/python scripts/refresh_constraints.py [--extras test] [--check]

Run it with the interpreter of that environment, after the suite passed there. The closure is
walked from quieten's own requirements (importlib.metadata, no network), so packages installed
by hand beside it stay out. ``--check``: exit 1 when constraints.txt differs (nothing written).
``pip install quieten`` stays unpinned: setup.cfg keeps lower bounds only.
"""
from __future__ import annotations

import argparse
import re
import sys
from importlib import metadata
from pathlib import Path

from packaging.markers import default_environment
from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "constraints.txt"
HEADER = ("# Exact versions the test suite last passed with (scripts/refresh_constraints.py; "
          "scripts/bootstrap.sh installs with pip -c).\n"
          "# Not install requirements: setup.cfg keeps lower bounds. Newest versions: "
          "scripts/test_newest.sh.\n")


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def closure(root: str, extras: set[str]) -> dict[str, str]:
    """{distribution name as installed: version} for ``root[extras]`` and everything it needs."""
    env = default_environment()
    todo, seen, out = [(root, frozenset(extras))], set(), {}
    while todo:
        name, ex = todo.pop()
        if (_norm(name), ex) in seen:
            continue
        seen.add((_norm(name), ex))
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            continue   # an optional dependency not installed: nothing to pin
        if _norm(name) != _norm(root):
            out[dist.metadata["Name"]] = dist.version
        for text in dist.requires or []:
            req = Requirement(text)
            if req.marker and not any(req.marker.evaluate({**env, "extra": e}) for e in (ex or {""})):
                continue
            todo.append((req.name, frozenset(req.extras)))
    return out


def render(pins: dict[str, str]) -> str:
    return HEADER + "".join(f"{n}=={v}\n" for n, v in sorted(pins.items(), key=lambda kv: _norm(kv[0])))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--extras", default="test", help="comma list of quieten's extras (default test)")
    ap.add_argument("--check", action="store_true", help="exit 1 if constraints.txt would change")
    a = ap.parse_args(argv)
    pins = closure("quieten", {e for e in a.extras.split(",") if e})
    if not pins:
        print("quieten is not installed in this environment", file=sys.stderr)
        return 2
    text = render(pins)
    if a.check:
        same = OUT.is_file() and OUT.read_text() == text
        print("constraints.txt is current" if same else "constraints.txt differs from this environment")
        return 0 if same else 1
    OUT.write_text(text)
    print(f"wrote {OUT} ({len(pins)} packages)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
