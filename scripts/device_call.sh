#!/usr/bin/env bash
# Wrapper for one device call: runs a device script with its files in a scratch folder and
# keeps $OUT within what the device tool sends back (at most 8 files): a tarball of the whole
# scratch folder, refreshed every TAR_EVERY seconds while the script runs (so a call stopped
# at its limit still returns what was done), plus the summaries.
#   bash scripts/device_call.sh LIMIT_S bash scripts/device_patched.sh
#   bash scripts/device_call.sh 540 bash scripts/device_ab.sh scripts/patches/a.patch
# LIMIT_S: the inner script's time limit [s]; keep it under the call's timeout_s (and under
# the device time left after the machine's start). Files: $OUT/all.tar.gz, $OUT/stdout.txt,
# and the scratch folder's summary.txt / ab_summary.txt (and san/summary.txt) when present.
set -uo pipefail
[ $# -ge 2 ] || { echo "usage: device_call.sh LIMIT_S COMMAND [ARGS ...]"; exit 2; }
limit=$1
shift
OUT=${OUT:?OUT must name the folder the device tool sends back}
scratch=$(mktemp -d /tmp/device_call.XXXXXX)
# The scratch folder as $OUT/all.tar.gz, replaced whole (never a half-written tarball).
snapshot() { tar -czf "$OUT/partial.tgz" -C "$scratch" . 2> /dev/null && mv "$OUT/partial.tgz" "$OUT/all.tar.gz"; }
(while sleep "${TAR_EVERY:-15}"; do snapshot; done) &
tarloop=$!
OUT=$scratch timeout "$limit" "$@" > "$scratch/stdout.txt" 2>&1
rc=$?
kill "$tarloop" 2> /dev/null
wait "$tarloop" 2> /dev/null
snapshot
cp "$scratch/stdout.txt" "$OUT/"
for f in summary.txt ab_summary.txt; do
    [ -f "$scratch/$f" ] && cp "$scratch/$f" "$OUT/$f" && cat "$scratch/$f"
done
[ -f "$scratch/san/summary.txt" ] && mkdir -p "$OUT/san" && cp "$scratch/san/summary.txt" "$OUT/san/"
echo "device_call: rc=$rc (124: stopped at $limit s)"
exit "$rc"
