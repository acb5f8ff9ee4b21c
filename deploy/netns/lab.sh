#!/usr/bin/env bash
# Shell front-end to the lab for trying things by hand (needs root):
#   deploy/netns/lab.sh up gcs r1 r2 [--rate 500]   builds a lab, prints its prefix, and keeps
#                                                    it until Ctrl-C (then removes everything)
#   deploy/netns/lab.sh exec PREFIX HOST CMD...      runs CMD inside HOST of a running lab
#   deploy/netns/lab.sh down|up PREFIX HOST          cuts / restores HOST's link (its eth0)
set -euo pipefail
here="$(cd "$(dirname "$0")/../.." && pwd)"
py="${PYTHON:-$here/.venv/bin/python}"
case "${1:-}" in
  up)
    shift; rate=""; hosts=()
    while [[ $# -gt 0 ]]; do
      if [[ "$1" == "--rate" ]]; then rate="$2"; shift 2; else hosts+=("$1"); shift; fi
    done
    cd "$here" && exec "$py" - "$rate" "${hosts[@]}" <<'PY'
import signal, sys, time
from deploy.netns import NetnsLab
rate = float(sys.argv[1]) if sys.argv[1] else None
with NetnsLab(sys.argv[2:], shared_rate_kbit=rate) as lab:
    for n in lab.names():
        print(f"{n}: netns {lab.host(n).netns} address {lab.address(n)}")
    print(f"prefix {lab.prefix}; Ctrl-C removes the lab", flush=True)
    signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
PY
    ;;
  exec) shift; prefix="$1"; host="$2"; shift 2; exec ip netns exec "$prefix-$host" "$@" ;;
  down|up)
    # From the shell the host's own end is simplest; the Python API cuts the bridge end.
    ip -n "$2-$3" link set eth0 "$1"
    ;;
  *) echo "usage: $0 up HOST... [--rate KBIT] | exec PREFIX HOST CMD... " >&2; exit 2 ;;
esac
