#!/usr/bin/env bash
# Two hosts on one machine: network namespaces "host a" (operator side) and "host b"
# (robot side), joined by a veth pair, as a dress rehearsal of a two-machine deployment.
# Which process runs on which host, the addresses and the port come from
# deploy/topology.toml. Every link is mutual TLS with keys made for this run
# (`teleop keys init`, the listener's address in its certificate). Needs root (ip netns).
# On real machines run the same commands, one host each, with the real addresses and
# the same key directory copied to both hosts (README, Security).
#
#   sudo deploy/two_hosts.sh [DURATION_S] [OUT_DIR]
#
# Everything is torn down on exit.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
py="$root/.venv/bin/python"
duration="${1:-10}"
out="${2:-$root/runs/two-hosts-$(date +%Y%m%d-%H%M%S)}"
cd "$root"
eval "$("$py" -m deploy.topology --shell)"  # port, listener, addr_a/b, roles_a/b, listener_host
ns_a="teleop-a-$$"; ns_b="teleop-b-$$"

keys="$(mktemp -d)/keys"

cleanup() {
  kill $(jobs -p) 2>/dev/null || true
  rm -rf "$(dirname "$keys")"
  ip netns del "$ns_a" 2>/dev/null || true
  ip netns del "$ns_b" 2>/dev/null || true
}
trap cleanup EXIT

ip netns add "$ns_a"; ip netns add "$ns_b"
ip link add "veth-$$a" type veth peer name "veth-$$b"
ip link set "veth-$$a" netns "$ns_a"; ip link set "veth-$$b" netns "$ns_b"
ip -n "$ns_a" addr add "$addr_a/24" dev "veth-$$a"; ip -n "$ns_b" addr add "$addr_b/24" dev "veth-$$b"
for ns in "$ns_a" "$ns_b"; do ip -n "$ns" link set lo up; done
ip -n "$ns_a" link set "veth-$$a" up; ip -n "$ns_b" link set "veth-$$b" up

mkdir -p "$out"
listen_addr="addr_$listener_host"; endpoint="tls/${!listen_addr}:$port"
"$py" -m deploy.cli keys init "$keys" --host "${!listen_addr}" >/dev/null
common=(--scenario paper-td0 --id twohosts --duration "$duration" --out "$out" --keys "$keys")
for host in a b; do
  ns="ns_$host"; roles="roles_$host"
  for role in ${!roles}; do
    if [ "$role" = "$listener" ]; then where=(--listen "$endpoint"); else where=(--connect "$endpoint"); fi
    extra=(); [ "$role" = channel ] && extra=(--td 0.05)
    ip netns exec "${!ns}" "$py" -m deploy.cli "$role" "${common[@]}" "${where[@]}" "${extra[@]}" &
  done
done
status=0
for job in $(jobs -p); do wait "$job" || status=$?; done
echo "two_hosts: exit status $status, outputs in $out" >&2
exit "$status"
