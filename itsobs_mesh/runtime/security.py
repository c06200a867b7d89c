"""Zenoh configurations of an itsobs deployment, from loopback peers to a secured multi-host run.

Owns the JSON-able config dicts that every itsobs process hands to ``zenoh.open``:

* :func:`loopback_peers` — the default: peers on 127.0.0.1 with explicit endpoints, multicast
  scouting off (one machine, no router).
* :func:`client_via_routers` — an agent on any host joining the run through one or more
  routers in client mode, with a 1 s link lease (a host that drops off is noticed in about a
  second) and fast reconnect retries.
* :func:`secured_router` / :func:`secured_client` — TLS on every router link, user/password
  authentication of every process against the router's dictionary file, and an access-control
  list (:func:`access_control`) enforced by the router: an AV may publish only under
  ``itsobs/<run>/av/<its id>/``, the world only under ``itsobs/<run>/world/``, ``itsobs/<run>/ctl/``
  (fault injection, run control) needs the ``ctl`` credential, and an AV is not even sent the
  ground truth or another AV's sensor data.  Zenoh enforces ACL only on the node configured
  with it, so in a secured run every process must be a *client* of an enforcing router (a peer
  could bypass it by gossip-discovered direct links).

Also: credentials (:func:`make_credentials`, :func:`write_dictionary`) and test key material
(:func:`generate_test_pki`: a CA plus a router certificate, made with the ``openssl`` CLI when it
is on PATH, else with the ``cryptography`` package).  Key material is generated at test or
install time and never committed.  ``itsobs-mesh security init DIR ...`` writes
a complete secured deployment (keys, credentials, router and per-process configs).

Passwords come from :mod:`secrets` and are deliberately *not* seeded: they are secrets, not
experiment randomness.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import subprocess
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Link lease announced by every itsobs node (ms). The peer on the other side of a link that
#: stays silent this long is declared gone, its liveliness tokens are dropped.
LEASE_MS = 1000
#: Keep-alives per lease (Zenoh's default ratio): one every 250 ms on an idle link.
KEEP_ALIVE = 4
#: Reconnect retry schedule of clients/routers (ms): first retry after 100 ms, then x1.5 up to 500 ms.
RETRY_INIT_MS = 100
RETRY_MAX_MS = 500
RETRY_FACTOR = 1.5
#: How long a client waits for a router when it opens its session (ms) before giving up.
CONNECT_TIMEOUT_MS = 10_000

ROLES = ("av", "world", "ctl", "reader")
CTL_USER = "ctl"
WORLD_USER = "world"
READER_USER = "reader"

_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
_RUN_RE = re.compile(r"^(\*|[A-Za-z0-9_.\-]+)$")

ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
_DECLARATIONS = ("declare_subscriber", "declare_queryable", "liveliness_token", "declare_liveliness_subscriber")
_SUBSCRIPTIONS = ("declare_subscriber", "liveliness_query", "declare_liveliness_subscriber")
_WRITES = ("put", "delete", "declare_queryable", "reply", "liveliness_token")


class SecurityConfigError(ValueError):
    """Bad input to a config builder; the message names the field or peer at fault."""


# ----------------------------------------------------------------------------- plain configs


# A link's queue for data messages, in batches of up to 64 kB (Zenoh's default is 2).  A step's messages
# come in bursts (32 AVs' 4 kB posteriors to the world at once on dense-32); with 2 batches and shared
# memory off, a router dropped some of them (Zenoh's congestion control for puts is "drop" after 1 ms):
# a lockstep dense-32 run stalled twice in 40 steps, none in 6 runs of 300 with 16.
DATA_QUEUE_BATCHES = 16


def lease_transport(lease_ms: int = LEASE_MS) -> dict[str, Any]:
    """The ``transport`` section of every itsobs node: the link lease (and keep-alive ratio), the data
    queue (:data:`DATA_QUEUE_BATCHES`) and Zenoh's shared memory off.

    Shared memory: Zenoh 1.x copies every put above 3 kB into a shared-memory pool when both ends are
    on one host (``transport_optimization``), and on this host that cost more than it saved — an
    AV's 4 kB message is copied either way, and the receiving side maps and confirms the buffers
    (page faults, mmap/munmap and a watchdog thread per process in a profile).  Measured, lockstep
    dense-32, 300 steps, alternating runs: agents' CPU 116.3 and 107.7 ms per step with it, 102.7 and
    99.0 without (docs/decisions/traffic-runtime.md)."""
    if not isinstance(lease_ms, int) or lease_ms < 100:
        raise SecurityConfigError(f"lease_ms: {lease_ms!r} must be an integer >= 100 (milliseconds)")
    return {
        "link": {"tx": {"lease": lease_ms, "keep_alive": KEEP_ALIVE, "queue": {"size": {"data": DATA_QUEUE_BATCHES}}}},
        "shared_memory": {"enabled": False},
    }


def reconnect_settings(connect_timeout_ms: int = CONNECT_TIMEOUT_MS) -> dict[str, Any]:
    """``connect`` options: wait up to ``connect_timeout_ms`` at open, fail if no router, retry fast."""
    return {
        "timeout_ms": connect_timeout_ms,
        "exit_on_failure": True,
        "retry": {
            "period_init_ms": RETRY_INIT_MS,
            "period_max_ms": RETRY_MAX_MS,
            "period_increase_factor": RETRY_FACTOR,
        },
    }


def _endpoints(endpoints: Iterable[str], what: str, protocols: Sequence[str] | None = None) -> list[str]:
    out = []
    for e in endpoints:
        if not isinstance(e, str) or "/" not in e or not e.split("/", 1)[1]:
            raise SecurityConfigError(f"{what}: endpoint {e!r} is not of the form <proto>/<address>")
        if protocols is not None and e.split("/", 1)[0] not in protocols:
            raise SecurityConfigError(f"{what}: endpoint {e!r} must use {' or '.join(protocols)}")
        out.append(e)
    return out


def loopback_peers(listen_port: int = 0, connect: Sequence[str] = (), lease_ms: int = LEASE_MS) -> dict[str, Any]:
    """Default single-machine config: a peer listening on ``tcp/127.0.0.1:<listen_port>``
    (0 = any free port) and connecting to ``connect``; multicast scouting off."""
    if not isinstance(listen_port, int) or not 0 <= listen_port <= 65535:
        raise SecurityConfigError(f"listen_port: {listen_port!r} is not a TCP port")
    return {
        "mode": "peer",
        "listen": {"endpoints": [f"tcp/127.0.0.1:{listen_port}"]},
        "connect": {"endpoints": _endpoints(connect, "connect")},
        "scouting": {"multicast": {"enabled": False}},
        "transport": lease_transport(lease_ms),
    }


def client_via_routers(
    routers: Sequence[str], lease_ms: int = LEASE_MS, connect_timeout_ms: int = CONNECT_TIMEOUT_MS
) -> dict[str, Any]:
    """An agent on any host joining through routers (``tcp/HOST:PORT``), in client mode.

    Client mode keeps every message on the router links (where a router can enforce ACL), and a
    client re-opens its session to a configured router by itself after the link drops.
    """
    routers = _endpoints(routers, "connect")
    if not routers:
        raise SecurityConfigError("connect: an agent via routers needs at least one router endpoint")
    return {
        "mode": "client",
        "connect": {"endpoints": routers, **reconnect_settings(connect_timeout_ms)},
        "scouting": {"multicast": {"enabled": False}},
        "transport": lease_transport(lease_ms),
    }


# ----------------------------------------------------------------------------- identities


@dataclass(frozen=True)
class Credential:
    """One process's Zenoh user/password; ``user`` also names its ACL subject."""

    user: str
    password: str

    def __post_init__(self) -> None:
        if not _ID_RE.match(self.user or ""):
            raise SecurityConfigError(f"credential user {self.user!r}: use letters, digits, '_', '.', '-'")
        if not self.password or ":" in self.password or "\n" in self.password:
            raise SecurityConfigError(f"credential {self.user!r}: password must be non-empty, without ':' or newlines")


