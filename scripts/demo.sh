#!/usr/bin/env bash
# Installs dgfusion (reusing an existing environment) and runs the end-to-end demo.
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# shellcheck source=bootstrap.sh
. "$repo/scripts/bootstrap.sh"
cd "$repo"
dgfusion demo --out "${1:-demo_out}"
