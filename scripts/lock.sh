#!/usr/bin/env bash
# Re-resolve requirements/base.in into requirements/lock.txt (uses the project venv's pip).
set -euo pipefail
cd "$(dirname "$0")/.."
.venv/bin/python scripts/lock.py "$@"