def check_id(av_id: str, what: str = "AV id") -> str:
    if not isinstance(av_id, str) or not _ID_RE.match(av_id):
        raise SecurityConfigError(
            f"{what} {av_id!r}: must be letters, digits, '_', '.', '-' (it becomes a key chunk and a user name)"
        )
    return av_id


def av_user(av_id: str) -> str:
    """The user name of AV ``av_id`` (its ACL subject)."""
    return f"av-{check_id(av_id)}"


def make_credentials(av_ids: Sequence[str]) -> dict[str, Credential]:
    """Fresh random credentials for every AV, the world, the ctl tool and readers."""
    users = [av_user(i) for i in av_ids] + [WORLD_USER, CTL_USER, READER_USER]
    if len(set(users)) != len(users):
        raise SecurityConfigError(f"AV ids {list(av_ids)!r}: duplicate ids")
    return {u: Credential(u, secrets.token_urlsafe(18)) for u in users}


def write_dictionary(path: str | Path, credentials: Iterable[Credential]) -> Path:
    """Write the router's ``user:password`` dictionary file (mode 0600)."""
    path = Path(path)
    lines = [f"{c.user}:{c.password}\n" for c in credentials]
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.writelines(lines)
    return path


# ----------------------------------------------------------------------------- access control


def _prefix(run_id: str) -> str:
    if not isinstance(run_id, str) or not _RUN_RE.match(run_id):
        raise SecurityConfigError(f"run id {run_id!r}: must be '*' (any run) or letters, digits, '_', '.', '-'")
    return f"itsobs/{run_id}"


