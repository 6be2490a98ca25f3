#!/usr/bin/env bash
# Set up owdl_mesh in ./.venv on a fresh machine: a virtual environment, PyTorch (the CPU
# build unless the machine has an NVIDIA driver), then the package with its test extras.
# Idempotent: a second run only installs what is missing.
#
#   OWDL_PYTHON=python3.12 bash setup.sh     # pick the interpreter
#   OWDL_TORCH_SPEC='torch==2.13.0' ...      # override the torch requirement
#   OWDL_TORCH_INDEX=<url> ...               # e.g. PyTorch's own CPU wheel index elsewhere
set -euo pipefail
cd "$(dirname "$0")"
PY=${OWDL_PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check)
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
    if command -v nvidia-smi >/dev/null 2>&1; then
        spec=${OWDL_TORCH_SPEC:-'torch>=2.3,<2.15'}
    else
        # A CPU-only machine: 2.13.0's CPU build (in pip's find-links on our machines).
        spec=${OWDL_TORCH_SPEC:-'torch==2.13.0'}
    fi
    if [ -n "${OWDL_TORCH_INDEX:-}" ]; then
        "${PIP[@]}" install -q "$spec" --index-url "$OWDL_TORCH_INDEX"
    else
        "${PIP[@]}" install -q "$spec"
    fi
fi
"${PIP[@]}" install -q -e '.[test]'
# Prometheus (Debian's package) for the monitoring tests: a real server scrapes live peers
# there, and promtool checks examples/monitoring. Installed where this runs as root with apt
# (CI); elsewhere those tests skip and say why. OWDL_NO_PROMETHEUS=1 leaves it out.
if ! command -v prometheus >/dev/null 2>&1 && [ -z "${OWDL_NO_PROMETHEUS:-}" ] \
        && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq >/dev/null
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends prometheus >/dev/null
    # the package starts its own daemon where an init system runs; ours start their own
    if command -v systemctl >/dev/null 2>&1 && systemctl is-active --quiet prometheus 2>/dev/null; then
        systemctl stop prometheus || true
    fi
fi
.venv/bin/owdl --version
