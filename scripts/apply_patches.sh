#!/usr/bin/env bash
# Applies the patch files given, in order (patch -p1), to this tree: prints "applied P" for
# each, or "patch FAILED: P" with patch's output and exits 1. patch's output for the applied
# ones goes to PATCH_LOG (default: none). Used by device_next.sh (before it collects the test
# ids) and device_patched.sh.
#   bash scripts/apply_patches.sh scripts/patches/a.patch scripts/patches/b.patch
set -uo pipefail
cd "$(dirname "$0")/.."
log=${PATCH_LOG:-/dev/null}
for p in "$@"; do
    if out=$(patch -p1 --no-backup-if-mismatch < "$p" 2>&1); then
        echo "$out" >> "$log"
        echo "applied $p"
    else
        echo "patch FAILED: $p"
        echo "$out"
        exit 1
    fi
done