def access_control(
    av_ids: Sequence[str], run_id: str = "*", router_users: Sequence[str] = (), upstream_cert_names: Sequence[str] = ()
) -> dict[str, Any]:
    """The router's ``access_control`` section (default deny).

    Ingress (what a process may send into the router):
      * everyone: subscribe, liveliness subscribe/query under ``itsobs/<run>/``; query under
        ``av/``, ``world/`` and ``alive/`` (status) — not under ``ctl/``: a query of ``ctl/request``
        is a fault request, which only the ``ctl`` credential (the launcher's operator) may make;
      * ``av-<id>``: put/delete, queryable, replies under ``av/<id>/``; liveliness ``alive/av/<id>``;
      * ``world``: the same under ``world/`` and ``alive/world/``;
      * ``ctl``: the same under ``ctl/`` and ``alive/ctl/``, ``alive/launcher/``, and queries under ``ctl/``;
      * ``reader`` (recorder, ``status``): liveliness under ``alive/reader/``, ``alive/recorder/``.
    Egress (what the router forwards to a process): declarations to everyone; data to
    non-AVs without restriction; an AV gets AV messages, ``ctl/`` and only *its own*
    ``world/sensor/<id>`` — never the truth.
    Router-to-router links are trusted both ways under ``itsobs/<run>/``: ``router_users`` are
    the user names of routers that connect *to* this one (user/password authentication is
    one-way: only the connecting side logs in), ``upstream_cert_names`` the certificate common
    names of the routers this one connects to (verified by TLS against the CA).
    ``run_id="*"`` makes one router config serve every run.
    """
    p = _prefix(run_id)
    ids = [check_id(i) for i in av_ids]
    if not ids:
        raise SecurityConfigError("av_ids: the ACL needs at least one AV")
    if len(set(ids)) != len(ids):
        raise SecurityConfigError(f"av_ids {ids!r}: duplicate ids")
    router_users = [check_id(u, "router user") for u in router_users]
    av_users = [av_user(i) for i in ids]
    others = [WORLD_USER, CTL_USER, READER_USER]
    clash = set(router_users) & set(av_users + others)
    if clash:
        raise SecurityConfigError(f"router_users {sorted(clash)!r} clash with agent user names")

    def rule(rid: str, messages: Sequence[str], flow: str, keys: Sequence[str]) -> dict[str, Any]:
        return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(keys)}

    rules = [
        rule("read", _SUBSCRIPTIONS, "ingress", [f"{p}/**"]),
        # queries go to AVs' and the world's queryables only: ctl/request executes faults (ctl only)
        rule("query", ("query",), "ingress", [f"{p}/av/**", f"{p}/world/**", f"{p}/alive/**"]),
        rule("query-ctl", ("query",), "ingress", [f"{p}/ctl/**"]),
        rule("egress-declarations", _DECLARATIONS, "egress", [f"{p}/**"]),
        rule("egress-all", ALL_MESSAGES, "egress", [f"{p}/**"]),
        rule("egress-av-data", ("put", "delete"), "egress", [f"{p}/av/**", f"{p}/ctl/**"]),
        # Queries (status) may reach any AV: a wildcard query av/*/status is not "included" in a
        # per-AV key expression, and Zenoh's ACL only matches rules that include the message's key.
        rule("egress-av-queries", ("query", "reply"), "egress", [f"{p}/av/**", f"{p}/alive/**"]),
        rule("write-world", _WRITES, "ingress", [f"{p}/world/**", f"{p}/alive/world/**"]),
        rule("write-ctl", _WRITES, "ingress", [f"{p}/ctl/**", f"{p}/alive/ctl/**", f"{p}/alive/launcher/**"]),
        rule("write-reader", ("liveliness_token",), "ingress", [f"{p}/alive/reader/**", f"{p}/alive/recorder/**"]),
    ]
    subjects = [
        {"id": "s-everyone", "usernames": av_users + others},
        {"id": "s-avs", "usernames": av_users},
        {"id": "s-non-avs", "usernames": others},
        {"id": "s-world", "usernames": [WORLD_USER]},
        {"id": "s-ctl", "usernames": [CTL_USER]},
        {"id": "s-reader", "usernames": [READER_USER]},
    ]
    policies = [
        {"id": "p-read", "rules": ["read", "query", "egress-declarations"], "subjects": ["s-everyone"]},
        {"id": "p-non-av-egress", "rules": ["egress-all"], "subjects": ["s-non-avs"]},
        {"id": "p-av-egress", "rules": ["egress-av-data", "egress-av-queries"], "subjects": ["s-avs"]},
        {"id": "p-world", "rules": ["write-world"], "subjects": ["s-world"]},
        {"id": "p-ctl", "rules": ["write-ctl", "query-ctl"], "subjects": ["s-ctl"]},
        {"id": "p-reader", "rules": ["write-reader"], "subjects": ["s-reader"]},
    ]
    for av_id, user in zip(ids, av_users):
        rules.append(rule(f"write-av-{av_id}", _WRITES, "ingress", [f"{p}/av/{av_id}/**", f"{p}/alive/av/{av_id}"]))
        rules.append(
            rule(
                f"egress-sensor-{av_id}",
                ("put", "delete"),
                "egress",
                [f"{p}/world/sensor/{av_id}", f"{p}/world/sensor/{av_id}/**"],
            )
        )
        subjects.append({"id": f"s-av-{av_id}", "usernames": [user]})
        policies.append(
            {
                "id": f"p-av-{av_id}",
                "rules": [f"write-av-{av_id}", f"egress-sensor-{av_id}"],
                "subjects": [f"s-av-{av_id}"],
            }
        )
    if router_users or upstream_cert_names:
        rules.append(rule("router-in", ALL_MESSAGES, "ingress", [f"{p}/**"]))
        ids_ = []
        if router_users:
            subjects.append({"id": "s-routers-in", "usernames": list(router_users)})
            ids_.append("s-routers-in")
        if upstream_cert_names:
            for n in upstream_cert_names:
                _san([n])
            subjects.append({"id": "s-routers-out", "cert_common_names": list(upstream_cert_names)})
            ids_.append("s-routers-out")
        policies.append({"id": "p-routers", "rules": ["router-in", "egress-all"], "subjects": ids_})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# ----------------------------------------------------------------------------- secured configs


