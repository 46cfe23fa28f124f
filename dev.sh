#!/usr/bin/env bash
# Set-up and entry points on a fresh machine that has only Python 3.11:
#   ./dev.sh serve   run the service on the committed default bundle
#   ./dev.sh test    run the test suite: the default tier, offline (`./dev.sh test -m slow`: the
#                    slow tier, which needs the tools of `./dev.sh test-tools`)
#   ./dev.sh test-tools  install what the slow tier runs (Debian packages, npm packages; root)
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

# What the slow tier runs, installed once, quietly and without prompts (the default tier needs
# none of it and reaches no network): a real Prometheus server and promtool
# (tests/servers.py), Chromium for the browser tests (tests/browser.py), Node.js and npm for
# the Khronos glTF validator and three.js, which go into .cache/ (the pins are in
# tests/gltf_validator.py and tests/browser.py).
# command:Debian package(s) (npm may come with a nodejs of another origin: only a missing
# command is installed)
APT_TOOLS=(prometheus:prometheus promtool:prometheus chromium:chromium npm:"nodejs npm")
# --- the image test (issue 15, item 1): podman builds the Dockerfile on a bookworm base made
# by mmdebstrap, run by runc ---
APT_TOOLS+=(podman:podman mmdebstrap:mmdebstrap runc:runc)

test_tools() {
    local missing=() tool
    for tool in "${APT_TOOLS[@]}"; do
        command -v "${tool%%:*}" >/dev/null || missing+=(${tool#*:})
    done
    if [ ${#missing[@]} -gt 0 ]; then
        if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null; then
            echo "error: needs root and apt-get to install: ${missing[*]}" >&2
            return 1
        fi
        echo "installing Debian packages for the slow tests: ${missing[*]}" >&2
        DEBIAN_FRONTEND=noninteractive apt-get update -qq
        # with the recommended packages: podman's recipe (deploy/build-image.sh) was only
        # shown to work with them
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
            $(printf '%s\n' "${missing[@]}" | sort -u) >/dev/null
    fi
    # npm packages into .cache/ (the tests' own install functions, with their pinned versions)
    "$VENV/bin/python" -c 'import sys; sys.path[:0] = ["tests"]
import browser, gltf_validator
print(gltf_validator.validator_module()); print(browser.three_modules())'
}

command=${1:-help}
shift || true
case "$command" in
    setup) setup ;;
    serve) setup; exec "$VENV/bin/python" -m service "$@" ;;
    test) setup; exec "$VENV/bin/python" -m pytest "$@" ;;
    test-tools) setup; test_tools ;;
    train)
        setup
        "$VENV/bin/python" -m model.data shapes --count 16000 --children --out data/shapes
        "$VENV/bin/python" -m model.data poses --shapes data/shapes --out data/poses
        exec "$VENV/bin/python" -m model.train --config configs/default.toml \
            --out checkpoints/default "$@" ;;
    *) sed -n '2,9p' "$0"; exit 2 ;;
esac
