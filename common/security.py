"""Certificates, TLS and access control for a secured stack (issue 16).

A *state dir* holds one certificate authority and one certificate per identity; an identity is
a name that doubles as the certificate's common name (CN) and starts with its role:
``router-a``, ``replay``, ``predictor-0``, ``arbiter-hostb-1``, ``reader-alice`` (roles:
:data:`ROLES`). Every key is EC P-256, written with mode 0600::

    <state dir>/ca.pem  ca.key
    <state dir>/identities/<identity>.pem  <identity>.key
    <state dir>/zenoh/<identity>.json5       (written by write_zenoh_config)

:func:`init_state` is idempotent: it keeps a valid CA and valid certificates and only issues
what is missing, expired, or not signed by the CA. Router certificates carry subjectAltNames
``localhost`` and ``127.0.0.1`` (plus any ``hosts`` given), so a router can listen on
``tls/127.0.0.1:PORT`` and other routers and clients verify it.

Zenoh configuration (zenoh 1.10 key names, checked by ``zenoh.Config.insert_json5``):

- a router (:func:`router_fragment`) serves TLS with client certificates required (mTLS),
  presents its own certificate when it connects to other routers, and enforces
  :func:`access_control`;
- a client (:func:`client_fragment`) trusts the CA and presents its identity's certificate.

Access control is a whitelist (``default_permission: "deny"``) applied by each router to the
messages its clients send it (``ingress``); what a router sends to a client (``egress``) is
allowed, since a client receives only what its allowed declarations (subscribers, queries)
asked for. Routers allow each other everything (each router filters its own clients). The
rights of each role are :data:`ROLE_RIGHTS`: only arbiters put verdicts, only the replay puts
frames, plans and run markers (and claims runs at the verdict store, ``nabrt/*/claim``), each
service puts only its own stage's outputs, and a reader may only query the verdict store (and its
run list) and subscribe to verdicts. An identity whose CN is not in the
state dir (or a role not listed) gets nothing.

Wiring (phase B): ``path = write_zenoh_config(state_dir, "arbiter-0")`` then run the worker
with ``-c path`` (or ``cfg.replace({"zenoh.config_file": str(path)})``) and ``tls/`` endpoints
(:func:`tls_endpoint`); :func:`secure_config` does both to a Config; :func:`zenoh_overrides`
gives the same settings as ``{key: value}``.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from nabrt.common import keys
from nabrt.common.config import Config

__all__ = [
    "ROLES",
    "ROLE_RIGHTS",
    "SecurityError",
    "Identity",
    "SecurityState",
    "role_of",
    "init_state",
    "load_state",
    "access_control",
    "router_fragment",
    "client_fragment",
    "fragment_for",
    "zenoh_overrides",
    "write_zenoh_config",
    "tls_endpoint",
    "secure_config",
]

ROLES: tuple[str, ...] = (
    "router",
    "replay",
    "predictor",
    "negotiation",
    "arbiter",
    "reachability",
    "verdicts",
    "reader",
)
DEFAULT_HOSTS: tuple[str, ...] = ("localhost", "127.0.0.1")
CA_DAYS = 3650
LEAF_DAYS = 825
RENEW_BEFORE = _dt.timedelta(days=30)
_NAME = re.compile(r"^[a-z][a-z0-9_.-]{0,62}$")


class SecurityError(ValueError):
    """A state dir, identity or certificate is missing or malformed."""


# --- access rights -------------------------------------------------------------------------------

# (message kinds, key expressions) a role may send to its router. The patterns are the ones the
# services declare (keys.all_runs, keys.lookup, keys.alive_all, keys.stats_all).
_RUNTIME: tuple[tuple[tuple[str, ...], tuple[str, ...]], ...] = (
    (("liveliness_token", "declare_liveliness_subscriber", "liveliness_query"), ("@nabrt/alive/**",)),
    (("declare_queryable", "reply", "query"), ("@nabrt/svc/**",)),
)
_PUT = ("put", "delete")
_SUB = ("declare_subscriber",)
_GET = ("query",)
_SERVE = ("declare_queryable", "reply")
#: every reachability worker's own lookup key (``keys.lookup_worker``), where the arbiter sends its batches
_LOOKUP_WORKERS = f"{keys.lookup(keys.ANY)}/{keys.ANY}"

ROLE_RIGHTS: Mapping[str, tuple[tuple[tuple[str, ...], tuple[str, ...]], ...]] = {
    "replay": _RUNTIME
    + (
        (_PUT, (keys.all_runs("frames"), keys.all_runs("plan"), keys.all_runs("control"))),
        (_SERVE, (keys.all_runs("control"),)),
        (_SUB, (keys.all_runs("verdict"),)),
        (_GET, (keys.all_runs("verdicts"), keys.all_runs("claim"), keys.verdict_runs())),
    ),
    "predictor": _RUNTIME
    + (
        (_PUT, (keys.all_runs("pred"),)),
        (_SUB, (keys.all_runs("frames"), keys.all_runs("control"), keys.all_runs("plan"))),
    ),
    "negotiation": _RUNTIME
    + (
        (_PUT, (keys.all_runs("nego"),)),
        (
            _SUB,
            (keys.all_runs("frames"), keys.all_runs("control"), keys.all_runs("pred"), keys.all_runs("plan")),
        ),
    ),
    "arbiter": _RUNTIME
    + (
        (_PUT, (keys.all_runs("verdict"),)),
        (
            _SUB,
            (
                keys.all_runs("frames"),
                keys.all_runs("control"),
                keys.all_runs("plan"),
                keys.all_runs("pred"),
                keys.all_runs("nego"),
                keys.all_runs("verdict"),
            ),
        ),
        (_GET, (keys.lookup(keys.ANY), _LOOKUP_WORKERS, keys.all_runs("control"))),
    ),
    "reachability": _RUNTIME + ((_SERVE, (keys.lookup(keys.ANY), _LOOKUP_WORKERS)),),
    "verdicts": _RUNTIME
    + (
        (
            _SUB,
            (
                keys.all_runs("frames"),
                keys.all_runs("control"),
                keys.all_runs("plan"),
                keys.all_runs("verdict"),
            ),
        ),
        (_SERVE, (keys.all_runs("verdicts"), keys.all_runs("claim"), keys.verdict_runs())),
    ),
    "reader": (
        (_SUB, (keys.all_runs("verdict"),)),
        (_GET, (keys.all_runs("verdicts"), keys.verdict_runs())),
    ),
}


def role_of(identity: str) -> str:
    """The role an identity name starts with (``arbiter-0`` → ``arbiter``); SecurityError if none."""
    if not isinstance(identity, str) or not _NAME.match(identity):
        raise SecurityError(
            f"identity {identity!r}: expected lower-case letters, digits, '-', '_' "
            f"or '.', starting with a letter (at most 63 characters)"
        )
    head = identity.split("-", 1)[0]
    if head not in ROLES:
        raise SecurityError(
            f"identity {identity!r}: must start with a role ({', '.join(ROLES)}), e.g. arbiter-0"
        )
    return head


# --- certificates --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Identity:
    """One issued identity: its name (= certificate CN), role and files."""

    name: str
    role: str
    cert: Path
    key: Path


@dataclass(frozen=True)
class SecurityState:
    """A state dir's CA and identities (see :func:`init_state`)."""

    root: Path
    ca_cert: Path
    identities: Mapping[str, Identity]

    def identity(self, name: str) -> Identity:
        if name not in self.identities:
            known = ", ".join(sorted(self.identities)) or "none"
            raise SecurityError(
                f"{self.root}: no certificate for identity {name!r} (issued: {known}); "
                f"run `nabrt security init --state-dir {self.root} --identities {name}`"
            )
        return self.identities[name]

    def names(self, role: str) -> list[str]:
        return sorted(n for n, i in self.identities.items() if i.role == role)


