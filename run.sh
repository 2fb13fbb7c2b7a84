#!/usr/bin/env bash
# One entry point that sets itself up: `./run.sh demo` runs the main job, `./run.sh test` the test suite.
# It creates .venv inside the checkout on first use (or when pyproject.toml changes) and installs the
# project with the pins measured on CPU machines (torch==2.13.0 on the same pip line as the rest, so pip
# never pulls a multi-GB CUDA build). pip byte-compiles what it installs: under PYTHONDONTWRITEBYTECODE=1
# (set on our machines) Python never caches what it compiles, so without pip's .pyc files every fresh
# process (test subprocesses, evaluation workers, torchrun ranks) recompiled the ~2 800 modules it
# imports: +16.7 s of CPU per process, measured here; pip's byte-compiling costs that once.
set -euo pipefail
cd "$(dirname "$0")"

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
EXTRAS=${EDAR_EXTRAS:-metaworld,sb3,lerobot,language,ray,test}
export MUJOCO_GL=${MUJOCO_GL:-egl}
export PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-$MUJOCO_GL}
export HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}
export TOKENIZERS_PARALLELISM=false

setup() {
  # Headless MuJoCo rendering needs Mesa's EGL; install it when the machine lacks it (Debian, as root).
  if ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1"; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      echo "[run.sh] installing Mesa EGL for headless rendering" >&2
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri >/dev/null
    else
      echo "[run.sh] libEGL not found: install Mesa EGL (Debian: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri) or set MUJOCO_GL=osmesa" >&2
    fi
  fi
  local stamp_want stamp_have=""
  stamp_want="$(sha256sum pyproject.toml | cut -d' ' -f1) $EXTRAS"
  [ -f .venv/.edar-stamp ] && stamp_have=$(cat .venv/.edar-stamp)
  if [ ! -x .venv/bin/python ] || [ "$stamp_want" != "$stamp_have" ]; then
    echo "[run.sh] setting up .venv (first run takes a few minutes)" >&2
    [ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q "torch==2.13.0" -e ".[${EXTRAS}]"
    echo "$stamp_want" > .venv/.edar-stamp
  fi
}

# LIBERO needs mujoco==3.3.7 and numpy<2, against the main environment's numpy 2: a second
# environment, .venv-libero, with the same stamp logic.
setup_libero() {
  local stamp_want stamp_have=""
  stamp_want="$(sha256sum pyproject.toml | cut -d' ' -f1) libero,test"
  [ -f .venv-libero/.edar-stamp ] && stamp_have=$(cat .venv-libero/.edar-stamp)
  if [ ! -x .venv-libero/bin/python ] || [ "$stamp_want" != "$stamp_have" ]; then
    echo "[run.sh] setting up .venv-libero (LIBERO and its assets: a few minutes)" >&2
    [ -x .venv-libero/bin/python ] || "$PYTHON" -m venv .venv-libero
    .venv-libero/bin/python -m pip install -q --upgrade pip
    .venv-libero/bin/python -m pip install -q "torch==2.13.0" -e ".[libero,test]"
    echo "$stamp_want" > .venv-libero/.edar-stamp
  fi
}

# The docs (docs/, Sphinx): the main environment plus the docs extra, stamped like setup()'s.
setup_docs() {
  setup
  local stamp_want stamp_have=""
  stamp_want="$(sha256sum pyproject.toml | cut -d' ' -f1) $EXTRAS,docs"
  [ -f .venv/.edar-docs-stamp ] && stamp_have=$(cat .venv/.edar-docs-stamp)
  if [ "$stamp_want" != "$stamp_have" ]; then
    echo "[run.sh] installing the docs extra into .venv" >&2
    .venv/bin/python -m pip install -q "torch==2.13.0" -e ".[${EXTRAS},docs]"
    echo "$stamp_want" > .venv/.edar-docs-stamp
  fi
}

# pytest-xdist workers for the test commands: EDAR_TEST_WORKERS, else one per core up to 4. GNU nproc
# answers OMP_NUM_THREADS when it is set, and the test commands set it to 1 before asking: without the
# env -u, every run had one worker and one of two cores idle.
test_workers() {
  if [ -n "${EDAR_TEST_WORKERS:-}" ]; then echo "$EDAR_TEST_WORKERS"; return; fi
  local n
  n=$(env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo 2)
  [ "$n" -gt 4 ] && n=4
  echo "$n"
}

cmd=${1:-}
[ $# -gt 0 ] && shift
case "$cmd" in
  demo)  setup; exec .venv/bin/edar-rl demo "$@" ;;
  # Tests start worker processes beside the main one: one OpenMP thread each keeps 2 cores from
  # being oversubscribed (spinning OpenMP threads made oversubscribed runs 20x slower here).
  # The suite runs single-threaded code almost throughout (in one process it took 25.6 min of wall
  # for 25.2 min of CPU on 2 cores), so one pytest-xdist worker per core (at most 4: each holds torch
  # and a simulator); `--dist loadfile` keeps a test file on one worker, so its module fixtures are
  # built once. `-n 0` runs it in one process.
  test)  setup; export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
         exec .venv/bin/python -m pytest -q -n "$(test_workers)" --dist loadfile "$@" ;;
  # The tests marked `libero` (real simulator) in .venv-libero; other args go to pytest.
  test-libero) setup_libero; export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
               exec .venv-libero/bin/python -m pytest -q -m libero -n "$(test_workers)" --dist loadfile "$@" ;;
  # The docs site into docs/_build/html, warnings as errors, the tutorials executed (toy sizes, ~2 min).
  docs)  setup_docs; export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
         rm -rf docs/_build docs/generated
         exec .venv/bin/python -m sphinx -W --keep-going -b html docs docs/_build/html "$@" ;;
  setup) setup ;;
  setup-libero) setup_libero ;;
  *) echo "usage: ./run.sh demo|test|test-libero|docs|setup|setup-libero [args...]" >&2; exit 2 ;;
esac
