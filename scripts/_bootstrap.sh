# Sourced by scripts/test, scripts/demo and the other launchers: make sure
# .venv exists and holds this project with the extra named in $1 ("test",
# "report" or empty), reinstalling only when pyproject.toml has changed.
# Leaves VENV_PY pointing at the venv's python.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
EXTRA="${1:-}"
PY="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    echo "bootstrap: creating .venv with $($PY --version)" >&2
    "$PY" -m venv .venv
fi
VENV_PY="$ROOT/.venv/bin/python"
STAMP=".venv/.installed-${EXTRA:-core}"
WANT="$(sha256sum pyproject.toml | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    echo "bootstrap: installing formation-gcs${EXTRA:+[$EXTRA]} into .venv" >&2
    "$VENV_PY" -m pip install --quiet --upgrade pip
    "$VENV_PY" -m pip install --quiet -e ".${EXTRA:+[$EXTRA]}"
    echo "$WANT" > "$STAMP"
fi
export PATH="$ROOT/.venv/bin:$PATH"
