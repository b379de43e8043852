#!/usr/bin/env bash
# One command to set up a fresh machine: virtualenv, pinned dependencies, demo data.
set -euo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python3.11}"
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install --quiet "pip==26.3"
# constraints.txt pins every transitive dependency (torch 2.13.0 is the CPU wheel).
.venv/bin/python -m pip install --quiet -c constraints.txt -e ".[dev]"
.venv/bin/dreamctl data fetch-demo
# The prior server's web page: three.js (+ the headless-browser test driver) from the npm registry,
# pinned by services/prior/web/package-lock.json. Needs Node.js/npm; without them the page says so.
if command -v npm > /dev/null; then
  npm ci --prefix services/prior/web --no-audit --no-fund --loglevel=error
else
  echo "npm not found: the prior web page will have no 3D view (install Node.js, rerun this script)" >&2
fi
echo "dreamctl installed in .venv; activate with: source .venv/bin/activate"