def _now() -> _dt.datetime:
    return _dt.datetime.now(_dt.UTC)


def _write_private(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def _write_public(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise SecurityError(f"{path}: not an unencrypted PEM private key ({exc})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise SecurityError(f"{path}: not an EC private key")
    return key


def _load_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError as exc:
        raise SecurityError(f"{path}: not a PEM certificate ({exc})") from None


def _same_key(cert: x509.Certificate, key: ec.EllipticCurvePrivateKey) -> bool:
    fmt = (serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)
    return bool(cert.public_key().public_bytes(*fmt) == key.public_key().public_bytes(*fmt))


def _valid_now(cert: x509.Certificate) -> bool:
    now = _now()
    return cert.not_valid_before_utc <= now and now + RENEW_BEFORE < cert.not_valid_after_utc


def _subject(common_name: str) -> x509.Name:
    return x509.Name(
        [
            x509.NameAttribute(NameOID.COMMON_NAME, common_name),
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, "nabrt"),
        ]
    )


def _builder(
    subject: x509.Name,
    issuer: x509.Name,
    key: ec.EllipticCurvePrivateKey,
    now: _dt.datetime,
    not_after: _dt.datetime,
    *,
    ca: bool,
) -> x509.CertificateBuilder:
    """A certificate for ``key``, valid from 5 minutes before ``now``: a CA (no intermediates; it
    signs certificates and CRLs) or a leaf (it only signs)."""
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=ca, path_length=0 if ca else None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=ca,
                crl_sign=ca,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
    )


def _ensure_ca(root: Path) -> tuple[x509.Certificate, ec.EllipticCurvePrivateKey, bool]:
    cert_p, key_p = root / "ca.pem", root / "ca.key"
    if cert_p.exists() and key_p.exists():
        cert, key = _load_cert(cert_p), _load_key(key_p)
        if _same_key(cert, key) and _valid_now(cert):
            return cert, key, False
    key = ec.generate_private_key(ec.SECP256R1())
    name = _subject("nabrt CA")
    now = _now()
    cert = (
        _builder(name, name, key, now, now + _dt.timedelta(days=CA_DAYS), ca=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    _write_private(key_p, _key_pem(key))
    _write_public(cert_p, cert.public_bytes(serialization.Encoding.PEM))
    return cert, key, True


def _san_entries(hosts: Iterable[str]) -> list[x509.GeneralName]:
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def _leaf_ok(cert_p: Path, key_p: Path, name: str, ca: x509.Certificate, hosts: Sequence[str]) -> bool:
    if not (cert_p.exists() and key_p.exists()):
        return False
    try:
        cert, key = _load_cert(cert_p), _load_key(key_p)
    except SecurityError:
        return False
    if not (_same_key(cert, key) and _valid_now(cert) and cert.issuer == ca.subject):
        return False
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        return False
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if [a.value for a in cns] != [name]:
        return False
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return not hosts
    return set(_san_entries(hosts)) <= set(san)


def _issue(
    root: Path, name: str, ca: x509.Certificate, ca_key: ec.EllipticCurvePrivateKey, hosts: Sequence[str]
) -> None:
    key = ec.generate_private_key(ec.SECP256R1())
    now = _now()
    not_after = min(now + _dt.timedelta(days=LEAF_DAYS), ca.not_valid_after_utc)
    builder = (
        _builder(_subject(name), ca.subject, key, now, not_after, ca=False)
        # a router is a server to its clients and a client of the other routers
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
            critical=False,
        )
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
    )
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName(_san_entries(hosts)), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())
    ids = root / "identities"
    _write_private(ids / f"{name}.key", _key_pem(key))
    _write_public(ids / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))


