#!/usr/bin/env bash
# Run .ci/run on a fresh clone of a commit, the way CI does, then delete the clone.
# The clone's CUDA venv alone is about 5.5 GB, and CI may share this disk: leftover
# clones once filled it and made CI fail in nvcc with "No space left on device".
#
#   scripts/ci_dry_run.sh [COMMIT]      (default HEAD; log in $CI_LOG [/tmp/ci_dry_run.log])
#
# Prints the build check's verdict and pytest's summary line; exits with .ci/run's status.
set -uo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
sha=$(git -C "$repo" rev-parse "${1:-HEAD}")  # resolved once: HEAD may move meanwhile
log=${CI_LOG:-/tmp/ci_dry_run.log}
clone=$(mktemp -d /tmp/ci_dry_run.XXXXXX)
trap 'rm -rf "$clone"' EXIT

git clone -q "$repo" "$clone"
git -C "$clone" checkout -q "$sha"
start=$(date +%s)
(cd "$clone" && bash .ci/run) >"$log" 2>&1
rc=$?
grep -a "build_cuda_check:" "$log" || true
grep -aE "(passed|failed|error).* in [0-9.]+s" "$log" | tail -1 || true
echo "ci_dry_run: ${sha:0:7} exit $rc after" \
  "$(( $(date +%s) - start )) s (log $log)"
exit $rc
