"""common.security: the CA, per-identity certificates and the zenoh configuration fragments."""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from nabrt.common import security as sec
from nabrt.common.zenoh_runtime import load_zenoh_file

REPO = Path(__file__).resolve().parents[1]
IDS = [
    "router-a",
    "replay",
    "predictor-0",
    "negotiation-0",
    "arbiter-0",
    "arbiter-1",
    "reachability-0",
    "verdicts-0",
    "reader",
]


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_init_issues_a_ca_and_one_p256_certificate_per_identity(tmp_path: Path) -> None:
    state = sec.init_state(tmp_path / "s", IDS, hosts=["hosta.example", "10.0.0.5"])
    assert sorted(state.identities) == sorted(IDS)
    ca = _cert(state.ca_cert)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name, ident in state.identities.items():
        assert ident.role == name.split("-")[0]
        cert = _cert(ident.cert)
        assert [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == [name]
        cert.verify_directly_issued_by(ca)
        key = serialization.load_pem_private_key(ident.key.read_bytes(), password=None)
        assert isinstance(key, ec.EllipticCurvePrivateKey) and key.curve.name == "secp256r1"
        assert stat.S_IMODE(ident.key.stat().st_mode) == 0o600
    assert stat.S_IMODE((state.root / "ca.key").stat().st_mode) == 0o600
    router = _cert(state.identity("router-a").cert)
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "hosta.example"}
    assert set(san.get_values_for_type(x509.IPAddress)) == {
        ipaddress.ip_address("127.0.0.1"),
        ipaddress.ip_address("10.0.0.5"),
    }


def test_init_is_idempotent_and_reissues_what_is_invalid(tmp_path: Path) -> None:
    root = tmp_path / "s"
    first = sec.init_state(root, ["router-a", "arbiter-0", "reader"])
    before = {p.name: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    sec.init_state(root, ["router-a", "arbiter-0", "reader"])
    assert {p.name: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()} == before
    # adding an identity leaves the others alone
    sec.init_state(root, ["reader", "verdicts-0"])
    assert first.identity("reader").cert.read_bytes() == before["reader.pem"]
    assert (root / "identities" / "verdicts-0.pem").exists()
    # a certificate that does not match its key, or one signed by another CA, is reissued
    other = sec.init_state(tmp_path / "other", ["arbiter-0"])
    (root / "identities" / "arbiter-0.pem").write_bytes(other.identity("arbiter-0").cert.read_bytes())
    (root / "identities" / "reader.key").write_bytes(other.identity("arbiter-0").key.read_bytes())
    sec.init_state(root, ["router-a", "arbiter-0", "reader"])
    ca = _cert(root / "ca.pem")
    _cert(root / "identities" / "arbiter-0.pem").verify_directly_issued_by(ca)
    assert (root / "identities" / "arbiter-0.pem").read_bytes() != other.identity(
        "arbiter-0"
    ).cert.read_bytes()
    assert (root / "identities" / "reader.pem").read_bytes() != before["reader.pem"]
    assert (root / "identities" / "router-a.pem").read_bytes() == before["router-a.pem"]


def test_an_expiring_ca_is_replaced_and_every_identity_reissued(tmp_path: Path) -> None:
    root = tmp_path / "s"
    sec.init_state(root, ["arbiter-0"])
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "nabrt CA")])
    now = dt.datetime.now(dt.UTC)
    short = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(1)
        .not_valid_before(now - dt.timedelta(days=1))
        .not_valid_after(now + dt.timedelta(days=2))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(key, hashes.SHA256())
    )
    (root / "ca.pem").write_bytes(short.public_bytes(serialization.Encoding.PEM))
    (root / "ca.key").write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
    )
    state = sec.init_state(root, ["arbiter-0"])
    ca = _cert(state.ca_cert)
    assert ca.not_valid_after_utc > now + dt.timedelta(days=365)
    _cert(state.identity("arbiter-0").cert).verify_directly_issued_by(ca)


@pytest.mark.parametrize("bad", ["", "Arbiter-0", "boss-1", "arbiter 0", "arbiter/0", "a" * 70, "-x"])
def test_bad_identity_names_are_refused(tmp_path: Path, bad: str) -> None:
    with pytest.raises(sec.SecurityError, match="identity"):
        sec.init_state(tmp_path / "s", [bad])
    assert not (tmp_path / "s" / "ca.pem").exists()


def test_a_state_dir_without_ca_or_identity_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(sec.SecurityError, match="no certificate authority"):
        sec.load_state(tmp_path)
    state = sec.init_state(tmp_path / "s", ["reader"])
    with pytest.raises(sec.SecurityError, match="no certificate for identity 'arbiter-9'.*security init"):
        sec.write_zenoh_config(state.root, "arbiter-9")
    with pytest.raises(sec.SecurityError, match="not a router"):
        sec.router_fragment(state, "reader")


