#!/usr/bin/env bash
# Remove leftover magicmap lab namespaces (mmns-<pid>-<hex>-*) whose creating process is gone.
# Pass --all to remove every lab's namespaces. Needs root. Touches nothing else.
set -euo pipefail
all=0
[[ "${1:-}" == "--all" ]] && all=1
command -v ip >/dev/null || { echo "cleanup.sh: iproute2 (ip) not installed" >&2; exit 1; }
n=0
for ns in $(ip netns list | awk '{print $1}' | grep -E '^mmns-[0-9]+-[0-9a-f]+-' || true); do
  pid=$(echo "$ns" | cut -d- -f2)
  if [[ $all -eq 1 ]] || ! kill -0 "$pid" 2>/dev/null; then
    for p in $(ip netns pids "$ns" 2>/dev/null); do kill -TERM "$p" 2>/dev/null || true; done
    sleep 0.2
    for p in $(ip netns pids "$ns" 2>/dev/null); do kill -KILL "$p" 2>/dev/null || true; done
    ip netns del "$ns" && n=$((n + 1))
  fi
done
echo "deleted $n namespace(s)"
