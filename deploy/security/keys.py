"""Keys and access rules of a teleoperation pair: a small CA, one key pair per role.

``teleop keys init DIR [--host NAME_OR_IP ...]`` makes, with the system's ``openssl``
(a well-kept tool every Linux host has; no crypto is written here and no Python
dependency added):

- ``ca.pem`` / ``ca.key``: the pair's certificate authority (EC P-256, 10 years);
- ``<role>.pem`` / ``<role>.key`` for master, slave and channel: the role in the
  certificate's common name (what the access rules match), signed by the CA, for
  both TLS server and client use, with ``localhost``, ``127.0.0.1`` and every
  ``--host`` as subject alternative names (the channel's address on two hosts);

private keys 0600 in a 0700 directory. :func:`zenoh_overrides` turns a key directory into
the Zenoh settings of one role: mutual TLS on every link, the peer's name verified,
access control with default deny (:func:`access_rules`) and a message size bound.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from common.errors import ConfigError
from deploy import topology

ROLES = ("master", "slave", "channel")
MAX_MESSAGE_BYTES = 4096
"""Largest Zenoh message a process accepts: a sample is under 100 bytes."""
_LEAF = """[leaf]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature, keyEncipherment
extendedKeyUsage = serverAuth, clientAuth
subjectAltName = {sans}
"""


def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError("openssl", "<keys>", "not found: install it (e.g. apt install openssl)")
    proc = subprocess.run([exe, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise ConfigError("openssl", " ".join(args[:2]), proc.stderr.strip()[-300:])


def _san(hosts: list[str]) -> str:
    names = ["localhost", "127.0.0.1", *hosts]
    out = []
    for h in dict.fromkeys(names):
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ", ".join(out)


def _new_key(key: Path, out: Path, subject: str, *, ca_days: int | None = None) -> None:
    """An EC P-256 key (no passphrase) in ``key`` and, in ``out``, its signing request or,
    with ``ca_days``, a self-signed CA certificate valid that many days."""
    ca: tuple[str, ...] = ()
    if ca_days is not None:
        ca = ("-x509", "-days", str(ca_days))
        ca += ("-addext", "basicConstraints=critical,CA:TRUE")
        ca += ("-addext", "keyUsage=critical,keyCertSign,cRLSign")
    _openssl(
        "req",
        "-newkey",
        "ec",
        "-pkeyopt",
        "ec_paramgen_curve:P-256",
        "-nodes",
        "-keyout",
        str(key),
        "-out",
        str(out),
        "-subj",
        subject,
        *ca,
    )


def _sign_leaf(csr: Path, ca: Path, ca_key: Path, cert: Path, ext: Path, days: int) -> None:
    """The certificate ``cert`` for the request ``csr``, signed by the CA, with the
    ``[leaf]`` extensions of ``ext`` and a random serial."""
    _openssl(
        "x509",
        "-req",
        "-in",
        str(csr),
        "-CA",
        str(ca),
        "-CAkey",
        str(ca_key),
        "-set_serial",
        str(int.from_bytes(os.urandom(8), "big")),
        "-out",
        str(cert),
        "-days",
        str(days),
        "-extfile",
        str(ext),
        "-extensions",
        "leaf",
    )


def init(directory: Path, hosts: list[str] = (), days: int = 825) -> Path:
    """Make the CA and the three role key pairs in ``directory`` (refuses to overwrite)."""
    directory = Path(directory)
    if (directory / "ca.pem").exists():
        raise ConfigError(str(directory), "<keys>", "already holds keys (ca.pem): not overwritten")
    directory.mkdir(parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    ca_key, ca = directory / "ca.key", directory / "ca.pem"
    _new_key(ca_key, ca, f"/CN=teleop-ca-{os.urandom(4).hex()}", ca_days=3650)
    with tempfile.TemporaryDirectory() as tmp:
        ext = Path(tmp) / "leaf.cnf"
        ext.write_text(_LEAF.format(sans=_san(list(hosts))))
        for role in ROLES:
            csr = Path(tmp) / f"{role}.csr"
            _new_key(directory / f"{role}.key", csr, f"/CN={role}")
            _sign_leaf(csr, ca, ca_key, directory / f"{role}.pem", ext, days)
    for key in directory.glob("*.key"):
        os.chmod(key, 0o600)
    return directory


def check(directory: Path, role: str) -> None:
    """Refuse a key directory that lacks this role's files or leaves its key readable."""
    directory = Path(directory)
    for name in ("ca.pem", f"{role}.pem", f"{role}.key"):
        if not (directory / name).is_file():
            raise ConfigError(
                str(directory),
                "--keys",
                f"no {name}: make keys with `teleop keys init DIR` (see the README, Security)",
            )
    if (directory / f"{role}.key").stat().st_mode & 0o077:
        raise ConfigError(
            str(directory / f"{role}.key"), "--keys", "private key readable by others: chmod 600 it"
        )


