"""Helpers: real zenoh sessions on loopback with the shipped configurations of config/zenoh/.

A throwaway CA, certificates and password dictionary are made once per test session by the
shipped config/zenoh/make-certs.sh into a temporary directory. Shipped JSON5 files read their
secrets from /etc/bslam/zenoh/: ``render`` rewrites that directory to the temporary one and
nothing else, so the files under test are the files that ship.
"""
from __future__ import annotations

import json
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIG_DIR = ROOT / "config" / "zenoh"
MAKE_CERTS = CONFIG_DIR / "make-certs.sh"
SECRETS_DIR = "/etc/bslam/zenoh"

#: how long a refused message is given to (not) arrive after an honest one did
SETTLE = 0.4


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_pki(out: Path) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    subprocess.run(["sh", str(MAKE_CERTS), str(out)], check=True, capture_output=True, timeout=60)
    return out


def passwords(pki: Path) -> dict[str, str]:
    return dict(line.strip().split(":", 1) for line in (pki / "passwords.txt").read_text().splitlines() if line.strip())


def render(name: str, pki: Path, out_dir: Path) -> Path:
    """The shipped config ``name`` with its secrets directory pointed at ``pki``."""
    text = (CONFIG_DIR / name).read_text()
    path = out_dir / name
    path.write_text(text.replace(SECRETS_DIR, str(pki)))
    return path


def configure(conf, mode: str, listen=None, connect=None, **kv):
    """What service/session.py does after loading a file (mode, scouting, endpoints), plus
    extra ``a/b/c`` -> value insertions."""
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    for key, value in kv.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def open_file(path: Path, mode: str, listen=None, connect=None, **kv):
    import zenoh

    return zenoh.open(configure(zenoh.Config.from_file(str(path)), mode, listen, connect, **kv))


def open_plain(mode: str, listen=None, connect=None, **kv):
    """A session with no security configuration at all: the outsider."""
    import zenoh

    return zenoh.open(configure(zenoh.Config(), mode, listen, connect, **kv))


def tls_identity(pki: Path, who: str) -> dict:
    """Config insertions making a session present ``who``'s certificate (mTLS client side)."""
    return {
        "transport/link/tls/root_ca_certificate": str(pki / "ca.pem"),
        "transport/link/tls/enable_mtls": True,
        "transport/link/tls/connect_certificate": str(pki / f"{who}.pem"),
        "transport/link/tls/connect_private_key": str(pki / f"{who}-key.pem"),
    }


def usrpwd_identity(user: str, password: str) -> dict:
    return {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}


class Inbox:
    """Payloads a subscriber received, by key; ``wait`` polls without touching zenoh."""

    def __init__(self, session, key: str):
        self.items: list[tuple[str, str, bytes]] = []  # (key, kind, payload)
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self._lock:
            self.items.append((str(sample.key_expr), str(sample.kind), sample.payload.to_bytes()))

    def payloads(self) -> list[bytes]:
        with self._lock:
            return [p for _, _, p in self.items]

    def wait(self, payload: bytes, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if payload in self.payloads():
                return True
            time.sleep(0.01)
        return False


def put_until_received(session, key: str, payload: bytes, inbox: Inbox, timeout: float = 5.0) -> bool:
    """Put ``payload`` until it arrives (the route is up once routing has settled)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        session.put(key, payload)
        if inbox.wait(payload, 0.2):
            return True
    return False


def close_all(*sessions) -> None:
    for s in sessions:
        if s is not None:
            try:
                s.close()
            except Exception:
                pass
