#!/usr/bin/env bash
# Keep targets/teachers.json current: the teachers alive in FLEET that announce --metrics.
# Usage: refresh-targets.sh FLEET [zenoh flags of `owdl peers`, e.g. -e tcp/10.0.0.1:7447]
# Writes atomically (Prometheus may read the file at any moment); every 30 s until stopped.
set -euo pipefail
cd "$(dirname "$0")"
fleet=$1; shift
owdl=${OWDL:-owdl}
while true; do
    if "$owdl" peers --fleet "$fleet" --format prometheus-sd "$@" > targets/.teachers.json.tmp; then
        mv targets/.teachers.json.tmp targets/teachers.json
    fi
    sleep "${OWDL_REFRESH_S:-30}"
done
