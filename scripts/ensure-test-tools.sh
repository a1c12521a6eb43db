#!/usr/bin/env bash
# System tools some tests need, installed by the project itself (nothing installed by hand
# survives into CI), all from Debian:
#   docker-compose v1  parses docker-compose.yml without an engine (--no-install-recommends
#                      keeps docker.io/containerd out)
#   redis-server       the session journal's store (tests start their own on a free port)
#   haproxy            the proxy in front of several replicas
#   chromium           the headless browser the live view's test drives (with its fonts)
# Idempotent and best effort: without root or apt the tests that need a missing binary skip
# (naming it) and the others still run.
set -u
need=()
command -v docker-compose >/dev/null 2>&1 || need+=(docker-compose)
command -v redis-server >/dev/null 2>&1 || need+=(redis-server)
command -v haproxy >/dev/null 2>&1 || [ -x /usr/sbin/haproxy ] || need+=(haproxy)
command -v chromium >/dev/null 2>&1 || need+=(chromium)
if [ ${#need[@]} -eq 0 ]; then exit 0; fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "ensure-test-tools: no root/apt; not installed: ${need[*]}" >&2; exit 0
fi
apt-get update -qq >/dev/null 2>&1 || echo "ensure-test-tools: apt-get update failed" >&2
for pkg in "${need[@]}"; do
  opts=()
  [ "$pkg" = chromium ] || opts=(--no-install-recommends)
  (DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${opts[@]}" "$pkg") >/dev/null 2>&1 \
    || echo "ensure-test-tools: apt-get install $pkg failed" >&2
done
exit 0
