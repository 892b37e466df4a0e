#!/usr/bin/env bash
# Several "hosts" on one machine: network namespaces joined by veth pairs to one bridge.
#
#   deploy/netns.sh up N [PREFIX]        namespaces PREFIX1..PREFIXN (default PREFIX: pc; 1-10
#                                        of [a-z0-9], first and last a letter), each with
#                                        loopback up and one veth to the bridge PREFIX-br,
#                                        address $NETNS_SUBNET.i/24 (default subnet 10.77.0)
#   deploy/netns.sh down [PREFIX]        kill what runs in them, remove the namespaces and the bridge
#   deploy/netns.sh cut NS_A NS_B        drop every packet between the two (iptables, inside both)
#   deploy/netns.sh heal NS_A NS_B       undo that cut
#   deploy/netns.sh loss NS PERCENT      drop PERCENT % of packets, at random, on NS's interface
#                                        (both directions; 0 removes it)
#   deploy/netns.sh status [PREFIX]      namespaces, addresses, processes and rules
#   deploy/netns.sh addr NS              the namespace's address
#
# Needs root (ip netns). cut/heal/loss need iptables (tc netem is missing on these machines, so
# loss is iptables' `statistic` match). The bridge has no address: the namespaces reach each
# other, not the root namespace, so two harnesses with different prefixes can use one subnet.
# Processes run in a namespace with `ip netns exec NS CMD`; they share this machine's files.
set -euo pipefail

SUBNET=${NETNS_SUBNET:-10.77.0}
CHAIN_CUT=POSCON_CUT
CHAIN_LOSS=POSCON_LOSS

die() { echo "netns.sh: $*" >&2; exit 2; }
need_iptables() { command -v iptables >/dev/null || die "iptables is not installed (apt-get install iptables)"; }
# a prefix ends with a letter, so that the namespaces of p1 are never taken for those of p (p11 ...)
valid_prefix() { [[ $1 =~ ^[a-z]([a-z0-9]{0,8}[a-z])?$ ]] || die "prefix must be 1-10 of [a-z0-9], starting and ending with a letter: '$1'"; }
members() { ip netns list | awk '{print $1}' | grep -E "^$1[0-9]+$" | sort -V || true; }
exists() { ip netns list | awk '{print $1}' | grep -qx "$1"; }
veth_of() { ip -n "$1" -o link show | awk -F': ' '{print $2}' | cut -d@ -f1 | grep -v '^lo$' | head -n1; }
addr_of() {
  exists "$1" || die "no namespace '$1'"
  local a; a=$(ip -n "$1" -4 -o addr show scope global | awk '{print $4}' | cut -d/ -f1 | head -n1)
  [ -n "$a" ] || die "namespace '$1' has no address"
  echo "$a"
}

# The rules live in two chains of their own in each namespace, so heal and loss 0 touch nothing else.
chains() {
  local ns=$1 c
  for c in $CHAIN_CUT $CHAIN_LOSS; do
    ip netns exec "$ns" iptables -N "$c" 2>/dev/null || true
    for hook in INPUT OUTPUT; do
      ip netns exec "$ns" iptables -C "$hook" -j "$c" 2>/dev/null || ip netns exec "$ns" iptables -A "$hook" -j "$c"
    done
  done
}

up() {
  local n=${1:?usage: netns.sh up N [PREFIX]} prefix=${2:-pc} i ns
  [[ $n =~ ^[0-9]+$ ]] && [ "$n" -ge 1 ] && [ "$n" -le 250 ] || die "N must be 1..250, found '$n'"
  valid_prefix "$prefix"
  [ -z "$(members "$prefix")" ] || die "namespaces $prefix* exist already (netns.sh down $prefix)"
  ip link add "$prefix-br" type bridge
  ip link set "$prefix-br" up
  for i in $(seq 1 "$n"); do
    ns=$prefix$i
    ip netns add "$ns"
    ip link add "$prefix-$i" type veth peer name "$prefix-${i}b"
    ip link set "$prefix-${i}b" master "$prefix-br" up
    ip link set "$prefix-$i" netns "$ns"
    ip -n "$ns" link set lo up
    ip -n "$ns" addr add "$SUBNET.$i/24" dev "$prefix-$i"
    ip -n "$ns" link set "$prefix-$i" up
  done
  echo "up: $(members "$prefix" | tr '\n' ' ')(subnet $SUBNET.0/24, bridge $prefix-br)"
}