@dataclass(frozen=True)
class PkiFiles:
    """Paths of a CA and of one router's certificate and key (PEM)."""

    ca_cert: Path
    ca_key: Path
    router_cert: Path
    router_key: Path


def secured_router(
    listen: Sequence[str],
    dictionary_file: str | Path,
    pki: PkiFiles,
    av_ids: Sequence[str],
    run_id: str = "*",
    connect: Sequence[str] = (),
    router_credential: Credential | None = None,
    router_users: Sequence[str] = (),
    upstream_cert_names: Sequence[str] = (),
    lease_ms: int = LEASE_MS,
) -> dict[str, Any]:
    """A router that accepts only TLS links from authenticated users and enforces the ACL.

    ``listen`` must be ``tls/`` endpoints.  Multi-site: ``connect`` lists other routers (also
    ``tls/``); this router logs in to them with ``router_credential`` and recognises them by
    their certificate names ``upstream_cert_names``; routers connecting to this one log in with
    the user names ``router_users`` (which must be in the dictionary file).
    """
    listen = _endpoints(listen, "listen", ("tls",))
    if not listen:
        raise SecurityConfigError("listen: a secured router needs at least one tls/ endpoint")
    connect = _endpoints(connect, "connect", ("tls",))
    if connect and router_credential is None:
        raise SecurityConfigError("router_credential: needed to connect to other secured routers")
    if connect and not upstream_cert_names:
        raise SecurityConfigError(
            "upstream_cert_names: name the certificates of the routers in "
            "'connect', or the ACL denies everything they forward"
        )
    usrpwd: dict[str, Any] = {"dictionary_file": str(dictionary_file)}
    if router_credential is not None:
        usrpwd.update(user=router_credential.user, password=router_credential.password)
    transport = lease_transport(lease_ms)
    transport["link"]["protocols"] = ["tls"]
    transport["link"]["tls"] = {
        "listen_private_key": str(pki.router_key),
        "listen_certificate": str(pki.router_cert),
        "root_ca_certificate": str(pki.ca_cert),
    }
    transport["auth"] = {"usrpwd": usrpwd}
    d: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": access_control(av_ids, run_id, router_users, upstream_cert_names),
    }
    if connect:
        d["connect"] = {"endpoints": connect, **reconnect_settings(), "exit_on_failure": False, "timeout_ms": 0}
    return d