def test_fragments_are_valid_zenoh_config(tmp_path: Path) -> None:
    state = sec.init_state(tmp_path / "s", IDS)
    for name in IDS:
        conf = zenoh.Config()
        for key, value in sec.zenoh_overrides(state.root, name).items():
            conf.insert_json5(key, json.dumps(value))  # zenoh refuses a bad key or value here
        path = sec.write_zenoh_config(state.root, name)
        loaded = load_zenoh_file(path)
        tls = json.loads(loaded.get_json("transport/link/tls"))
        assert tls["root_ca_certificate"] == str(state.ca_cert)
        assert tls["connect_certificate"] == str(state.identity(name).cert)
        assert tls["enable_mtls"] is True
        acl = json.loads(loaded.get_json("access_control"))
        if name.startswith("router"):
            assert tls["listen_certificate"] == str(state.identity(name).cert)
            assert acl["enabled"] is True and acl["default_permission"] == "deny"
        else:
            assert acl["enabled"] is False and tls["listen_certificate"] is None


def _allowed(acl: dict, subject: str) -> set[tuple[str, str, str]]:
    rules = {r["id"]: r for r in acl["rules"]}
    (policy,) = [p for p in acl["policies"] if subject in p["subjects"]]
    out = set()
    for rid in policy["rules"]:
        r = rules[rid]
        assert r["permission"] == "allow"
        for flow in r["flows"]:
            out |= {(flow, m, k) for m in r["messages"] for k in r["key_exprs"]}
    return out


def test_access_rules_per_role(tmp_path: Path) -> None:
    state = sec.init_state(tmp_path / "s", IDS)
    acl = sec.access_control(state)
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects["arbiter"] == ["arbiter-0", "arbiter-1"] and subjects["reader"] == ["reader"]

    def ingress(role: str) -> set[tuple[str, str]]:
        return {(m, k) for f, m, k in _allowed(acl, role) if f == "ingress"}

    puts = {role: {k for m, k in ingress(role) if m == "put"} for role in subjects if role != "router"}
    assert puts["arbiter"] == {"nabrt/*/verdict/**"}
    assert puts["replay"] == {"nabrt/*/frames/**", "nabrt/*/plan/**", "nabrt/*/control"}
    assert puts["predictor"] == {"nabrt/*/pred/**"} and puts["negotiation"] == {"nabrt/*/nego/**"}
    assert puts["reachability"] == set() and puts["verdicts"] == set() and puts["reader"] == set()
    assert ingress("reader") == {
        ("declare_subscriber", "nabrt/*/verdict/**"),
        ("query", "nabrt/*/verdicts/**"),
        ("query", "@nabrt/verdicts/runs"),
    }
    assert ("query", "nabrt/*/claim") in ingress("replay")  # only the replay claims runs
    assert ("declare_queryable", "nabrt/*/claim") in ingress("verdicts")
    assert ("declare_queryable", "nabrt/*/verdicts/**") in ingress("verdicts")
    assert ("declare_queryable", "@nabrt/brt/*/lookup") in ingress("reachability")
    # each worker's own lookup key (the arbiter addresses one worker per batch)
    assert ("declare_queryable", "@nabrt/brt/*/lookup/*") in ingress("reachability")
    assert ("query", "@nabrt/brt/*/lookup/*") in ingress("arbiter")


def test_tls_endpoint() -> None:
    assert sec.tls_endpoint("tcp/127.0.0.1:7447") == "tls/127.0.0.1:7447"
    assert sec.tls_endpoint("tls/localhost:7447") == "tls/localhost:7447"
    with pytest.raises(sec.SecurityError):
        sec.tls_endpoint("udp/127.0.0.1:7447")


def test_cli_init_and_config(tmp_path: Path) -> None:
    root = tmp_path / "s"
    run = [sys.executable, "-m", "nabrt", "security"]
    out = subprocess.run(
        [*run, "init", "--state-dir", str(root), "--identities", "router-a", "arbiter-0", "--host", "hosta"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert (root / "zenoh" / "router-a.json5").exists() and (root / "zenoh" / "arbiter-0.json5").exists()
    out = subprocess.run(
        [*run, "config", "--state-dir", str(root), "--identity", "arbiter-0"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0 and out.stdout.strip() == str(root / "zenoh" / "arbiter-0.json5")
    out = subprocess.run(
        [*run, "init", "--state-dir", str(root), "--identities", "boss"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and out.stderr.startswith("nabrt security: identity 'boss'")


def test_secure_config_sets_the_file_and_tls_endpoints(tmp_path: Path) -> None:
    from nabrt.common.config import load_config

    state = sec.init_state(tmp_path / "s", ["arbiter-0"])
    cfg = load_config(
        env={}, overrides={"zenoh.connect": ["tcp/127.0.0.1:7001"], "zenoh.listen": ["tcp/127.0.0.1:7001"]}
    )
    out = sec.secure_config(cfg, state.root, "arbiter-0")
    assert out.zenoh.config_file == str(state.root / "zenoh" / "arbiter-0.json5")
    assert out.zenoh.connect == ("tls/127.0.0.1:7001",) and out.zenoh.listen == ("tls/127.0.0.1:7001",)
    assert json.loads(
        load_zenoh_file(out.zenoh.config_file).get_json("transport/link/tls/connect_certificate")
    ) == str(state.identity("arbiter-0").cert)