down() {
  local prefix=${1:-pc} ns pids
  valid_prefix "$prefix"
  for ns in $(members "$prefix"); do
    pids=$(ip netns pids "$ns" 2>/dev/null || true)
    [ -z "$pids" ] || kill -KILL $pids 2>/dev/null || true
    # the kernel frees a namespace's devices lazily: remove the veth now, so `down; up` works at once
    ip link del "$prefix-${ns#"$prefix"}b" 2>/dev/null || true
    ip netns del "$ns"
  done
  ip link del "$prefix-br" 2>/dev/null || true
}

cut_rules() {  # $1: -I or -D
  local op=$1 a=$2 b=$3 aa ab
  need_iptables
  aa=$(addr_of "$a"); ab=$(addr_of "$b")
  [ "$op" = -D ] || { chains "$a"; chains "$b"; }
  for pair in "$a $ab" "$b $aa"; do
    set -- $pair
    ip netns exec "$1" iptables "$op" $CHAIN_CUT -s "$2" -j DROP
    ip netns exec "$1" iptables "$op" $CHAIN_CUT -d "$2" -j DROP
  done
}

loss() {
  local ns=${1:?usage: netns.sh loss NS PERCENT} pct=${2:?usage: netns.sh loss NS PERCENT} dev p
  need_iptables
  [[ $pct =~ ^[0-9]+(\.[0-9]+)?$ ]] && awk "BEGIN{exit !($pct <= 100)}" || die "PERCENT must be in 0..100, found '$pct'"
  exists "$ns" || die "no namespace '$ns'"
  chains "$ns"
  ip netns exec "$ns" iptables -F $CHAIN_LOSS
  awk "BEGIN{exit !($pct > 0)}" || return 0
  dev=$(veth_of "$ns"); p=$(awk "BEGIN{printf \"%.4f\", $pct / 100}")
  ip netns exec "$ns" iptables -A $CHAIN_LOSS -i "$dev" -m statistic --mode random --probability "$p" -j DROP
  ip netns exec "$ns" iptables -A $CHAIN_LOSS -o "$dev" -m statistic --mode random --probability "$p" -j DROP
}

status() {
  local prefix=${1:-pc} ns
  valid_prefix "$prefix"
  for ns in $(members "$prefix"); do
    echo "$ns $(addr_of "$ns") pids: $(ip netns pids "$ns" | tr '\n' ' ')"
    if command -v iptables >/dev/null; then
      ip netns exec "$ns" iptables -S 2>/dev/null | grep -E "^-A ($CHAIN_CUT|$CHAIN_LOSS) " | sed 's/^/  /' || true
    fi
  done
}

cmd=${1:-}
shift || true
case "$cmd" in
  up) up "$@" ;;
  down) down "$@" ;;
  cut) [ $# -eq 2 ] || die "usage: netns.sh cut NS_A NS_B"; cut_rules -I "$@" ;;
  heal) [ $# -eq 2 ] || die "usage: netns.sh heal NS_A NS_B"; cut_rules -D "$@" ;;
  loss) [ $# -eq 2 ] || die "usage: netns.sh loss NS PERCENT"; loss "$@" ;;
  status) status "$@" ;;
  addr) [ $# -eq 1 ] || die "usage: netns.sh addr NS"; addr_of "$1" ;;
  *) sed -n '2,19p' "$0" | sed 's/^# \{0,1\}//'; [ -z "$cmd" ] || [ "$cmd" = -h ] || [ "$cmd" = --help ] || exit 2 ;;
esac
