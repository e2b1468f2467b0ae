#!/usr/bin/env bash
# Installs dgfusion (reusing an existing environment) and runs every test: cargo test, then pytest.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=bootstrap.sh
. "$repo/scripts/bootstrap.sh"
cd "$repo"
cargo test --workspace --release
python -m pytest -q "$@"
