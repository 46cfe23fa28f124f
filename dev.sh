#!/usr/bin/env bash
# Set-up and entry points on a fresh machine that has only Python 3.11:
#   ./dev.sh serve   run the service on the committed default bundle
#   ./dev.sh test    run the test suite
#   ./dev.sh train   build the data sets and train the default bundle
# Everything goes into a project-local virtual environment, .venv/, made on first use.
set -euo pipefail
cd "$(dirname "$0")"

PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null || PYTHON=python3
VENV=.venv

setup() {
    if [ ! -x "$VENV/bin/python" ]; then
        "$PYTHON" -m venv "$VENV"
    fi
    local stamp="$VENV/.installed-$(sha256sum pyproject.toml | cut -c1-16)"
    if [ ! -f "$stamp" ]; then
        # torch first and pinned: this machine carries the CPU build of 2.13.0; any other
        # request would download a multi-GB CUDA build.
        "$VENV/bin/pip" install --quiet --upgrade pip
        "$VENV/bin/pip" install --quiet "torch==2.13.0"
        "$VENV/bin/pip" install --quiet -e ".[train,dev]"
        rm -f "$VENV"/.installed-*
        touch "$stamp"
    fi
}

# The tests run a real Prometheus server (tests/servers.py): its Debian package, when missing.
# Quietly and without prompts; only as root with apt-get (else those tests skip, or fail in CI).
test_tools() {
    command -v prometheus >/dev/null && return
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
        echo "note: prometheus is not installed (Debian: apt-get install prometheus)" >&2
        return
    fi
    echo "installing the Debian package prometheus for the tests" >&2
    { DEBIAN_FRONTEND=noninteractive apt-get update -qq &&
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
            prometheus >/dev/null; } || echo "warning: could not install prometheus" >&2
}

command=${1:-help}
shift || true
case "$command" in
    setup) setup ;;
    serve) setup; exec "$VENV/bin/python" -m service "$@" ;;
    test) setup; test_tools; exec "$VENV/bin/python" -m pytest "$@" ;;
    train)
        setup
        "$VENV/bin/python" -m model.data shapes --out data/shapes
        "$VENV/bin/python" -m model.data poses --shapes data/shapes --out data/poses
        exec "$VENV/bin/python" -m model.train --config configs/default.toml \
            --out checkpoints/default "$@" ;;
    *) sed -n '2,6p' "$0"; exit 2 ;;
esac
