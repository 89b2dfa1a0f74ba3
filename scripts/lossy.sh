#!/usr/bin/env bash
# Runs a command in a network namespace of its own whose loopback drops a share of the
# incoming UDP datagrams (all of DDS), e.g. the node and the bridge of scripts/demo.sh:
#   scripts/lossy.sh [--loss PCT] -- scripts/demo.sh --episodes 50 --out runs/eval/lossy20
# Needs root (unshare -n, nft). The namespace goes away with the command; nothing on the host
# changes. The drop is an nftables rule on the input hook (`numgen random mod 100 lt PCT`): a
# drop on the output hook would hand the sender EPERM instead of losing the datagram. At the
# end it prints `lossy: dropped N of M incoming UDP datagrams (x %)`.
set -euo pipefail
loss=20
while [ $# -gt 0 ]; do
  case "$1" in
    --loss) loss=$2; shift 2 ;;
    --) shift; break ;;
    *) echo "lossy.sh: unknown option $1 (the command goes after --)" >&2; exit 2 ;;
  esac
done
[ $# -gt 0 ] || { echo "lossy.sh: no command (give it after --)" >&2; exit 2; }
[ "$(id -u)" = 0 ] || { echo "lossy.sh: needs root (unshare -n, nft)" >&2; exit 2; }
command -v nft >/dev/null || { echo "lossy.sh: nft is missing (apt-get install nftables)" >&2; exit 2; }
case "$loss" in ''|*[!0-9]*) echo "lossy.sh: --loss is a whole percentage, not $loss" >&2; exit 2 ;; esac

inner=$(cat <<'EOF'
set -euo pipefail
loss=$1; shift
ip link set lo up
nft -f - <<NFT
table inet lossy {
  counter seen {}
  counter dropped {}
  chain inp {
    type filter hook input priority 0; policy accept;
    meta l4proto udp counter name seen
    meta l4proto udp numgen random mod 100 < $loss counter name dropped drop
  }
}
NFT
rc=0
"$@" || rc=$?
seen=$(nft list counter inet lossy seen | awk '/packets/ {print $2}')
dropped=$(nft list counter inet lossy dropped | awk '/packets/ {print $2}')
pct=$(awk -v d="$dropped" -v s="$seen" 'BEGIN { printf "%.1f", s ? 100 * d / s : 0 }')
echo "lossy: dropped $dropped of $seen incoming UDP datagrams ($pct %)"
exit $rc
EOF
)
exec unshare -n bash -c "$inner" lossy "$loss" "$@"
