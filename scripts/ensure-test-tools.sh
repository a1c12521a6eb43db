#!/usr/bin/env bash
# System tools some tests need, installed by the project itself (nothing installed by hand
# survives into CI): Debian's docker-compose v1, which parses docker-compose.yml without an
# engine. --no-install-recommends keeps docker.io/containerd out. Best effort: without root or
# apt the compose-binary test skips and the YAML structure tests still run.
set -u
if command -v docker-compose >/dev/null 2>&1; then exit 0; fi
if [ "$(id -u)" != "0" ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "ensure-test-tools: no root/apt; docker-compose not installed" >&2; exit 0
fi
(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends docker-compose) >/dev/null 2>&1 \
  || echo "ensure-test-tools: apt-get install docker-compose failed" >&2
exit 0
