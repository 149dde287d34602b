"""Authentication with the shipped service configs: mutual TLS and user/password.

A listener session opened from the shipped file (as service/session.py opens it: file, then
mode, scouting and endpoints inserted) plays the service; other sessions try to connect.
"""
import time

import pytest

from .zsec import (SETTLE, Inbox, close_all, free_port, open_file, open_plain, passwords, put_until_received, render,
                   tls_identity, usrpwd_identity)

IMU = "bslam/v1/imu"


# --- mutual TLS ----------------------------------------------------------------------------------
@pytest.fixture
def mtls_service(pki, tmp_path):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    svc = open_file(render("service-mtls.json5", pki, tmp_path), "peer", listen=[endpoint])
    inbox = Inbox(svc, IMU)
    yield endpoint, inbox
    close_all(svc)


def test_mtls_admits_a_client_with_a_certificate_of_the_ca(mtls_service, pki, tmp_path):
    endpoint, inbox = mtls_service
    vehicle = open_file(render("client-vehicle-mtls.json5", pki, tmp_path), "client", connect=[endpoint])
    try:
        assert put_until_received(vehicle, IMU, b"vehicle", inbox)
    finally:
        close_all(vehicle)


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_mtls_refuses_a_session_without_a_certificate(mtls_service, pki, mode):
    """TLS with the right CA but no client certificate: a client cannot open its session;
    a peer opens (peers retry in the background) but nothing it puts arrives."""
    endpoint, inbox = mtls_service
    no_cert = {"transport/link/tls/root_ca_certificate": str(pki / "ca.pem")}
    if mode == "client":
        with pytest.raises(Exception, match="Unable to connect"):
            open_plain("client", connect=[endpoint], **no_cert)
        return
    peer = open_plain("peer", connect=[endpoint], **no_cert)
    try:
        for _ in range(10):
            peer.put(IMU, b"intruder")
            time.sleep(0.05)
        time.sleep(SETTLE)
        assert inbox.payloads() == []
    finally:
        close_all(peer)


def test_mtls_refuses_a_certificate_from_another_ca(mtls_service, pki, other_pki):
    """Same CN (bslam-vehicle), same CA name, different CA key: refused. (The outsider trusts
    the real CA, so the failure is the service refusing the client certificate.)"""
    endpoint, _ = mtls_service
    forged = tls_identity(other_pki, "vehicle")
    forged["transport/link/tls/root_ca_certificate"] = str(pki / "ca.pem")
    with pytest.raises(Exception, match="Unable to connect"):
        open_plain("client", connect=[endpoint], **forged)


def test_mtls_refuses_plain_tcp_to_the_tls_port(mtls_service):
    endpoint, _ = mtls_service
    with pytest.raises(Exception, match="Unable to connect"):
        open_plain("client", connect=[endpoint.replace("tls/", "tcp/")])


def test_mtls_config_refuses_to_listen_in_clear(pki, tmp_path):
    """The service's default zenoh.listen is tcp/...: with the mTLS config it must fail at start
    rather than serve unencrypted (transport/link/protocols admits only tls)."""
    with pytest.raises(Exception, match="Unsupported protocol: tcp"):
        open_file(render("service-mtls.json5", pki, tmp_path), "peer", listen=[f"tcp/127.0.0.1:{free_port()}"])


def test_mtls_client_checks_the_service_certificate(pki, other_pki, tmp_path):
    """A listener with a certificate from another CA (an impostor service) is not trusted."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    (tmp_path / "impostor").mkdir()
    impostor = open_file(render("service-mtls.json5", other_pki, tmp_path / "impostor"), "peer", listen=[endpoint])
    try:
        with pytest.raises(Exception, match="Unable to connect"):
            open_file(render("client-vehicle-mtls.json5", pki, tmp_path), "client", connect=[endpoint])
    finally:
        close_all(impostor)


# --- user/password -------------------------------------------------------------------------------
@pytest.fixture
def usrpwd_service(pki, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    svc = open_file(render("service-usrpwd.json5", pki, tmp_path), "peer", listen=[endpoint])
    inbox = Inbox(svc, IMU)
    yield endpoint, inbox
    close_all(svc)


def test_usrpwd_admits_a_user_of_the_dictionary(usrpwd_service, pki, tmp_path):
    endpoint, inbox = usrpwd_service
    pw = passwords(pki)["bslam-vehicle"]
    vehicle = open_file(render("client-usrpwd.json5", pki, tmp_path), "client", connect=[endpoint],
                        **usrpwd_identity("bslam-vehicle", pw))
    try:
        assert put_until_received(vehicle, IMU, b"vehicle", inbox)
    finally:
        close_all(vehicle)


@pytest.mark.parametrize("identity", ["none", "wrong-password", "unknown-user", "placeholder"])
def test_usrpwd_refuses_a_client_without_valid_credentials(usrpwd_service, pki, tmp_path, identity):
    endpoint, _ = usrpwd_service
    pw = passwords(pki)
    creds = {
        "none": {},
        "wrong-password": usrpwd_identity("bslam-vehicle", pw["bslam-viewer"]),
        "unknown-user": usrpwd_identity("mallory", pw["bslam-vehicle"]),
        "placeholder": None,  # the shipped client file as is
    }[identity]
    with pytest.raises(Exception, match="Unable to connect"):
        if creds is None:
            open_file(render("client-usrpwd.json5", pki, tmp_path), "client", connect=[endpoint])
        else:
            open_plain("client", connect=[endpoint], **creds)


def test_usrpwd_unauthenticated_peer_puts_never_arrive(usrpwd_service, pki):
    endpoint, inbox = usrpwd_service
    intruder = open_plain("peer", connect=[endpoint], **usrpwd_identity("bslam-vehicle", "guess"))
    vehicle = open_plain("client", connect=[endpoint], **usrpwd_identity("bslam-vehicle", passwords(pki)["bslam-vehicle"]))
    try:
        assert put_until_received(vehicle, IMU, b"honest-0", inbox)
        for _ in range(10):
            intruder.put(IMU, b"intruder")
            time.sleep(0.05)
        vehicle.put(IMU, b"honest-1")
        assert inbox.wait(b"honest-1")
        time.sleep(SETTLE)
        assert b"intruder" not in inbox.payloads()
    finally:
        close_all(intruder, vehicle)
