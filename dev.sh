#!/usr/bin/env bash
# One entry point for newcomers and CI: creates .venv when it is missing, installs the
# project with its dev extras (CPU torch from the pinned wheel unless a torch is already
# there), then runs a subcommand. Re-runs skip the install while pyproject.toml and this
# script are unchanged.
#   ./dev.sh demo [ARGS]   runs `eprecon demo` on the embedded default scene
#   ./dev.sh test [ARGS]   lint + the test suite (ARGS go to pytest), one worker process
#                          per core (pytest-xdist; EPRECON_TEST_WORKERS=0 runs it in one)
#   ./dev.sh ARGS          any `eprecon` subcommand
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")"
venv=${EPRECON_VENV:-.venv}
python=${PYTHON:-python3}
stamp="$venv/.eprecon-install-stamp"
want=$(cat pyproject.toml dev.sh | sha256sum | cut -c1-16)

if [[ ! -x "$venv/bin/python" ]]; then
  echo "dev.sh: creating $venv" >&2
  "$python" -m venv "$venv"
fi
if [[ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ]]; then
  echo "dev.sh: installing eprecon and its dependencies into $venv" >&2
  "$venv/bin/python" -m pip install --quiet --upgrade pip
  # An unpinned torch would pull a multi-GB CUDA build; 2.13.0 is the CPU wheel on this
  # kind of machine. A torch already in the venv (e.g. a CUDA build) is kept.
  if ! "$venv/bin/python" -c "import torch" >/dev/null 2>&1; then
    "$venv/bin/python" -m pip install --quiet "torch==${EPRECON_TORCH_VERSION:-2.13.0}"
  fi
  "$venv/bin/python" -m pip install --quiet -e ".[dev]"
  echo "$want" > "$stamp"
fi

cmd=${1:-help}
[[ $# -gt 0 ]] && shift
case "$cmd" in
  test)
    "$venv/bin/ruff" check .
    # Tests use one torch thread each (tests/conftest.py), so one worker per core; a
    # module's tests stay in one worker, where its fixtures are built once.
    exec "$venv/bin/python" -m pytest -q -n "${EPRECON_TEST_WORKERS:-auto}" --dist loadfile "$@"
    ;;
  help|-h|--help) exec "$venv/bin/eprecon" --help ;;
  *) exec "$venv/bin/eprecon" "$cmd" "$@" ;;
esac