def _rule(rid: str, flow: str, message: str, keys: list[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": [message],
        "key_exprs": sorted(set(keys)),
    }


def _peer_keys(role: str, peer: str) -> tuple[list[str], list[str]]:
    """``(puts, subscribes)``: the key expressions ``peer`` uses, seen from ``role``."""
    topo = topology.load()

    def k(name: str) -> str:
        return f"teleop/*/{topo.keys[name]}"

    start = [k("start")]
    request = [k("start_request")] if "start_request" in topo.keys else []
    station = role if peer == "channel" else peer
    out_key, in_key = (k(n) for n in topo.stations[station])
    if peer == "channel":  # it puts the station's input and the start, reads its output
        return [in_key, *start], [out_key, *request]
    return [out_key, *request], [in_key, *start]


def access_rules(role: str) -> dict[str, Any]:
    """Zenoh access control for ``role``: default deny, each peer role only its own keys.

    A station may put on the key it publishes and subscribe to the one it reads (and
    the control keys); the channel may put on the stations' inputs and the start key,
    and subscribe to their outputs. Each process enforces its peers' rules on its own
    links, both ways (what it lets in, what it sends), so a valid certificate of the
    wrong role is refused by the rules, whichever process it reaches.
    """
    rules, policies, subjects = [], [], []
    for peer in ("master", "slave") if role == "channel" else ("channel",):
        puts, subs = _peer_keys(role, peer)
        mine = [
            _rule(f"{peer} puts", "ingress", "put", puts),
            _rule(f"{peer} subscribes", "ingress", "declare_subscriber", subs),
            _rule(f"to {peer}", "egress", "put", subs),
            _rule(f"subscriptions to {peer}", "egress", "declare_subscriber", puts),
        ]
        rules += mine
        subjects.append({"id": peer, "cert_common_names": [peer]})
        policies.append({"rules": [r["id"] for r in mine], "subjects": [peer]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def zenoh_overrides(directory: Path, role: str) -> dict[str, Any]:
    """Zenoh config paths and values that secure ``role``'s session with these keys."""
    d = Path(directory).resolve()
    key, cert = str(d / f"{role}.key"), str(d / f"{role}.pem")
    tls = {
        "root_ca_certificate": str(d / "ca.pem"),
        "listen_private_key": key,
        "listen_certificate": cert,
        "connect_private_key": key,
        "connect_certificate": cert,
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }
    return {
        "transport/link/tls": tls,
        "transport/link/rx/max_message_size": MAX_MESSAGE_BYTES,
        "access_control": access_rules(role),
    }


def default_dir() -> Path:
    """The per-user key directory ``teleop demo`` makes keys in on first use."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "teleop" / "keys"


def build_parser() -> argparse.ArgumentParser:
    """The arguments of ``teleop keys``."""
    parser = argparse.ArgumentParser(prog="teleop keys", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="action", required=True, help="what to do")
    p = sub.add_parser("init", help="make a CA and the master, slave and channel key pairs")
    p.add_argument("dir", help="directory to make the keys in (must not hold keys yet)")
    p.add_argument(
        "--host",
        action="append",
        default=[],
        help="name or address the channel is reached at, put in its certificate "
        "(repeatable; localhost and 127.0.0.1 always are)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    """``teleop keys init DIR [--host H ...]``."""
    args = build_parser().parse_args(argv)
    try:
        out = init(Path(args.dir), args.host)
    except ConfigError as exc:
        print(f"teleop keys: error: {exc}", file=sys.stderr)
        return 2
    print(f"teleop keys: CA and master, slave, channel keys in {out}")
    return 0