def init_state(
    state_dir: str | os.PathLike[str], identities: Iterable[str], *, hosts: Sequence[str] = ()
) -> SecurityState:
    """Create (or complete) the state dir: a CA and a certificate for every identity in
    ``identities`` (names start with a role, :func:`role_of`). Valid existing files are kept;
    a CA that is replaced (invalid or expiring) invalidates and reissues every identity.
    Router certificates get SANs ``localhost``, ``127.0.0.1`` and ``hosts``."""
    names = list(dict.fromkeys(identities))
    for n in names:
        role_of(n)
    for h in hosts:
        if not isinstance(h, str) or not h or any(c.isspace() for c in h):
            raise SecurityError(f"host {h!r}: expected a host name or IP address")
    root = Path(state_dir).expanduser()
    if not root.exists():
        root.mkdir(parents=True, mode=0o700)
    (root / "identities").mkdir(exist_ok=True)
    ca, ca_key, _ = _ensure_ca(root)
    for n in names:
        leaf_hosts = tuple(dict.fromkeys((*DEFAULT_HOSTS, *hosts))) if role_of(n) == "router" else ()
        if not _leaf_ok(
            root / "identities" / f"{n}.pem", root / "identities" / f"{n}.key", n, ca, leaf_hosts
        ):
            _issue(root, n, ca, ca_key, leaf_hosts)
    return load_state(root)


