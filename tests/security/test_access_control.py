"""The shipped access-control policy, with identities by user name (usrpwd) and by certificate
common name (mTLS): who may put inputs, who may only read, and that outputs cannot be spoofed.

The node holding the policy is a listener session opened from the shipped file. In the usual
deployment that node is the service itself: its own publications, queryables and tokens are local
and not filtered. ``test_router_topology`` puts the policy on a router instead, with the service
connecting as the bslam-service identity.
"""
import time

import pytest

from .zsec import (SETTLE, Inbox, close_all, free_port, open_file, open_plain, passwords, put_until_received, render,
                   tls_identity, usrpwd_identity)

INPUTS = ["bslam/v1/imu", "bslam/v1/bearings", "bslam/v1/camera/bearings", "bslam/v1/odometry"]
STATE, MAP, ALIVE = "bslam/v1/state", "bslam/v1/map", "bslam/v1/alive"


class Net:
    """A node with the ACL config and a way to connect each identity to it."""

    def __init__(self, variant, pki, tmp_path, node_mode="peer"):
        self.variant, self.pki, self.tmp = variant, pki, tmp_path
        scheme = "tls" if variant == "mtls" else "tcp"
        self.endpoint = f"{scheme}/127.0.0.1:{free_port()}"
        self.sessions = []
        self.node = self._keep(open_file(render(f"service-acl-{variant}.json5", pki, tmp_path), node_mode, listen=[self.endpoint]))

    def _keep(self, s):
        self.sessions.append(s)
        return s

    def connect(self, who: str, mode: str = "client"):
        if self.variant == "mtls":
            if who in ("vehicle", "viewer"):
                s = open_file(render(f"client-{who}-mtls.json5", self.pki, self.tmp), mode, connect=[self.endpoint])
            else:
                s = open_plain(mode, connect=[self.endpoint], **tls_identity(self.pki, who))
        else:
            user = f"bslam-{who}"
            s = open_file(render("client-usrpwd.json5", self.pki, self.tmp), mode, connect=[self.endpoint],
                          **usrpwd_identity(user, passwords(self.pki)[user]))
        return self._keep(s)

    def close(self):
        close_all(*reversed(self.sessions))


@pytest.fixture(params=["usrpwd", "mtls"])
def net(request, pki, tmp_path):
    n = Net(request.param, pki, tmp_path)
    yield n
    n.close()


def get_payloads(session, key, timeout=2.0):
    return sorted(r.ok.payload.to_bytes() for r in session.get(key, timeout=timeout) if r.ok is not None)


def live_tokens(session, key, timeout=1.0):
    return sorted(str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=timeout) if r.ok is not None)


def serve_outputs(session, tag: bytes):
    """What the service declares: a queryable on state and map, a liveliness token."""
    q = [session.declare_queryable(k, (lambda k: lambda query: query.reply(k, tag))(k), complete=True) for k in (STATE, MAP)]
    return q, session.liveliness().declare_token(ALIVE)


def test_vehicle_puts_on_every_input_key_arrive(net):
    inboxes = {k: Inbox(net.node, k) for k in INPUTS}
    vehicle = net.connect("vehicle")
    for key, inbox in inboxes.items():
        assert put_until_received(vehicle, key, b"vehicle:" + key.encode(), inbox), key


def test_vehicle_as_peer_puts_arrive(net):
    """A peer publisher only sends where it has seen a subscriber: the policy lets the node
    announce its subscribers to the vehicle (serve-requests)."""
    inbox = Inbox(net.node, INPUTS[0])
    vehicle = net.connect("vehicle", mode="peer")
    assert put_until_received(vehicle, INPUTS[0], b"vehicle", inbox)


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_viewer_cannot_inject_inputs(net, mode):
    inboxes = {k: Inbox(net.node, k) for k in INPUTS}
    vehicle = net.connect("vehicle")
    viewer = net.connect("viewer", mode=mode)
    for key in INPUTS:
        assert put_until_received(vehicle, key, b"honest-0", inboxes[key])
    for _ in range(5):
        for key in INPUTS:
            viewer.put(key, b"injected")
            viewer.delete(key)
        time.sleep(0.05)
    for key in INPUTS:
        vehicle.put(key, b"honest-1")
        assert inboxes[key].wait(b"honest-1"), key
    time.sleep(SETTLE)
    for key, inbox in inboxes.items():
        assert b"injected" not in inbox.payloads(), key
        assert all(kind == "SampleKind.PUT" for _, kind, _ in inbox.items), (key, inbox.items)


def test_viewer_subscribes_queries_and_sees_liveliness(net):
    _q, _token = serve_outputs(net.node, b"honest-state")
    viewer = net.connect("viewer")
    state = Inbox(viewer, STATE)
    assert put_until_received(net.node, STATE, b"state-1", state)
    assert get_payloads(viewer, STATE) == [b"honest-state"]
    assert get_payloads(viewer, MAP) == [b"honest-state"]
    assert live_tokens(viewer, ALIVE) == [ALIVE]
    # A wildcard subscription inside bslam/** is admitted and receives the vehicle's inputs too.
    everything = Inbox(viewer, "bslam/v1/**")
    assert put_until_received(net.connect("vehicle"), INPUTS[0], b"imu-1", everything)