def secured_client(
    routers: Sequence[str],
    credential: Credential,
    ca_cert: str | Path,
    lease_ms: int = LEASE_MS,
    connect_timeout_ms: int = CONNECT_TIMEOUT_MS,
) -> dict[str, Any]:
    """An itsobs process joining a secured run: client mode, TLS only (server checked against
    ``ca_cert``, including its host name/IP), user/password ``credential``."""
    routers = _endpoints(routers, "connect", ("tls",))
    d = client_via_routers(routers, lease_ms, connect_timeout_ms)
    d["transport"]["link"]["protocols"] = ["tls"]
    d["transport"]["link"]["tls"] = {"root_ca_certificate": str(ca_cert)}
    d["transport"]["auth"] = {"usrpwd": {"user": credential.user, "password": credential.password}}
    return d


def to_config(d: Mapping[str, Any]):
    """A ``zenoh.Config`` from one of the dicts above."""
    import zenoh

    return zenoh.Config.from_json5(json.dumps(d))


def write_json5(path: str | Path, d: Mapping[str, Any], comment: str = "") -> Path:
    """Write a config dict as a JSON5 file (JSON plus a leading ``//`` comment block)."""
    path = Path(path)
    head = "".join(f"// {line}\n" if line else "//\n" for line in comment.splitlines())
    path.write_text(head + json.dumps(d, indent=2) + "\n")
    return path


