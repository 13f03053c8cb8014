"""The secured Zenoh deployment of docs/security.md, on loopback: mutual TLS and the
router's access-control list from examples/zenoh/*.json5, with certificates made here.

Who may do what (examples/zenoh/router.json5): the certificate with CN gateway-hub0
publishes under uwb/hub0/**, CN viewer subscribes and queries; a certificate from our CA
with another CN connects but may do nothing, and one from another CA (or none) cannot
connect at all. Zenoh's own TLS and ACL do the work; these tests only configure them.
"""

from __future__ import annotations

import itertools
import json
import shutil
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from gateway_helpers import (
    EVENT_TIMEOUT_S,
    Collector,
    Gateway,
    Sim,
    free_port,
    warm_solver_cache,  # noqa: F401 - session fixture
    zenoh_runtime,  # noqa: F401 - session fixture
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "zenoh"
#: Where the example configurations expect the certificates (docs/security.md).
EXAMPLE_TLS_DIR = "/etc/uwb-gateway/tls/"
#: Time given to a forged sample to arrive, after a real one sent later has: the
#: control case (ACL off) shows forged samples do arrive within it.
SETTLE_S = 1.0

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None,
                                reason="the openssl command is needed to make certificates")


# --- certificates ---------------------------------------------------------------------------
def _openssl(*args: str) -> None:
    r = subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {' '.join(args)} failed: {r.stderr.strip()}")


@dataclass(frozen=True)
class Pki:
    """Test certificates (EC P-256) in ``dir``, named as the examples expect:
    ``ca``, ``router``, ``gateway-hub0``, ``viewer`` from our CA, ``intruder`` (our CA,
    a CN the ACL does not know) and ``impostor`` (CN gateway-hub0 from another CA)."""

    dir: Path

    def cert(self, name: str) -> Path:
        return self.dir / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.dir / f"{name}.key"

    def make_ca(self, name: str, cn: str) -> None:
        _openssl("req", "-x509", "-new", "-newkey", "ec", "-pkeyopt",
                 "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", str(self.key(name)),
                 "-out", str(self.cert(name)), "-days", "2", "-subj", f"/CN={cn}",
                 "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign")

    def make_leaf(self, name: str, cn: str, ca: str = "ca") -> None:
        """A certificate for both TLS roles; its SAN names 127.0.0.1 and localhost, which
        ``verify_name_on_connect`` checks for the router's."""
        csr, ext = self.dir / f"{name}.csr", self.dir / f"{name}.ext"
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                 "-nodes", "-keyout", str(self.key(name)), "-out", str(csr), "-subj", f"/CN={cn}")
        ext.write_text("basicConstraints=critical,CA:FALSE\n"
                       "keyUsage=critical,digitalSignature\n"
                       "extendedKeyUsage=serverAuth,clientAuth\n"
                       "subjectAltName=IP:127.0.0.1,DNS:localhost\n")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(self.cert(ca)), "-CAkey",
                 str(self.key(ca)), "-CAcreateserial", "-out", str(self.cert(name)),
                 "-days", "2", "-extfile", str(ext))


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    p = Pki(tmp_path_factory.mktemp("pki"))
    p.make_ca("ca", "uwb-gateway test CA")
    p.make_ca("other-ca", "someone else's CA")
    p.make_leaf("router", "router")
    p.make_leaf("gateway-hub0", "gateway-hub0")
    p.make_leaf("viewer", "viewer")
    p.make_leaf("intruder", "intruder")
    p.make_leaf("impostor", "gateway-hub0", ca="other-ca")
    return p


# --- configurations: the shipped examples, pointed at the test's certificates -----------
def example_file(pki: Pki, name: str, out: Path) -> Path:
    """``examples/zenoh/<name>`` with its certificate paths moved to ``pki.dir``."""
    text = (EXAMPLES / name).read_text()
    assert EXAMPLE_TLS_DIR in text, name
    path = out / f"test-{name}"
    path.write_text(text.replace(EXAMPLE_TLS_DIR, f"{pki.dir}/"))
    return path


def example_config(pki: Pki, name: str, out: Path, **settings: Any) -> Any:
    """The example as a ``zenoh.Config`` for a session in this process, with
    ``settings`` (key path → value) set. Shared memory is off, as in every test session
    (its /dev/shm descriptors outlive the session and would fail the leak check)."""
    import zenoh

    conf = zenoh.Config.from_file(str(example_file(pki, name, out)))
    settings = {"transport.shared_memory.enabled": False, **settings}
    for key, value in settings.items():
        conf.insert_json5(key.replace(".", "/"), json.dumps(value))
    return conf


def client_as(pki: Pki, who: str, endpoint: str, out: Path, **settings: Any) -> Any:
    """The viewer's example configuration with the certificate of ``who``."""
    return example_config(pki, "viewer.json5", out, **{
        "connect.endpoints": [endpoint],
        "transport.link.tls.connect_certificate": str(pki.cert(who)),
        "transport.link.tls.connect_private_key": str(pki.key(who)), **settings})


