#!/usr/bin/env bash
# System tools some tests need, installed by the project itself (nothing installed by hand
# survives into CI): Debian's docker-compose v1, which parses docker-compose.yml without an
# engine (--no-install-recommends keeps docker.io/containerd out), and Debian's chromium, the
# headless browser the live view's test drives (tests/test_live_view.py). Best effort: without
# root or apt the compose-binary test and the browser test skip and the rest still run.
set -u
need=()
command -v docker-compose >/dev/null 2>&1 || need+=(docker-compose)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "ensure-test-tools: no root/apt; not installed: ${need[*]}" >&2; exit 0
fi
apt-get update -qq >/dev/null 2>&1 || echo "ensure-test-tools: apt-get update failed" >&2
for pkg in "${need[@]}"; do
  opts=()
  [ "$pkg" = docker-compose ] && opts=(--no-install-recommends)   # (chromium: with its fonts)
  (DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${opts[@]}" "$pkg") >/dev/null 2>&1 \
    || echo "ensure-test-tools: apt-get install $pkg failed" >&2
done
exit 0
