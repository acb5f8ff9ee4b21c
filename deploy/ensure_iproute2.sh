#!/usr/bin/env bash
# Make sure `ip` and `tc` (iproute2) exist: the netns tests build network namespaces with them.
# Idempotent; does nothing when both are present.
set -euo pipefail
if command -v ip >/dev/null && command -v tc >/dev/null; then
    exit 0
fi
if [ "$(id -u)" -ne 0 ]; then
    echo "ensure_iproute2: ip/tc missing; run as root or: apt-get install iproute2" >&2
    exit 0
fi
echo "ensure_iproute2: installing iproute2" >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq
apt-get install -y -qq iproute2 >/dev/null