def load_state(state_dir: str | os.PathLike[str]) -> SecurityState:
    """The CA and every identity issued in ``state_dir`` (SecurityError when there is no CA)."""
    root = Path(state_dir).expanduser()
    ca_cert = root / "ca.pem"
    if not ca_cert.exists():
        raise SecurityError(
            f"{root}: no certificate authority (ca.pem); run "
            f"`nabrt security init --state-dir {root} --identities ...`"
        )
    found: dict[str, Identity] = {}
    for pem in sorted((root / "identities").glob("*.pem")):
        name = pem.stem
        try:
            role = role_of(name)
        except SecurityError:
            continue
        keyfile = pem.with_suffix(".key")
        found[name] = Identity(name, role, pem, keyfile)
    return SecurityState(root, ca_cert, found)


# --- zenoh configuration -------------------------------------------------------------------------


def access_control(state: SecurityState) -> dict[str, Any]:
    """The routers' ``access_control`` section for every identity issued in ``state``."""
    rules: list[dict[str, Any]] = [
        {
            "id": "egress",
            "permission": "allow",
            "flows": ["egress"],
            "key_exprs": ["**", "@nabrt/**"],
            "messages": [
                "put",
                "delete",
                "declare_subscriber",
                "query",
                "declare_queryable",
                "reply",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
        },
        {
            "id": "router",
            "permission": "allow",
            "flows": ["ingress"],
            "key_exprs": ["**", "@nabrt/**"],
            "messages": [
                "put",
                "delete",
                "declare_subscriber",
                "query",
                "declare_queryable",
                "reply",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
        },
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in ROLES:
        names = state.names(role)
        if not names:
            continue
        subjects.append({"id": role, "cert_common_names": names})
        if role == "router":
            policies.append({"id": "router", "rules": ["egress", "router"], "subjects": [role]})
            continue
        ids = ["egress"]
        for i, (messages, key_exprs) in enumerate(ROLE_RIGHTS[role]):
            rid = f"{role}-{i}"
            rules.append(
                {
                    "id": rid,
                    "permission": "allow",
                    "flows": ["ingress"],
                    "messages": list(messages),
                    "key_exprs": list(key_exprs),
                }
            )
            ids.append(rid)
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _tls(state: SecurityState, ident: Identity, *, server: bool) -> dict[str, Any]:
    tls: dict[str, Any] = {
        "root_ca_certificate": str(state.ca_cert),
        "connect_certificate": str(ident.cert),
        "connect_private_key": str(ident.key),
        "enable_mtls": True,
    }
    if server:
        tls["listen_certificate"] = str(ident.cert)
        tls["listen_private_key"] = str(ident.key)
    return tls


def router_fragment(state: SecurityState, identity: str) -> dict[str, Any]:
    """Zenoh config (nested dict) of a TLS router ``identity``: listens with mTLS (client
    certificates required), connects to other routers with its own certificate, and enforces
    :func:`access_control`. Endpoints are not part of it (``zenoh.listen``/``zenoh.connect``
    with ``tls/`` endpoints: :func:`tls_endpoint`)."""
    ident = state.identity(identity)
    if ident.role != "router":
        raise SecurityError(f"identity {identity!r} is a {ident.role}, not a router")
    return {
        "transport": {"link": {"tls": _tls(state, ident, server=True)}},
        "access_control": access_control(state),
    }


def client_fragment(state: SecurityState, identity: str) -> dict[str, Any]:
    """Zenoh config (nested dict) of a TLS client presenting ``identity``'s certificate."""
    ident = state.identity(identity)
    return {"transport": {"link": {"tls": _tls(state, ident, server=False)}}}


def fragment_for(state: SecurityState, identity: str) -> dict[str, Any]:
    """:func:`router_fragment` for a router identity, else :func:`client_fragment`."""
    if state.identity(identity).role == "router":
        return router_fragment(state, identity)
    return client_fragment(state, identity)


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, dict) and prefix.count("/") < 2 and prefix != "access_control":
        for k, v in value.items():
            _flatten(f"{prefix}/{k}" if prefix else k, v, out)
    else:
        out[prefix] = value


def zenoh_overrides(state_dir: str | os.PathLike[str], identity: str) -> dict[str, Any]:
    """``{zenoh config key: value}`` for ``identity`` (``transport/link/tls`` and, for a router,
    ``access_control``), ready for ``zenoh.Config.insert_json5(key, json.dumps(value))``."""
    out: dict[str, Any] = {}
    _flatten("", fragment_for(load_state(state_dir), identity), out)
    return out


def write_zenoh_config(state_dir: str | os.PathLike[str], identity: str) -> Path:
    """Write ``<state dir>/zenoh/<identity>.json5`` (JSON, which is JSON5) for ``identity`` and
    return its path: pass it to a process with ``-c`` (``--zenoh-config``) or as the config key
    ``zenoh.config_file``. Rewritten on every call, so a router's ACL lists every identity
    issued so far (restart the routers after issuing new ones: zenoh reads ACLs at start)."""
    state = load_state(state_dir)
    doc = fragment_for(state, identity)
    folder = state.root / "zenoh"
    folder.mkdir(exist_ok=True)
    path = folder / f"{identity}.json5"
    _write_public(path, (json.dumps(doc, indent=2) + "\n").encode())
    return path


def tls_endpoint(endpoint: str) -> str:
    """``tcp/HOST:PORT`` → ``tls/HOST:PORT`` (a ``tls/`` endpoint is returned unchanged)."""
    proto, sep, rest = str(endpoint).partition("/")
    if not sep or not rest or proto not in ("tcp", "tls"):
        raise SecurityError(f"endpoint {endpoint!r}: expected tcp/HOST:PORT or tls/HOST:PORT")
    return f"tls/{rest}"


def secure_config(cfg: Config, state_dir: str | os.PathLike[str], identity: str) -> Config:
    """``cfg`` for a process running as ``identity``: ``zenoh.config_file`` set to its
    :func:`write_zenoh_config` file and every ``tcp/`` endpoint of ``zenoh.connect`` and
    ``zenoh.listen`` made ``tls/`` (the one call ``nabrt up --secure`` needs per process)."""
    path = write_zenoh_config(state_dir, identity)
    return cfg.replace(
        {
            "zenoh.config_file": str(path),
            "zenoh.connect": [tls_endpoint(e) for e in cfg.zenoh.connect],
            "zenoh.listen": [tls_endpoint(e) for e in cfg.zenoh.listen],
        }
    )
