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
  # No namespace to be had: the command runs, told so, and tests that would listen beyond loopback skip.
  echo "loopback_only.sh: cannot create a network namespace here (unshare --net refused); the tests that need one" >&2
  echo "  skip. To run them: run as root, or enable user namespaces (sysctl kernel.unprivileged_userns_clone=1)." >&2
  exec env CORAL_NO_LOOPBACK_NAMESPACE=1 "$@"
fi
exec unshare --net -- env CORAL_LOOPBACK_ONLY=1 sh -c 'ip link set lo up && exec "$@"' sh "$@"
