#!/usr/bin/env python3
"""Rebuild the JSON that scripts/frontier.py reads from the figures docs/benchmarks.md records
(the "Quality per shot" tables of fast_object and dynamic_light, and the Presets sweep table),
for when the run's build/*.json is gone: to redraw docs/img/frontier.png after a change to the
plot without rerunning scripts/quality.py.

    python scripts/frontier_tables.py -o build/frontier_tables.json
    python scripts/frontier.py build/frontier_tables.json --png docs/img/frontier.png

The figures are as printed (relMSE and flicker to 5 decimals, seconds per frame to 3; the sweep
to 3 significant digits): the points move by under 0.5 % from the run's own JSON, invisible on
the log axes. The device line and the sweep frames are the ones the tables state.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ("fast_object", "dynamic_light")
LABELS = {"noisy input": "noisy", "plain temporal mean (window, along motion)": "mean",
          "quieten stage 3 alone (spatial off)": "stage3",
          "quieten stage 4 alone (aligned window, no blend)": "stage4",
          "quieten full pipeline (defaults)": "quieten",
          "quieten + OIDN finish (--finish oidn)": "quieten+oidn",
          "OIDN 2.5 high, per frame": "oidn"}


def _number(cell: str) -> float:
    m = re.search(r"[-+]?\d*\.?\d+(?:e[-+]?\d+)?", cell.replace("*", ""))
    if not m:
        raise ValueError(f"no number in {cell!r}")
    return float(m.group(0))


def shot_table(text: str, shot: str) -> dict:
    m = re.search(rf"^#### {shot} \((\d+)x(\d+), frames[^\n]*\n\n(\|.*?)\n\n", text, re.S | re.M)
    if not m:
        raise SystemExit(f"docs/benchmarks.md: no quality table for {shot}")
    w, h = int(m.group(1)), int(m.group(2))
    rows = [r.strip().strip("|").split("|") for r in m.group(3).splitlines()[2:]]
    methods = {}
    for cells in rows:
        cells = [c.strip() for c in cells]
        name = cells[0].replace("**", "")
        key = LABELS.get(name) or (f"preset:{name.split()[-1]}" if name.startswith("quieten preset")
                                   else None)
        if key is None:
            continue
        methods[key] = {"seconds": _number(cells[6]), "device": cells[7],
                        "metrics": {"relmse": _number(cells[1]), "flicker": _number(cells[5])}}
    return {"size": [h, w], "methods": methods}


def sweep_table(text: str) -> tuple[dict, str]:
    m = re.search(r"Cycles shots, frames (\d+)\.\.(\d+).*?\n(\| r \| K \|.*?)\n\n", text, re.S)
    if not m:
        raise SystemExit("docs/benchmarks.md: no Presets sweep table")
    sweep = {s: {} for s in SHOTS}
    for line in m.group(3).splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        tag = f"r{cells[0]}_K{cells[1]}_nearest"
        for shot, cell in zip(SHOTS, cells[3:5]):
            relmse, flicker, sec = (_number(v) for v in cell.split("/"))
            sweep[shot][tag] = {"seconds": sec, "relmse": relmse, "flicker": flicker}
    return sweep, f"{m.group(1)}-{m.group(2)}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--docs", type=Path, default=ROOT / "docs" / "benchmarks.md")
    ap.add_argument("-o", "--output", type=Path, required=True)
    a = ap.parse_args(argv)
    text = a.docs.read_text()
    sweep, frames = sweep_table(text)
    dev = re.search(r"\| PoCL CPU (\d+) CU \|", text)
    report = {"device": f"PoCL CPU {dev.group(1)} CU" if dev else "",
              "shots": {s: shot_table(text, s) for s in SHOTS}, "sweep": sweep,
              "sweep_frames": frames, "source": f"{a.docs.name} tables (as printed)"}
    a.output.parent.mkdir(parents=True, exist_ok=True)
    a.output.write_text(json.dumps(report, indent=1))
    print(f"wrote {a.output}: " + ", ".join(f"{s} {len(report['shots'][s]['methods'])} methods"
                                           for s in SHOTS) + f", sweep frames {frames}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