def test_viewer_subscription_outside_the_policy_is_refused(net):
    """ACL rules match when the rule's key expression includes the message's: "**" is not
    included in "bslam/**", so that subscription is refused as a whole. (Two sessions: within
    one session a sample that arrives for one subscriber is handed to every matching one.)"""
    everything = Inbox(net.connect("viewer"), "**")
    exact = Inbox(net.connect("viewer"), STATE)
    assert put_until_received(net.node, STATE, b"state-1", exact)
    time.sleep(SETTLE)
    assert everything.payloads() == []


def test_viewer_cannot_spoof_outputs(net):
    """A viewer's put on state, its queryable on state/map and its liveliness token reach no
    one; other readers see only the service's."""
    _q, _token = serve_outputs(net.node, b"honest-state")
    spoofer = net.connect("viewer")
    _fake_q, _fake_token = serve_outputs(spoofer, b"spoofed-state")
    reader = net.connect("viewer")
    state = Inbox(reader, STATE)
    assert put_until_received(net.node, STATE, b"state-0", state)
    for _ in range(10):
        spoofer.put(STATE, b"spoofed-state")
        time.sleep(0.02)
    net.node.put(STATE, b"state-1")
    assert state.wait(b"state-1")
    time.sleep(SETTLE)
    assert b"spoofed-state" not in state.payloads()
    assert get_payloads(reader, STATE) == [b"honest-state"]
    assert get_payloads(reader, MAP) == [b"honest-state"]
    assert live_tokens(reader, ALIVE) == [ALIVE]  # one token: the service's


def test_vehicle_cannot_publish_outputs(net):
    viewer = net.connect("viewer")
    state = Inbox(viewer, STATE)
    vehicle = net.connect("vehicle")
    assert put_until_received(net.node, STATE, b"state-0", state)
    for _ in range(10):
        vehicle.put(STATE, b"vehicle-state")
        time.sleep(0.02)
    net.node.put(STATE, b"state-1")
    assert state.wait(b"state-1")
    time.sleep(SETTLE)
    assert b"vehicle-state" not in state.payloads()


@pytest.mark.parametrize("variant", ["usrpwd", "mtls"])
def test_router_topology(variant, pki, tmp_path):
    """The policy on a router; the service connects as bslam-service. The service receives the
    vehicle's inputs but not a viewer's, and its outputs, queryables and token reach viewers."""
    n = Net(variant, pki, tmp_path, node_mode="router")
    try:
        service = n.connect("service")
        imu = Inbox(service, INPUTS[0])
        _q, _token = serve_outputs(service, b"honest-state")
        vehicle, viewer, reader = n.connect("vehicle"), n.connect("viewer"), n.connect("viewer")
        state = Inbox(reader, STATE)  # not the spoofer's own session: a session's puts reach its own subscribers
        assert put_until_received(vehicle, INPUTS[0], b"honest-0", imu)
        assert put_until_received(service, STATE, b"state-0", state)
        for _ in range(10):
            viewer.put(INPUTS[0], b"injected")
            viewer.put(STATE, b"spoofed")
            time.sleep(0.02)
        vehicle.put(INPUTS[0], b"honest-1")
        service.put(STATE, b"state-1")
        assert imu.wait(b"honest-1") and state.wait(b"state-1")
        time.sleep(SETTLE)
        assert b"injected" not in imu.payloads()
        assert b"spoofed" not in state.payloads()
        assert get_payloads(viewer, STATE) == [b"honest-state"]
        assert live_tokens(viewer, ALIVE) == [ALIVE]
    finally:
        n.close()


def test_authenticated_user_outside_the_policy_gets_nothing(pki, tmp_path):
    """A dictionary user that no ACL subject names: authenticated, yet may neither put inputs
    nor read outputs (default_permission deny)."""
    dictionary = tmp_path / "passwords.txt"
    dictionary.write_text((pki / "passwords.txt").read_text() + "bslam-stranger:stranger-password\n")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    node = open_file(render("service-acl-usrpwd.json5", pki, tmp_path), "peer", listen=[endpoint],
                     **{"transport/auth/usrpwd/dictionary_file": str(dictionary)})
    sessions = [node]
    try:
        imu = Inbox(node, INPUTS[0])
        stranger = open_plain("client", connect=[endpoint], **usrpwd_identity("bslam-stranger", "stranger-password"))
        vehicle = open_plain("client", connect=[endpoint], **usrpwd_identity("bslam-vehicle", passwords(pki)["bslam-vehicle"]))
        viewer = open_plain("client", connect=[endpoint], **usrpwd_identity("bslam-viewer", passwords(pki)["bslam-viewer"]))
        sessions += [stranger, vehicle, viewer]
        seen_by_stranger = Inbox(stranger, STATE)
        seen_by_viewer = Inbox(viewer, STATE)
        assert put_until_received(vehicle, INPUTS[0], b"honest-0", imu)
        assert put_until_received(node, STATE, b"state-0", seen_by_viewer)
        for _ in range(10):
            stranger.put(INPUTS[0], b"stranger")
            time.sleep(0.02)
        vehicle.put(INPUTS[0], b"honest-1")
        node.put(STATE, b"state-1")
        assert imu.wait(b"honest-1") and seen_by_viewer.wait(b"state-1")
        time.sleep(SETTLE)
        assert b"stranger" not in imu.payloads()
        assert seen_by_stranger.payloads() == []
    finally:
        close_all(*reversed(sessions))
