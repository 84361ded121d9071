"""`autopilot router`: a real Zenoh router process; its clients authenticate, the fleet's access
control keeps each vessel under its own keys and counts what it refuses, TLS refuses a router
whose certificate the client's CA did not sign, and clients come back by themselves after a
router restart."""
from __future__ import annotations

import subprocess
import types

import pytest

from autopilot.fleet.acl import fleet_acl
from autopilot.fleet.router import parse_denial, parse_identity
from drivers.zenoh_session import link_session, wait_for_subscribers
from testing.hil_support import free_port
from testing.fleet_rig import USERS, Collector, RouterProcess, client, credentials, router_stats, wait_for

TIMEOUT_S = 30.0
FLOOD = 300


def _link(router: str, user: str = "", password_file: str = "", **kw):
    fields = dict(router=router, allow_remote=False, tls_root_ca_file="", tls_certificate_file="",
                  tls_private_key_file="", user=user, password_file=password_file)
    return types.SimpleNamespace(**{**fields, **kw})


def test_the_engine_refusal_log_line_parses():
    line = ("\x1b[2m2026-12-16T17:36:52Z\x1b[0m TRACE rx-1 zenoh::net::routing::interceptor::access_control: ac6f on "
            "Interface(lo)+Username(v1)+Transport(Tcp)+ac6f is unauthorized to Put (ingress) on vessel/v2/telemetry")
    assert parse_denial(line) == ("v1", "Put", "vessel/v2/telemetry")
    assert parse_denial(line.replace("unauthorized", "authorized")) is None
    assert parse_denial(line.replace("(ingress)", "(egress)")) is None  # the engine's own check on the way out
    assert parse_denial(line.replace("Put", "Declare Subscriber")) is None  # a declaration, not a message
    assert parse_denial(line.replace("vessel/v2/telemetry", "vessel")) is None  # a declared prefix's check
    assert parse_identity(line) == ("ac6f", "v1")


def test_acl_ids_must_be_plain_and_unique():
    with pytest.raises(ValueError, match="cannot be a vessel id"):
        fleet_acl(["v1", "v*"])
    with pytest.raises(ValueError, match="unique"):
        fleet_acl(["v1", "v1"])
    with pytest.raises(ValueError, match="unique"):
        fleet_acl(["shore"])


@pytest.mark.hil
def test_users_and_access_control_at_a_real_router(tmp_path):
    files = credentials(tmp_path)
    router = RouterProcess(tmp_path, [f"router.users_file={files['users_file']}", f"router.acl_file={files['acl_file']}"])
    sessions = []
    try:
        # Through the config path the daemon uses: link.router, link.user, link.password_file.
        shore = link_session(_link(router.endpoint, "shore", str(tmp_path / "shore.password")))
        v1 = link_session(_link(router.endpoint, "v1", str(tmp_path / "v1.password")))
        v2 = client(router.endpoint, "v2", USERS["v2"])
        sessions += [shore, v1, v2]
        seen, stats = Collector(shore, "vessel/**"), router_stats(shore)
        at_v2 = Collector(v2, "vessel/v2/**")  # what reaches the vessel whose keys are attacked
        own, theirs, v2_own = (v1.declare_publisher("vessel/v1/telemetry"), v1.declare_publisher("vessel/v2/telemetry"),
                               v2.declare_publisher("vessel/v2/telemetry"))
        for publisher in (own, v2_own):
            assert wait_for_subscribers(publisher, TIMEOUT_S)
        shore.put("vessel/v2/sensors/heading", b"shore spoof")  # the shore reads all, writes only its own keys
        for i in range(FLOOD):
            v1.put("vessel/v2/sensors/position", b"spoof")  # v1 floods v2's keys: each sample decided, counted
            theirs.put(b"spoof")  # a declared publisher: decided once, then dropped silently
        def both_own_seen():
            # Put again until the shore has both: v2's publisher already matches its own session's
            # subscriber (at_v2), which says nothing of the shore's interest having reached the
            # router, and a put before it has is routed nowhere (seen once in a full suite).
            own.put(b"v1 own")
            v2_own.put(b"v2 own")
            return {p for _, p in seen.samples} >= {b"v1 own", b"v2 own"}

        wait_for(both_own_seen, TIMEOUT_S, "each vessel's own sample")
        stats.wait(lambda s: (stats.latest_json() or {}).get("denied_total", 0) >= FLOOD, TIMEOUT_S, "the refusals counted")
        assert b"spoof" not in {p for _, p in seen.samples}
        assert {p for _, p in at_v2.samples} <= {b"v2 own"}  # v2 heard itself only: no spoof of either kind
        denied = {(d["user"], d["message"], d["key"]): d["count"] for d in stats.latest_json()["denied"]}
        assert denied[("v1", "Put", "vessel/v2/sensors/position")] >= FLOOD
        assert denied[("v1", "Put", "vessel/v2/telemetry")] >= 1
        assert denied[("shore", "Put", "vessel/v2/sensors/heading")] == 1
        assert not any(user == "v2" for user, _, _ in denied)

        # Only the shore station sends requests: a vessel's query gets no answer, the shore's does.
        answers = shore.declare_queryable("fleet/shore/echo", lambda q: q.reply("fleet/shore/echo", b"pong"))
        shore2 = client(router.endpoint, "shore", USERS["shore"])
        sessions.append(shore2)
        replies = wait_for(lambda: [r for r in shore2.get("fleet/shore/echo", timeout=2.0) if r.ok], TIMEOUT_S,
                           "the shore's own query answered")
        assert replies[0].ok.payload.to_bytes() == b"pong"
        assert [r for r in v1.get("fleet/shore/echo", timeout=1.0) if r.ok] == []
        answers.undeclare()

        # Wrong password, unknown user, no credentials: refused, with an error that says where.
        (tmp_path / "wrong.password").write_text("not-it\n")
        for link in (_link(router.endpoint, "v1", str(tmp_path / "wrong.password")),
                     _link(router.endpoint, "intruder", str(tmp_path / "wrong.password")), _link(router.endpoint)):
            with pytest.raises(ConnectionError, match="cannot open a session with the Zenoh router"):
                link_session(link)
        def users():  # who is who, as the access control named them
            return sorted(link.get("user", "") for link in (stats.latest_json() or {}).get("links", []))
        stats.wait(lambda s: users() == ["shore", "shore", "v1", "v2"], TIMEOUT_S, "shore, shore2, v1, v2 by name")
    finally:
        for session in sessions:
            session.close()
        report = router.stop()
    assert report["denied_total"] >= FLOOD
    assert report["connects"] == 4  # the refused ones never became clients


