#!/usr/bin/env bash
# Two hosts on one machine: network namespaces "host A" (operator side: master) and
# "host B" (robot side: channel + slave), joined by a veth pair, as a dress rehearsal of
# a two-machine deployment. Needs root (ip netns). On real machines run the same three
# commands, one per host, with the real addresses.
#
#   sudo deploy/two_hosts.sh [DURATION_S] [OUT_DIR]
#
# Host B listens on 10.77.0.2:7447; host A's master connects to it. Everything is torn
# down on exit.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="$root/.venv/bin/python"
duration="${1:-10}"
out="${2:-$root/runs/two-hosts-$(date +%Y%m%d-%H%M%S)}"
a="teleop-a-$$"; b="teleop-b-$$"
addr_a=10.77.0.1; addr_b=10.77.0.2; port=7447

cleanup() {
  kill $(jobs -p) 2>/dev/null || true
  ip netns del "$a" 2>/dev/null || true
  ip netns del "$b" 2>/dev/null || true
}
trap cleanup EXIT

ip netns add "$a"; ip netns add "$b"
ip link add "veth-$$a" type veth peer name "veth-$$b"
ip link set "veth-$$a" netns "$a"; ip link set "veth-$$b" netns "$b"
ip -n "$a" addr add "$addr_a/24" dev "veth-$$a"; ip -n "$b" addr add "$addr_b/24" dev "veth-$$b"
for ns in "$a" "$b"; do ip -n "$ns" link set lo up; done
ip -n "$a" link set "veth-$$a" up; ip -n "$b" link set "veth-$$b" up

mkdir -p "$out"
common=(--scenario paper-td0 --id twohosts --duration "$duration" --out "$out")
cd "$root"
ip netns exec "$b" "$py" -m channel "${common[@]}" --listen "tcp/$addr_b:$port" --td 0.05 &
ip netns exec "$b" "$py" -m slave_station "${common[@]}" --connect "tcp/$addr_b:$port" &
ip netns exec "$a" "$py" -m master_station "${common[@]}" --connect "tcp/$addr_b:$port" &
status=0
for job in $(jobs -p); do wait "$job" || status=$?; done
echo "two_hosts: exit status $status, outputs in $out" >&2
exit "$status"
