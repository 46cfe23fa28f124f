#!/bin/bash
# podman with the settings that work on a machine without systemd, overlay mounts or cgroup
# delegation (a container, a CI runner): vfs storage, runc, cgroupfs. `run` and `build` also get
# explicit ulimits (the defaults podman derives there fail to start the container).
#   deploy/podman.sh images
#   deploy/podman.sh run -d --name dspp --network=host -e DSPP_PORT=8000 dspp-humans
#   deploy/podman.sh healthcheck run dspp     # no systemd: podman schedules no health checks
set -euo pipefail
p=(podman --storage-driver=vfs --runtime runc --cgroup-manager=cgroupfs)
case ${1:-} in
  run|build|create) cmd=$1; shift
    exec "${p[@]}" "$cmd" --ulimit nofile=20000:20000 --ulimit nproc=4096:4096 "$@" ;;
  *) exec "${p[@]}" "$@" ;;
esac
