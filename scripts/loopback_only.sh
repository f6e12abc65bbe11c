#!/usr/bin/env bash
# Run a command in a network namespace of its own whose only interface is loopback.
# Ray (2.61) binds its gRPC servers to every interface whatever --node-ip-address says; in such a
# namespace "every interface" is 127.0.0.1 and ::1, so nothing a test starts can be reached from,
# or send to, any other address. Needs root or unprivileged user namespaces (Linux).
#   Usage: bash scripts/loopback_only.sh COMMAND [ARG...]
set -euo pipefail
if [ "${CORAL_LOOPBACK_ONLY:-}" = "1" ]; then
  exec "$@"  # already inside one
fi
if ! unshare --net true 2>/dev/null; then
  if unshare --net --map-root-user true 2>/dev/null; then
    exec unshare --net --map-root-user -- env CORAL_LOOPBACK_ONLY=1 sh -c 'ip link set lo up && exec "$@"' sh "$@"
  fi
  echo "loopback_only.sh: cannot create a network namespace here (unshare --net refused)." >&2
  echo "  Run as root, enable user namespaces (sysctl kernel.unprivileged_userns_clone=1), or run the command directly" >&2
  echo "  on a machine whose other interfaces are firewalled." >&2
  exit 2
fi
exec unshare --net -- env CORAL_LOOPBACK_ONLY=1 sh -c 'ip link set lo up && exec "$@"' sh "$@"
