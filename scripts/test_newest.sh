#!/usr/bin/env bash
# The test suite on the newest versions of every dependency (non-blocking: not run by CI, whose
# installs follow constraints.txt): a fresh virtual environment, `pip install --upgrade` of
# quieten[test] without constraints, the versions that differ from constraints.txt, then the suite.
#   bash scripts/test_newest.sh [pytest args ...]   # e.g. tests/test_exr.py to try one file
# Environment: QUIETEN_NEWEST_VENV (default: a temporary folder, removed afterwards), PYTHON.
# Exit status: pytest's. When it passes, `"$QUIETEN_NEWEST_VENV"/bin/python
# scripts/refresh_constraints.py` moves constraints.txt to these versions.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
py="${PYTHON:-python3}"
venv="${QUIETEN_NEWEST_VENV:-}"
if [ -z "$venv" ]; then
  venv="$(mktemp -d)/venv"
  trap 'rm -rf "$(dirname "$venv")"' EXIT
fi
say() { printf '[test_newest] %s\n' "$*" >&2; }
[ -x "$venv/bin/python" ] || "$py" -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null
say "installing the newest quieten[test] dependencies into $venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check --upgrade --upgrade-strategy eager ".[test]" 2>&1 \
  | grep -v -e '^WARNING: Location' -e 'is ignored' >&2 || true
"$venv/bin/python" -c "import quieten" || { say "installing quieten[test] failed"; exit 1; }
say "versions that differ from constraints.txt (constraints.txt < newest):"
"$venv/bin/python" - "$here/constraints.txt" <<'PY' >&2
import re, sys
from importlib import metadata
norm = lambda n: re.sub(r"[-_.]+", "-", n).lower()
pinned = dict(l.strip().split("==") for l in open(sys.argv[1]) if "==" in l and not l.startswith("#"))
have = {norm(d.metadata["Name"]): d.version for d in metadata.distributions()}
diff = [f"  {n}: {v} < {have[norm(n)]}" for n, v in sorted(pinned.items())
        if norm(n) in have and have[norm(n)] != v]
print("\n".join(diff) if diff else "  none")
PY
export RUSTICL_ENABLE="${RUSTICL_ENABLE:-llvmpipe}"
if [ $# -eq 0 ]; then set -- tests; fi
exec "$venv/bin/python" -m pytest -q -rs -p no:cacheprovider --durations=25 "$@"
