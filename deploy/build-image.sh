#!/bin/bash
# Build the service image without a Docker engine: podman on a Debian bookworm base made by
# mmdebstrap (no registry needed), pip inside the build using this machine's pip settings.
#
#   apt-get install -y podman runc mmdebstrap        # Debian/Ubuntu; run as root
#   deploy/build-image.sh [TAG]                      # default localhost/dspp-humans:latest
#   deploy/podman.sh run -d --network=host -e DSPP_PORT=8000 dspp-humans
#
# With Docker, `docker build -t dspp-humans .` does the same on python:3.11-slim.
#
# What this machine needs that a Docker host does not (podman 4.3, Debian 12, no systemd, no
# overlay mounts): vfs storage, the runc runtime, cgroupfs and explicit ulimits (see deploy/podman.sh);
# the HEALTHCHECK only survives in the docker image format (--format docker; OCI drops it).
#
# The image is labelled with a digest of what the build copies (dspp.source); when the tag already
# holds an image of the same sources, nothing is built (FORCE=1 builds anyway).
#
# Environment: BASE_IMAGE (skip mmdebstrap and build on this image, e.g. python:3.11-slim-bookworm
# from a registry), TORCH_INDEX_URL (default: the index pip already uses, so that a local wheel in
# find-links is found; set https://download.pytorch.org/whl/cpu where pip has no torch wheel).
# Prints the build time and the image size on the last two lines.
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
tag=${1:-localhost/dspp-humans:latest}
P="$root/deploy/podman.sh"
start=$(date +%s)

# What the build context holds after .dockerignore: the Dockerfile, the project and the bundle.
source=$(cd "$root" && find Dockerfile .dockerignore pyproject.toml README.md LICENSE model service \
    checkpoints/default -type f ! -name '*.pyc' ! -path '*/__pycache__/*' -print0 | sort -z \
  | xargs -0 sha256sum | sha256sum | cut -c1-16)
old_id=$($P image inspect --format '{{.Id}}' "$tag" 2>/dev/null || true)
if [ -n "$old_id" ] && [ -z "${FORCE:-}" ] && [ "$($P image inspect \
    --format '{{index .Labels "dspp.source"}}' "$tag")" = "$source" ]; then
  echo "$tag is up to date (sources $source)"
  echo "image size bytes: $($P image inspect --format '{{.Size}}' "$tag")"
  exit 0
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

# The base: Debian bookworm's python3.11 (the Python of python:3.11-slim-bookworm), made once and
# kept in podman's storage (about 2 minutes).
base=${BASE_IMAGE:-localhost/bookworm-python:3.11}
if [ -z "${BASE_IMAGE:-}" ] && ! $P image exists "$base"; then
  mmdebstrap --variant=minbase --include=ca-certificates,python3,python3-venv \
    bookworm "$work/root.tar"
  $P import "$work/root.tar" "$base"
  rm -f "$work/root.tar"
fi

# pip inside the build sees this machine's index, find-links folder, constraints and CA bundle:
# the folders are mounted read-only at the same paths and named in one /etc/pip.conf.
pyexe=${PYTHON:-$(command -v python3)}
conf() { "$pyexe" -m pip config list 2>/dev/null \
  | sed -n "s/^\(global\|:env:\)\.$1='\(.*\)'$/\2/p" | head -1; }
mounts=(-v "$work/pip.conf:/etc/pip.conf:ro")
echo '[global]' > "$work/pip.conf"
mount_path() { [ -e "$1" ] && mounts+=(-v "$1:$1:ro"); return 0; }
links=$(conf find-links); constraint=$(conf constraint); cert=$(conf cert)
index=$(conf index-url); extra=$(conf extra-index-url)
if [ -n "$links" ]; then mount_path "$links"; echo "find-links = $links" >> "$work/pip.conf"; fi
if [ -n "$constraint" ]; then
  mount_path "$constraint"; echo "constraint = $constraint" >> "$work/pip.conf"
fi
if [ -n "$cert" ]; then
  mounts+=(-v "$cert:/etc/host-ca.crt:ro"); echo "cert = /etc/host-ca.crt" >> "$work/pip.conf"
fi
[ -n "$index" ] && echo "index-url = $index" >> "$work/pip.conf"
if [ -n "$extra" ]; then
  # A local file:// index links to its files one level up (../../files/NAME): mount its parent.
  for url in $extra; do
    case $url in file://*) mount_path "$(dirname "${url#file://}")" ;; esac
  done
  echo "extra-index-url = $extra" >> "$work/pip.conf"
fi
# The Dockerfile installs torch with --index-url TORCH_INDEX_URL (PyPI's default torch wheel is the
# CUDA build); where find-links holds the CPU wheel, the index pip uses anyway will do.
torch_index=${TORCH_INDEX_URL:-${index:-https://pypi.org/simple}}

# The build context is the working tree, filtered by .dockerignore, as with docker build.
# --layers=false: one container per stage instead of an image per instruction. On vfs every
# layer is a full copy of the file system: with layers this build took 915 s here (over half of
# it removing the intermediate containers afterwards) and left 23 GB of storage behind.
$P build --format docker --layers=false --network=host "${mounts[@]}" \
  --build-arg BASE_IMAGE="$base" --build-arg TORCH_INDEX_URL="$torch_index" \
  --label dspp.source="$source" -t "$tag" "$root"
new_id=$($P image inspect --format '{{.Id}}' "$tag")
if [ -n "$old_id" ] && [ "$old_id" != "$new_id" ]; then
  $P rmi "$old_id" >/dev/null 2>&1 || true  # the image this one replaces, unless in use
fi

echo "build seconds: $(( $(date +%s) - start ))"
echo "image size bytes: $($P image inspect --format '{{.Size}}' "$tag")"
