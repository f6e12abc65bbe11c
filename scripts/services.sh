#!/usr/bin/env bash
# Start what the tests need and this machine may not have running: PostgreSQL, Chromium.
set -euo pipefail

if ! pg_isready -h 127.0.0.1 -p 5432 -q 2>/dev/null; then
  if command -v pg_ctlcluster >/dev/null; then
    echo "services: starting PostgreSQL"
    pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -n1)" main start || true
    for _ in $(seq 30); do pg_isready -h 127.0.0.1 -p 5432 -q && break; sleep 1; done
  else
    echo "services: PostgreSQL is not installed; the PostgreSQL tests will be skipped"
  fi
fi

if [ ! -x /usr/bin/chromium ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "services: installing Debian's chromium for the browser tests"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null) \
      || echo "services: could not install chromium; browser tests will be skipped"
  else
    echo "services: /usr/bin/chromium missing and not root; browser tests will be skipped"
  fi
fi

if ! command -v docker-compose >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "services: installing Debian's docker-compose (to validate docker-compose.yml; no engine needed)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq docker-compose >/dev/null) \
      || echo "services: could not install docker-compose; the compose tests will be skipped"
  fi
fi

if ! command -v nginx >/dev/null && [ ! -x /usr/sbin/nginx ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "services: installing Debian's nginx-light (X-Accel-Redirect test, download benchmark)"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nginx-light >/dev/null) \
      || echo "services: could not install nginx; the X-Accel-Redirect test will be skipped"
  fi
fi

# Tools some tests need and skip without (each skip names its package):
#   the fault suite: libfiu (fiu-run); the kernel's NEON path: an aarch64 cross compiler and qemu-user.
missing=()
command -v fiu-run >/dev/null || missing+=(fiu-utils libfiu-dev)
command -v aarch64-linux-gnu-gcc >/dev/null || missing+=(gcc-aarch64-linux-gnu libc6-dev-arm64-cross)
command -v qemu-aarch64 >/dev/null || missing+=(qemu-user)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "services: installing Debian's ${missing[*]}"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null) \
      || echo "services: could not install ${missing[*]}; the tests that need them will be skipped"
  else
    echo "services: ${missing[*]} missing and not root; the tests that need them will be skipped"
  fi
fi
