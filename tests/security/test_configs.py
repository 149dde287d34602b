"""The shipped files themselves: certificates that zenoh accepts, configs that zenoh parses."""
import json
import subprocess

import pytest

from .zsec import CONFIG_DIR, SECRETS_DIR, passwords, render

SHIPPED = sorted(p.name for p in CONFIG_DIR.glob("*.json5"))


def x509_text(path) -> str:
    return subprocess.run(["openssl", "x509", "-in", str(path), "-noout", "-text"], check=True,
                          capture_output=True, text=True).stdout


def test_make_certs_writes_v3_certificates_signed_by_its_ca(pki):
    for who, cn in (("service", "bslam-service"), ("vehicle", "bslam-vehicle"), ("viewer", "bslam-viewer")):
        text = x509_text(pki / f"{who}.pem")
        assert "Version: 3" in text, who  # v1 certificates are refused by zenoh (rustls/webpki)
        assert f"CN = {cn}" in text, who
        assert "TLS Web Client Authentication" in text, who  # mTLS client certificates need it
        verify = subprocess.run(["openssl", "verify", "-CAfile", str(pki / "ca.pem"), str(pki / f"{who}.pem")],
                                capture_output=True, text=True)
        assert verify.returncode == 0, verify.stdout + verify.stderr
        assert (pki / f"{who}-key.pem").stat().st_mode & 0o077 == 0  # private keys: owner only
    service = x509_text(pki / "service.pem")
    assert "TLS Web Server Authentication" in service
    assert "DNS:localhost" in service and "IP Address:127.0.0.1" in service


def test_make_certs_writes_fresh_random_passwords(pki, other_pki):
    pw, other = passwords(pki), passwords(other_pki)
    assert set(pw) == {"bslam-service", "bslam-vehicle", "bslam-viewer"}
    assert all(len(p) >= 32 for p in pw.values()) and len(set(pw.values())) == 3
    assert not set(pw.values()) & set(other.values())
    for user, p in pw.items():
        assert (pki / f"{user}.password").read_text().strip() == p


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_config_parses_in_installed_zenoh(name, pki, tmp_path):
    import zenoh

    conf = zenoh.Config.from_file(str(render(name, pki, tmp_path)))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("adminspace/enabled")) is False
    text = (CONFIG_DIR / name).read_text()
    assert "BEGIN" not in text and "_pem" not in text  # no key material inline: paths only
    if name.startswith("service-"):
        assert SECRETS_DIR + "/" in text  # secrets come from the mounted directory


def test_the_two_acl_configs_hold_the_same_policy(pki, tmp_path):
    import zenoh

    acls = {}
    for name, field in (("service-acl-usrpwd.json5", "usernames"), ("service-acl-mtls.json5", "cert_common_names")):
        conf = zenoh.Config.from_file(str(render(name, pki, tmp_path)))
        acl = json.loads(conf.get_json("access_control"))
        assert acl["enabled"] is True and acl["default_permission"] == "deny"
        subjects = {s["id"]: s[field] for s in acl["subjects"]}
        assert subjects == {"vehicle": ["bslam-vehicle"], "service": ["bslam-service"], "viewer": ["bslam-viewer"]}
        acls[name] = (acl["rules"], acl["policies"])
    (a, b) = acls.values()
    assert a == b
    rules = {r["id"]: r for r in a[0]}
    assert rules["publish-inputs"]["key_exprs"] == ["bslam/*/imu", "bslam/*/bearings", "bslam/*/camera/**", "bslam/*/odometry"]
    viewer = next(p for p in a[1] if p["id"] == "viewer")
    assert set(viewer["rules"]) == {"read-requests", "read-deliveries"}
