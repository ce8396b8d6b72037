#!/usr/bin/env bash
# Writes tests/golden/ again from the current estimator: run it when a change
# to what the bridge sends is intended, and commit the diff with the reason.
set -euo pipefail
cd "$(dirname "$0")/.."
MAGBRIDGE_BLESS=1 cargo test --release --test it golden -- --nocapture