class Sessions:
    """Zenoh sessions and their declarations, closed in reverse order."""

    def __init__(self) -> None:
        self._items: list[Any] = []

    def open(self, conf: Any) -> Any:
        import zenoh

        s = zenoh.open(conf)
        self._items.append((s, s.close))
        return s

    def keep(self, entity: Any) -> Any:
        """A subscriber or publisher, undeclared before its session closes."""
        self._items.append((entity, entity.undeclare))
        return entity

    def close(self) -> None:
        for _, end in reversed(self._items):
            end()
        self._items.clear()


def _collect_until(col: Collector, got: list[tuple[str, Any, float]], what: str,
                   pred: Any, timeout_s: float = EVENT_TIMEOUT_S) -> None:
    """Move samples from ``col`` into ``got`` until one satisfies ``pred(key, value)``;
    fails the test after ``timeout_s`` saying it waited for ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        new = col.drain()
        got.extend(new)
        if any(pred(k, v) for k, v, _ in new):
            return
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {timeout_s} s")
        time.sleep(0.05)


def _router(pki: Pki, out: Path, sessions: Sessions, acl: bool = True) -> str:
    ep = f"tls/127.0.0.1:{free_port()}"
    sessions.open(example_config(pki, "router.json5", out, **{
        "listen.endpoints": [ep], "access_control.enabled": acl}))
    return ep


# --- the examples themselves ------------------------------------------------------------------
def test_the_examples_say_mutual_tls_only_and_deny_by_default(pki: Pki, tmp_path: Path) -> None:
    router = example_config(pki, "router.json5", tmp_path)
    assert json.loads(router.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(router.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {"gateway-hub0": ["gateway-hub0"], "viewers": ["viewer"]}
    for name in ("gateway-hub0.json5", "viewer.json5"):
        c = example_config(pki, name, tmp_path)
        assert json.loads(c.get_json("mode")) == "client", name
        assert json.loads(c.get_json("transport/link/tls/verify_name_on_connect")) is True
        assert json.loads(c.get_json("transport/link/tls/enable_mtls")) is True
        assert json.loads(c.get_json("scouting/multicast/enabled")) is False
        assert all(e.startswith("tls/") for e in json.loads(c.get_json("connect/endpoints")))


# --- who can connect ---------------------------------------------------------------------------
def test_only_certificates_of_our_ca_can_connect(pki: Pki, tmp_path: Path) -> None:
    """Another CA's certificate (even with the gateway's CN), no certificate, plain TCP:
    refused. Our CA's certificates connect, whatever their CN (the ACL decides then)."""
    import zenoh

    sessions = Sessions()
    try:
        ep = _router(pki, tmp_path, sessions)
        refused = {
            "another CA": client_as(pki, "impostor", ep, tmp_path),
            "no certificate": client_as(pki, "viewer", ep, tmp_path,
                                        **{"transport.link.tls.enable_mtls": False}),
            "plain tcp": client_as(pki, "viewer", ep.replace("tls/", "tcp/"), tmp_path,
                                   **{"transport.link.protocols": ["tcp"]}),
        }
        for what, conf in refused.items():
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                sessions.open(conf)
                pytest.fail(f"{what}: connected")
        for who in ("gateway-hub0", "viewer", "intruder"):
            sessions.open(client_as(pki, who, ep, tmp_path))
    finally:
        sessions.close()


# --- who can publish ----------------------------------------------------------------------------
@pytest.mark.parametrize("acl", [True, False], ids=["acl", "control-without-acl"])
def test_only_the_gateway_publishes_under_its_hub(pki: Pki, tmp_path: Path, acl: bool) -> None:
    """Real sessions with the gateway's, a viewer's and an intruder's certificates. With
    the ACL the viewer receives the gateway's samples and none of the forged ones; the
    control without it shows the same forged samples would arrive (the test can fail)."""
    sessions = Sessions()
    col = Collector(validate=False)  # placeholder texts: the ACL is under test
    try:
        ep = _router(pki, tmp_path, sessions, acl=acl)
        viewer = sessions.open(client_as(pki, "viewer", ep, tmp_path))
        sessions.keep(viewer.declare_subscriber("uwb/**", col))
        gateway = sessions.open(example_config(pki, "gateway-hub0.json5", tmp_path,
                                               **{"connect.endpoints": [ep]}))
        pub = sessions.keep(gateway.declare_publisher("uwb/hub0/pose"))
        intruder = sessions.open(client_as(pki, "intruder", ep, tmp_path))
        other_viewer = sessions.open(client_as(pki, "viewer", ep, tmp_path))
        # the gateway's publisher sends only once it knows of the viewer's subscription:
        # put until the viewer has one
        got: list[tuple[str, Any, float]] = []
        deadline = time.monotonic() + EVENT_TIMEOUT_S
        k = 0
        while not got:
            pub.put(json.dumps({"real": k}))
            time.sleep(0.05)
            got += col.drain()
            k += 1
            if time.monotonic() > deadline:
                pytest.fail("the viewer never received the gateway's samples")
        for n in range(20):
            intruder.put("uwb/hub0/pose", json.dumps({"forged": "intruder", "n": n}))
            other_viewer.put("uwb/hub0/pose", json.dumps({"forged": "viewer", "n": n}))
            gateway.put("uwb/hub1/pose", json.dumps({"forged": "gateway as hub1", "n": n}))
        real = [k + n for n in range(20)]
        for n in real:
            pub.put(json.dumps({"real": n}))
        _collect_until(col, got, "last real sample", lambda key, v: v == {"real": real[-1]})
        time.sleep(SETTLE_S)
        got += col.drain()
    finally:
        sessions.close()
    forged = [(key, v) for key, v, _ in got if "forged" in v]
    reals = [v["real"] for key, v, _ in got if "real" in v]
    assert reals[-len(real):] == real  # the gateway's samples all arrive, in order
    if acl:
        assert forged == []
    else:
        kinds = {v["forged"] for _, v in forged}
        assert kinds == {"intruder", "viewer", "gateway as hub1"}, kinds