# ----------------------------------------------------------------------------- key material


def _san(hosts: Sequence[str]) -> list[tuple[str, str]]:
    import ipaddress

    out = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            out.append(("IP", h))
        except ValueError:
            if not re.match(r"^[A-Za-z0-9.\-]+$", h):
                raise SecurityConfigError(f"router host {h!r}: not an IP address or DNS name") from None
            out.append(("DNS", h))
    return out


def generate_test_pki(
    directory: str | Path,
    hosts: Sequence[str] = ("127.0.0.1", "localhost"),
    days: int = 2,
    backend: str = "auto",
    ca: PkiFiles | None = None,
    name: str = "router",
) -> PkiFiles:
    """Create a throw-away CA and a router certificate valid for ``hosts`` (IPs or DNS names).

    The certificate's common name is ``hosts[0]``: that is the name another router's ACL uses
    to recognise this router (``upstream_cert_names``).  With ``ca`` (an earlier result), no new
    CA is made and the new router certificate (``<name>.pem``/``<name>.key``) is signed by it, so
    several routers share one CA.  ``backend``: ``"openssl"`` (the CLI, preferred when on PATH),
    ``"cryptography"``, or ``"auto"``.  Keys are P-256 in PKCS#8 PEM, mode 0600.  Nothing here
    is meant to be committed.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    check_id(name, "certificate file name")
    san = _san(hosts)
    if not san:
        raise SecurityConfigError("hosts: the router certificate needs at least one host")
    if ca is None:
        ca_cert, ca_key = directory / "ca.pem", directory / "ca.key"
    else:
        ca_cert, ca_key = ca.ca_cert, ca.ca_key
        for f in (ca_cert, ca_key):
            if not Path(f).is_file():
                raise SecurityConfigError(f"ca: {f}: no such file")
    files = PkiFiles(ca_cert, ca_key, directory / f"{name}.pem", directory / f"{name}.key")
    if backend == "auto":
        backend = "openssl" if shutil.which("openssl") else "cryptography"
    if backend == "openssl":
        if ca is None:
            _ca_openssl(files, days)
        _leaf_openssl(files, san, days)
    elif backend == "cryptography":
        try:
            import cryptography  # noqa: F401
        except ImportError:
            raise SecurityConfigError(
                "no `openssl` on PATH and the cryptography package is not installed: "
                "install one (pip install 'itsobs-mesh[secure]')"
            ) from None
        _pki_cryptography(files, san, days, new_ca=ca is None)
    else:
        raise SecurityConfigError(f"backend {backend!r}: expected auto, openssl or cryptography")
    for f in (files.ca_key, files.router_key):
        os.chmod(f, 0o600)
    return files


def _run_openssl(args: list[str]) -> None:
    proc = subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=30)
    if proc.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {proc.stderr.strip()}")


_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def _ca_openssl(files: PkiFiles, days: int) -> None:
    _run_openssl(
        [
            "req",
            "-x509",
            *_EC,
            "-keyout",
            str(files.ca_key),
            "-out",
            str(files.ca_cert),
            "-days",
            str(days),
            "-subj",
            "/CN=itsobs-mesh test CA",
            "-addext",
            "basicConstraints=critical,CA:TRUE",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
        ]
    )


def _leaf_openssl(files: PkiFiles, san: list[tuple[str, str]], days: int) -> None:
    csr, ext = files.router_cert.with_suffix(".csr"), files.router_cert.with_suffix(".ext")
    try:
        _run_openssl(["req", *_EC, "-keyout", str(files.router_key), "-out", str(csr), "-subj", f"/CN={san[0][1]}"])
        ext.write_text(
            "subjectAltName=" + ",".join(f"{k}:{v}" for k, v in san) + "\n"
            "basicConstraints=critical,CA:FALSE\n"
            "keyUsage=critical,digitalSignature,keyEncipherment\n"
            "extendedKeyUsage=serverAuth,clientAuth\n"
        )
        _run_openssl(
            [
                "x509",
                "-req",
                "-in",
                str(csr),
                "-CA",
                str(files.ca_cert),
                "-CAkey",
                str(files.ca_key),
                "-set_serial",
                str(secrets.randbits(63)),
                "-out",
                str(files.router_cert),
                "-days",
                str(days),
                "-extfile",
                str(ext),
            ]
        )
    finally:
        csr.unlink(missing_ok=True)
        ext.unlink(missing_ok=True)


def _pki_cryptography(files: PkiFiles, san: list[tuple[str, str]], days: int, new_ca: bool) -> None:
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    def write_key(path: Path, key) -> None:
        path.write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
            )
        )

    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)
    if new_ca:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "itsobs-mesh test CA")])
        ca = (
            x509.CertificateBuilder()
            .subject_name(ca_name)
            .issuer_name(ca_name)
            .public_key(ca_key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
            .sign(ca_key, hashes.SHA256())
        )
        write_key(files.ca_key, ca_key)
        files.ca_cert.write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    else:
        ca_key = serialization.load_pem_private_key(Path(files.ca_key).read_bytes(), password=None)
        ca = x509.load_pem_x509_certificate(Path(files.ca_cert).read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    alt = [x509.IPAddress(ipaddress.ip_address(v)) if k == "IP" else x509.DNSName(v) for k, v in san]
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, san[0][1])]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.SubjectAlternativeName(alt), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    write_key(files.router_key, key)
    files.router_cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


# ----------------------------------------------------------------------------- deployment kit


@dataclass(frozen=True)
class Deployment:
    """Files written by :func:`init_deployment`."""

    directory: Path
    pki: PkiFiles
    dictionary: Path
    router_config: Path
    client_configs: Mapping[str, Path]  # user name -> config file
    credentials: Mapping[str, Credential]


def init_deployment(
    directory: str | Path,
    av_ids: Sequence[str],
    router_hosts: Sequence[str],
    port: int = 7447,
    run_id: str = "*",
    listen_host: str = "0.0.0.0",
    backend: str = "auto",
) -> Deployment:
    """Write a complete secured deployment for one router into ``directory``.

    ``router_hosts``: the addresses clients use to reach the router (first one is used in the
    client configs; all go into the certificate).  Copy ``ca.pem`` and a process's own
    ``<user>.json5`` to its host; ``router.key``, ``ca.key`` and ``credentials.txt`` stay on the
    router host.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if not router_hosts:
        raise SecurityConfigError("router_hosts: give the address agents use to reach the router")
    pki = generate_test_pki(directory, router_hosts, days=365, backend=backend)
    creds = make_credentials(av_ids)
    dictionary = write_dictionary(directory / "credentials.txt", creds.values())
    host = router_hosts[0]
    endpoint = f"tls/[{host}]:{port}" if ":" in host else f"tls/{host}:{port}"
    router = secured_router([f"tls/{listen_host}:{port}"], dictionary, pki, av_ids, run_id)
    router_path = write_json5(
        directory / "router.json5",
        router,
        "itsobs-mesh secured router (generated by itsobs-mesh security init).\n"
        "Run: itsobs-mesh router --config router.json5",
    )
    clients = {}
    for user, cred in creds.items():
        conf = secured_client([endpoint], cred, directory / "ca.pem")
        clients[user] = write_json5(
            directory / f"{user}.json5",
            conf,
            f"itsobs-mesh secured client config for user {user!r}.\n"
            f"Contains this process's password: keep it on its own host, mode 0600.",
        )
        os.chmod(clients[user], 0o600)
    return Deployment(directory, pki, dictionary, router_path, clients, creds)
