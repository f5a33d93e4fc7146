"""The device peak benchmark (scripts/peak.py, run as a user runs it) reports positive, finite
rates for every kernel it measures (a smoke test: speed itself is never asserted in a test)."""
import json
import math
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "peak.py"


def test_quick_peak_reports_every_rate(tmp_path):
    out = tmp_path / "peak.json"
    run = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--repeat", "1",
                          "--mem-mib", "16", "--json", str(out)], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr
    res = json.loads(out.read_text())
    flat = {}

    def walk(prefix, obj):
        if isinstance(obj, dict):
            for k, v in obj.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        elif isinstance(obj, (int, float)) and not isinstance(obj, bool):
            flat[prefix] = float(obj)
    walk("", res)
    rates = {k: v for k, v in flat.items() if k.endswith(".median")
             and any(u in k.lower() for u in ("gflop", "gexp", "gb"))}
    # each of the three limits the stage benchmarks divide by is measured
    for unit in ("gflop", "gexp", "gb"):
        assert any(unit in k.lower() for k in rates), f"no {unit} rate in {sorted(rates)}"
    assert all(math.isfinite(v) and v > 0 for v in rates.values()), rates
    assert "GFLOP" in run.stdout or "gflop" in run.stdout.lower()