@pytest.mark.usefixtures("warm_solver_cache")
def test_the_daemon_behind_the_secured_router_reaches_the_viewer_with_every_pose(
        pki: Pki, tmp_path: Path) -> None:
    """The real daemon (`uwb-gateway run --zenoh-config` with the gateway's example) on a
    simulated hub: the viewer gets every pose from the first one on, the daemon's
    liveliness token and its info; an intruder forging poses all along gets none through."""
    gid = "hub0"
    sessions = Sessions()
    col, alive = Collector(), Collector()
    gw = sim = None
    forged_sent = 0
    got: list[tuple[str, Any, float]] = []
    try:
        ep = _router(pki, tmp_path, sessions)
        viewer = sessions.open(client_as(pki, "viewer", ep, tmp_path))
        sessions.keep(viewer.declare_subscriber(f"uwb/{gid}/**", col))
        sessions.keep(viewer.liveliness().declare_subscriber(f"uwb/{gid}", alive,
                                                             history=True))
        intruder = sessions.open(client_as(pki, "intruder", ep, tmp_path))
        # the daemon first (the hub absent), then the simulator on the path it watches
        gw = Gateway(tmp_path, tmp_path / "hub", gid, "--zenoh-config",
                     str(example_file(pki, "gateway-hub0.json5", tmp_path)), "--connect", ep)
        gw.wait_ready()
        alive.wait_for(lambda key, v: key == f"uwb/{gid}")
        sim = Sim(tmp_path, "--rate", "100", "--duration", "5", "--seed", "12")
        assert sim.link == tmp_path / "hub"
        sim.wait_ready()
        _collect_until(col, got, "first pose", lambda key, v: key.endswith("/pose"))
        while sim.proc.p.poll() is None:
            intruder.put(f"uwb/{gid}/pose", json.dumps({"seq": 10**9 + forged_sent,
                                                        "forged": True, "agents": []}))
            forged_sent += 1
            time.sleep(0.02)
        sim.wait_done()
        replies = list(viewer.get(f"uwb/{gid}/info", timeout=20.0))
        info = json.loads(replies[0].ok.payload.to_string())
        # until the daemon is done with the stream: a status after the last pose
        # (statuses come every second) and no pose for 2 s
        quiet_since = time.monotonic()
        deadline = quiet_since + EVENT_TIMEOUT_S
        while time.monotonic() - quiet_since < 2.0:
            new = col.drain()
            got += new
            if any(k.endswith("/pose") for k, _, _ in new):
                quiet_since = time.monotonic()
            assert time.monotonic() < deadline, "the daemon kept publishing poses"
            time.sleep(0.1)
        _collect_until(col, got, "status after the stream",
                       lambda key, v: key == f"uwb/{gid}/status")
        rc, _ = gw.stop()
        assert rc == 0, gw.proc.output()[-3000:]
    finally:
        if sim is not None:
            sim.stop()
        if gw is not None and gw.proc.p.poll() is None:
            gw.stop()
        sessions.close()
    assert info["gateway"] == gid
    assert forged_sent > 50
    poses = [v for key, v, _ in got if key == f"uwb/{gid}/pose"]
    assert not any(p.get("forged") for p in poses)
    rounds = [v for key, v, _ in got if key == f"uwb/{gid}/status"][-1]["rounds"]
    # every pose the daemon published reached the viewer, once and in order, and each
    # is one of the simulator's rounds
    seqs = [p["seq"] for p in poses]
    assert len(seqs) == rounds["published"], rounds
    truths = [t["seq"] for t in sim.rounds()]
    first = truths.index(seqs[0])
    assert set(seqs) <= set(truths[first:])
    order = {s: k for k, s in enumerate(truths)}
    assert all(order[a] < order[b] for a, b in itertools.pairwise(seqs))
    # the daemon decoded and published (or counted as skipped) the rounds from the
    # first pose on: at most the ones it skipped are missing
    missing = set(truths[first:]) - set(seqs)
    assert len(missing) <= rounds["skipped"], (len(missing), rounds)
    assert len(seqs) > 100