def _pki(tmp_path):
    """A CA that signs the router's certificate, and another CA that signed nothing of ours."""
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=tmp_path)

    for ca in ("ca", "other"):
        run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-days", "2",
            "-subj", f"/CN={ca}")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=router")
    (tmp_path / "ext.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "router.pem", "-days", "2", "-extfile", "ext.cnf")
    # Client certificates for mutual TLS (X.509 v3: rustls refuses v1), one from each CA.
    (tmp_path / "client.cnf").write_text("basicConstraints=CA:FALSE\nextendedKeyUsage=clientAuth\n")
    for name, ca in (("v1", "ca"), ("rogue", "other")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", "/CN=v1")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial", "-out",
            f"{name}.pem", "-days", "2", "-extfile", "client.cnf")
    return {name: str(tmp_path / name) for name in ("ca.pem", "other.pem", "router.pem", "router.key", "v1.pem",
                                                     "v1.key", "rogue.pem", "rogue.key")}


@pytest.mark.hil
def test_tls_router_refuses_a_client_with_the_wrong_ca(tmp_path):
    pki = _pki(tmp_path)
    router = RouterProcess(tmp_path, [f"router.tls_certificate_file={pki['router.pem']}",
                                      f"router.tls_private_key_file={pki['router.key']}"],
                           listen=f"tls/127.0.0.1:{free_port()}")
    sessions = []
    try:
        good = link_session(_link(router.endpoint, tls_root_ca_file=pki["ca.pem"]))
        sessions.append(good)
        watch = Collector(good, "fleet/router/stats")
        watch.wait(lambda s: len(s) >= 1, TIMEOUT_S, "the router's stats over TLS")
        with pytest.raises(ConnectionError, match="cannot open a session"):
            link_session(_link(router.endpoint, tls_root_ca_file=pki["other.pem"]))
        with pytest.raises(ValueError, match="tls_root_ca_file"):
            link_session(_link(router.endpoint))  # a tls/ endpoint without a CA is a config error, said so
    finally:
        for session in sessions:
            session.close()
        router.close()


@pytest.mark.hil
def test_mutual_tls_router_refuses_clients_without_a_certificate_of_its_ca(tmp_path):
    pki = _pki(tmp_path)
    router = RouterProcess(tmp_path, [f"router.tls_certificate_file={pki['router.pem']}",
                                      f"router.tls_private_key_file={pki['router.key']}", "router.tls_mutual=true",
                                      f"link.tls_root_ca_file={pki['ca.pem']}"], listen=f"tls/127.0.0.1:{free_port()}")
    try:
        good = link_session(_link(router.endpoint, tls_root_ca_file=pki["ca.pem"], tls_certificate_file=pki["v1.pem"],
                                  tls_private_key_file=pki["v1.key"]))
        try:
            wait_for(lambda: " as v1" in router.log.read_text(), TIMEOUT_S, "the router to log the certificate's name")
        finally:
            good.close()
        for cert, key in (("", ""), (pki["rogue.pem"], pki["rogue.key"])):  # none; the same name from another CA
            with pytest.raises(ConnectionError, match="cannot open a session"):
                link_session(_link(router.endpoint, tls_root_ca_file=pki["ca.pem"], tls_certificate_file=cert,
                                   tls_private_key_file=key))
    finally:
        router.close()


@pytest.mark.hil
def test_clients_come_back_by_themselves_after_a_router_restart(tmp_path):
    router = RouterProcess(tmp_path)
    a, b = client(router.endpoint), client(router.endpoint)
    try:
        got = Collector(b, "vessel/v1/**")
        publisher = a.declare_publisher("vessel/v1/telemetry")
        assert wait_for_subscribers(publisher, TIMEOUT_S)
        publisher.put(b"before")
        got.wait(lambda s: len(s) == 1, TIMEOUT_S, "a sample before the restart")
        router.kill()  # no goodbye: as a crash or a power cut
        router.start()  # same endpoint; neither client is restarted

        def delivered():
            publisher.put(b"after")
            return any(p == b"after" for _, p in got.samples)
        wait_for(delivered, 60.0, "samples through the restarted router")
    finally:
        a.close()
        b.close()
        router.close()


@pytest.mark.parametrize("live, clash", [
    ([], ""), ([("v2", 2)], ""), ([("v1", 3)], "vessel id 'v1'"), ([("v9", 1)], "system id 1"),
    ([("v2", 2), ("v9", 1)], "system id 1")])
def test_the_duplicate_check_names_what_clashes(live, clash):
    from autopilot.fleet.presence import LiveVessel, clashes, parse_alive
    problems = clashes("v1", 1, [LiveVessel(*v) for v in live])
    assert (clash in " ".join(problems)) if clash else problems == []
    assert parse_alive("vessel/v1/alive/7") == ("v1", 7) and parse_alive("vessel/v1/telemetry") is None


def test_session_security_is_checked_before_anything_opens(tmp_path):
    from drivers.zenoh_session import Security, link_security, validate_endpoint, zenoh_config
    assert validate_endpoint("tls/127.0.0.1:7450") == "tls/127.0.0.1:7450"
    with pytest.raises(ValueError, match="not a loopback"):
        validate_endpoint("tls/10.217.0.1:7450")
    assert validate_endpoint("tls/10.217.0.1:7450", allow_remote=True)
    with pytest.raises(ValueError, match="no such file"):
        zenoh_config(connect=["tls/127.0.0.1:7450"], mode="client", security=Security(tls_root_ca_file=str(tmp_path / "no.pem")))
    with pytest.raises(ValueError, match="needs link.password_file"):
        link_security(_link("tcp/127.0.0.1:7450", "v1"))
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ValueError, match="first line is empty"):
        link_security(_link("tcp/127.0.0.1:7450", "v1", str(tmp_path / "empty")))
    with pytest.raises(ValueError, match="certificate needs its private key"):
        zenoh_config(security=Security(tls_certificate_file=str(tmp_path / "empty")))


def test_a_bad_router_config_is_a_clear_error_before_anything_listens(tmp_path):
    from autopilot.config import load_config
    from autopilot.fleet.router import router_config
    (tmp_path / "bad.json5").write_text('{"enabled": true, "rules": "not a list"}')
    for sets, why in ((["router.acl_file=" + str(tmp_path / "bad.json5")], "not a Zenoh access_control section"),
                      (["router.acl_file=" + str(tmp_path / "none.json5")], "cannot read it"),
                      (["router.users_file=" + str(tmp_path / "none.txt")], "users file .* no such file"),
                      (['router.listen=["tcp/10.217.0.1:7450"]'], "not a loopback address"),
                      (['router.listen=["tls/127.0.0.1:7450"]'], "needs its certificate"),
                      (["router.listen=[]"], "router.listen is empty")):
        with pytest.raises(ValueError, match=why):
            router_config(load_config(overrides=sets))
