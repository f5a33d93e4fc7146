#!/usr/bin/env bash
# Set up everything quieten needs on a bare Debian/Ubuntu machine, then run one job:
#   bash scripts/bootstrap.sh demo   # denoise the bundled synthetic demo shot end to end
#   bash scripts/bootstrap.sh test   # run the test suite
#   bash scripts/bootstrap.sh env    # only set up; prints how to activate the environment
# Idempotent: each step runs only when what it provides is missing.
# Environment: QUIETEN_VENV (default .venv in the checkout), QUIETEN_EXTRAS (default "test").
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$here"
job="${1:-demo}"; shift || true
venv="${QUIETEN_VENV:-$here/.venv}"
py="${PYTHON:-python3}"

say() { printf '[bootstrap] %s\n' "$*" >&2; }

# 1. A virtual environment (python3-venv may be missing on a bare Debian).
if [ ! -x "$venv/bin/python" ]; then
  if ! "$py" -m venv "$venv" 2>/dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      say "installing python3-venv"
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq python3-venv >/dev/null
      rm -rf "$venv"; "$py" -m venv "$venv"
    else
      say "cannot create a virtual environment with $py (install python3-venv)"; exit 1
    fi
  fi
  say "created virtual environment $venv"
fi
vpy="$venv/bin/python"

# 2. The package itself (not editable: tests then run against the installed wheel layout), at
#    the versions the suite last passed with (constraints.txt, scripts/refresh_constraints.py;
#    scripts/test_newest.sh tries the newest instead).
"$vpy" -m pip install -q --disable-pip-version-check --upgrade pip >/dev/null 2>&1 || true
say "installing quieten[${QUIETEN_EXTRAS:-test}] into $venv (versions of constraints.txt)"
"$vpy" -m pip install -q --disable-pip-version-check -c "$here/constraints.txt" ".[${QUIETEN_EXTRAS:-test}]" 2>&1 \
  | grep -v -e '^WARNING: Location' -e 'is ignored' >&2 || true
"$vpy" -c "import quieten" || { say "installing quieten failed"; exit 1; }

# 3. An OpenCL platform. Debian's PoCL (LLVM 15) measured ~23x faster than PyPI's
#    pocl-binary-distribution on this project's machines, so it is preferred when we are root.
has_opencl() { "$vpy" -c "import pyopencl as cl, sys; sys.exit(0 if any(p.get_devices() for p in cl.get_platforms()) else 1)" 2>/dev/null; }
if ! has_opencl; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "no OpenCL device: installing Debian's pocl-opencl-icd"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq pocl-opencl-icd ocl-icd-libopencl1 >/dev/null
  fi
fi
if ! has_opencl; then
  say "no OpenCL device: installing PyPI's pocl-binary-distribution (slower; no root or apt-get)"
  "$vpy" -m pip install -q --disable-pip-version-check pocl-binary-distribution >&2
  vendors="$("$vpy" -c "import sys, os; print(os.path.join(sys.prefix, 'etc', 'OpenCL', 'vendors'))")"
  [ -d "$vendors" ] && export OCL_ICD_VENDORS="$vendors"
fi
has_opencl || { say "still no OpenCL device after installing PoCL"; exit 1; }

# 4. For the test job: Oclgrind, the second OpenCL implementation tests/test_oclgrind.py checks
#    the kernels on (it skips without it). Debian's package; only as root with apt-get.
if [ "$job" = test ] && ! command -v oclgrind >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "installing Debian's oclgrind (tests/test_oclgrind.py)"
    { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq oclgrind >/dev/null; } \
      || say "could not install oclgrind: tests/test_oclgrind.py will skip"
  else
    say "oclgrind not installed and not root: tests/test_oclgrind.py will skip"
  fi
fi
# 4b. For the test job: Mesa's rusticl on llvmpipe, the third implementation (SPIR-V to NIR, the
#    compiler path of Mesa's GPU drivers; devices that flush denormals): tests/test_rusticl.py
#    (it skips without it). Debian's mesa-opencl-icd; rusticl lists llvmpipe only when
#    RUSTICL_ENABLE names it, which the test job sets.
if [ "$job" = test ]; then
  export RUSTICL_ENABLE="${RUSTICL_ENABLE:-llvmpipe}"
  if [ ! -e /etc/OpenCL/vendors/rusticl.icd ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      say "installing Debian's mesa-opencl-icd (rusticl, tests/test_rusticl.py)"
      { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-opencl-icd >/dev/null; } \
        || say "could not install mesa-opencl-icd: tests/test_rusticl.py will skip"
    else
      say "mesa-opencl-icd not installed and not root: tests/test_rusticl.py will skip"
    fi
  fi
fi
"$venv/bin/quieten" devices >&2

# 5. Headless Chromium for the browser test of `quieten report` (tests/test_report.py skips
#    without it): only as root with apt-get, for the test and env jobs (not demo), and not fatal.
if { [ "$job" = test ] || [ "$job" = env ]; } && ! command -v chromium >/dev/null && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  say "installing Debian's chromium (browser test of quieten report)"
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; } \
    || say "could not install chromium: the browser test will skip"
fi

case "$job" in
  demo) exec "$venv/bin/quieten" demo "$@" ;;
  # one worker per CPU, a file per worker: the suite's time is PoCL's kernel builds, one thread each
  test) exec "$vpy" -m pytest -q -rs -p no:cacheprovider -n auto --dist loadfile --durations=25 "$@" tests ;;
  env)  say "ready: source $venv/bin/activate" ;;
  *)    say "unknown job '$job' (demo, test or env)"; exit 2 ;;
esac
