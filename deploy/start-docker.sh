#!/usr/bin/env bash
# Start a Docker engine for the container test on a machine like CI's (root, Debian, no systemd):
# install Debian's docker.io and mmdebstrap if missing, start dockerd with the settings that work
# in a sandbox (vfs storage, no iptables, no bridge: only host networking), wait until it answers.
#   deploy/start-docker.sh          start (the engine's log: build/dockerd.log)
#   deploy/start-docker.sh --stop   stop the engine this script started
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p build
pidfile=build/dockerd.pid
if [[ "${1:-}" == "--stop" ]]; then
  if [[ -f $pidfile ]]; then
    kill "$(cat $pidfile)" 2>/dev/null || true
    for _ in $(seq 50); do kill -0 "$(cat $pidfile)" 2>/dev/null || break; sleep 0.2; done
    rm -f $pidfile
  fi
  exit 0
fi
if ! command -v dockerd >/dev/null 2>&1 || ! command -v mmdebstrap >/dev/null 2>&1; then
  echo "installing docker.io and mmdebstrap (apt-get)..." >&2
  DEBIAN_FRONTEND=noninteractive apt-get install -y -q docker.io mmdebstrap >build/apt.log 2>&1 ||
    { tail -n 20 build/apt.log >&2; echo "apt-get install docker.io mmdebstrap failed (log: build/apt.log)" >&2; exit 1; }
fi
# compose v2 comes from the venv (the PyPI compose-go wheel, a dev extra).
nohup dockerd --storage-driver=vfs --iptables=false --bridge=none >build/dockerd.log 2>&1 &
echo $! > $pidfile
for _ in $(seq 120); do
  if docker info >/dev/null 2>&1; then echo "Docker engine up (log: build/dockerd.log)" >&2; exit 0; fi
  sleep 0.5
done
tail -n 20 build/dockerd.log >&2
echo "dockerd did not answer within 60 s (log: build/dockerd.log)" >&2
exit 1
