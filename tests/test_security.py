"""Mutual TLS and access control: real zenoh, real relay and client processes on loopback.

Every process runs in its own session (``start_new_session=True``) with ``RUST_LOG=warn``,
so the refusal reasons zenoh only writes to its Rust log are on each process's stderr.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import zenoh

from common.messages import keys
from netem.probe import free_port
from netem.relay import main as relay_main
from plumbing.logread import iter_records
from plumbing.pki import client_tls, station_config_path
from plumbing.security import (
    ADMIN_KEY,
    INSECURE_WARNING,
    access_control,
    apply_relay_security,
    load_identity,
)
from plumbing.zenoh_io import client_config, open_session, zenoh_config
from slave_station.station import main as slave_main
from tools.certs import create_pki
from tools.certs import main as certs_main

PY = sys.executable
ENV = {**os.environ, "RUST_LOG": "warn"}
# A client with connect retries logs the refusal reason at debug level (only "Timeout!" at
# warn), so the probing clients also enable that one module's debug output.
CLIENT_ENV = {**ENV, "RUST_LOG": "warn,zenoh::net::runtime::orchestrator=debug"}
ANSI = re.compile(r"\x1b\[[0-9;]*m")

# A zenoh client in a separate process: open (bounded), optionally publish or subscribe,
# print one JSON line with the outcome on stdout.
CLIENT = textwrap.dedent(
    """
    import json, sys, time, zenoh
    from plumbing.zenoh_io import zenoh_config
    endpoint, ca, cert, key, mode, keyexpr, count, duration = sys.argv[1:9]
    zenoh.init_log_from_env_or("warn")
    conf = zenoh_config("client", connect=endpoint)
    conf.insert_json5("connect/timeout_ms", "3000")
    tls = {}
    if ca:
        tls["root_ca_certificate"] = ca
    if cert:
        tls.update(enable_mtls=True, connect_certificate=cert, connect_private_key=key)
    if tls:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        print(json.dumps({"open": False, "error": str(exc)}), flush=True)
        sys.exit(3)
    got = []
    if mode == "sub":
        sub = session.declare_subscriber(keyexpr, lambda s: got.append(s.payload.to_bytes()))
        print(json.dumps({"open": True, "ready": True}), flush=True)
        time.sleep(float(duration))
    elif mode == "pub":
        pub = session.declare_publisher(keyexpr)
        time.sleep(0.5)  # let the relay's subscriber declaration reach us
        for i in range(int(count)):
            pub.put(f"{cert.rsplit('/', 1)[-1]}:{i}")
            time.sleep(0.01)
        time.sleep(0.3)
    print(json.dumps({"open": True, "got": [g.decode() for g in got]}), flush=True)
    session.close()
    """
)


class Proc:
    """A subprocess in its own session, output to files, stopped with SIGINT."""

    def __init__(self, args: list[str], out: Path, name: str, env: dict | None = None) -> None:
        self.out_path = out / f"{name}.out"
        self.err_path = out / f"{name}.err"
        self._out = open(self.out_path, "w")  # noqa: SIM115
        self._err = open(self.err_path, "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [PY, *args], stdout=self._out, stderr=self._err, start_new_session=True, env=env or ENV
        )

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            self.stop()

    def stop(self, timeout_s: float = 10.0) -> int | None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGINT)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        self._out.close()
        self._err.close()
        return self.proc.returncode

    def stdout(self) -> str:
        return self.out_path.read_text()

    def stderr(self) -> str:
        return self.err_path.read_text()

    def log(self) -> str:
        """Both streams without colours (zenoh's Rust log may go to either)."""
        return ANSI.sub("", self.stdout() + self.stderr())

    def result(self) -> dict:
        lines = [ln for ln in self.stdout().splitlines() if ln.startswith("{")]
        return json.loads(lines[-1])


def wait_for(pred, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """teleop CA with relay, master, slave and intruder (valid CA, no role) identities."""
    d = tmp_path_factory.mktemp("pki")
    create_pki(str(d), ("master", "slave", "intruder"), ("127.0.0.1", "localhost"), 2)
    return d


@pytest.fixture(scope="module")
def rogue(tmp_path_factory) -> Path:
    """Another CA issuing a certificate with CN=master (an impostor)."""
    d = tmp_path_factory.mktemp("rogue")
    create_pki(str(d), ("master",), ("127.0.0.1",), 2)
    return d


@pytest.fixture(scope="module")
def twin(tmp_path_factory, pki) -> Path:
    """A rogue CA with the *same name* as the teleop CA, issuing CN=master."""
    from cryptography import x509

    ca = x509.load_pem_x509_certificate((pki / "ca.pem").read_bytes())
    cn = ca.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
    d = tmp_path_factory.mktemp("twin")
    create_pki(str(d), ("master",), ("127.0.0.1",), 2, ca_name=cn)
    return d


@pytest.fixture
def secure_relay(pki, tmp_path):
    """A secure relay process (zero delay, blocking like teleop-demo); yields (endpoint, Proc)."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    args = ["-m", "netem.relay", "--listen", endpoint, "--security", str(pki)]
    args += ["--congestion", "block"]
    relay = Proc([*args, "--delay", "constant:0"], tmp_path, "relay")
    try:
        assert wait_for(lambda: "listening on" in relay.stderr(), 15), relay.stderr()
        yield endpoint, relay
    finally:
        relay.stop()


def client(tmp_path: Path, name: str, endpoint: str, *tls: str, mode="open", key="", n=0, dur=0):
    script = tmp_path / "client.py"
    script.write_text(CLIENT)
    ca, cert, k = (*tls, "", "", "")[:3]
    argv = [str(script), endpoint, ca, cert, k, mode, key, str(n), str(dur)]
    return Proc(argv, tmp_path, name, CLIENT_ENV)


def files(d: Path, role: str) -> tuple[str, str, str]:
    return str(d / "ca.pem"), str(d / f"{role}.pem"), str(d / f"{role}-key.pem")


# --------------------------------------------------------------------------- teleop-certs


def test_certs_files_and_permissions(tmp_path):
    out = tmp_path / "pki"
    hosts = "127.0.0.1,::1,localhost,relay.example"
    assert certs_main(["--out", str(out), "--relay-hosts", hosts, "--days", "3"]) == 0
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    for role in ("ca", "relay", "master", "slave", "admin"):
        assert stat.S_IMODE((out / f"{role}-key.pem").stat().st_mode) == 0o600
        assert (out / f"{role}.pem").read_text().startswith("-----BEGIN CERTIFICATE-----")
    from cryptography import x509

    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    for role in ("relay", "master", "slave", "admin"):
        cert = x509.load_pem_x509_certificate((out / f"{role}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        cn = cert.subject.get_attributes_for_oid(x509.oid.NameOID.COMMON_NAME)[0].value
        assert cn == role
        days = (cert.not_valid_after_utc - cert.not_valid_before_utc).total_seconds() / 86400
        assert 3 < days < 3.01
    relay = x509.load_pem_x509_certificate((out / "relay.pem").read_bytes())
    san = relay.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "::1"}
    assert san.get_values_for_type(x509.DNSName) == ["localhost", "relay.example"]
    tls = json.loads((out / "master.json5").read_text())["transport"]["link"]["tls"]
    assert tls["connect_certificate"] == str(out / "master.pem")
    assert tls["enable_mtls"] is True
    bare = tmp_path / "bare"
    assert certs_main(["--out", str(bare), "--no-admin"]) == 0
    assert not (bare / "admin.pem").exists()
    assert (bare / "master.pem").exists()


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        ([], "--out"),
        (["--days", "0"], "--days"),
        (["--days", "x"], "--days"),
        (["--stations", "master,,slave"], "--stations"),
        (["--stations", "Master"], "station name"),
        (["--stations", "master,master"], "duplicate"),
        (["--stations", "relay"], "reserved"),
        (["--stations", "master,admin"], "reserved for the admin"),
        (["--relay-hosts", "bad host"], "relay host"),
        (["--relay-hosts", ""], "--relay-hosts"),
    ],
)
def test_certs_bad_input_one_line_exit_2(argv, needle, tmp_path, capsys):
    full = argv if not argv or argv[0] != "--out" else argv
    if argv:
        full = ["--out", str(tmp_path / "o"), *argv]
    assert certs_main(full) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert re.match(r"teleop-[a-z]+( set)?: error: ", err), err
    assert needle in err


def test_certs_refuses_to_replace_a_ca(tmp_path, capsys):
    out = str(tmp_path / "pki")
    assert certs_main(["--out", out]) == 0
    before = (tmp_path / "pki" / "ca.pem").read_bytes()
    assert certs_main(["--out", out]) == 2
    assert "already holds a CA" in capsys.readouterr().err
    assert (tmp_path / "pki" / "ca.pem").read_bytes() == before
    assert certs_main(["--out", out, "--force"]) == 0
    assert (tmp_path / "pki" / "ca.pem").read_bytes() != before


def test_load_identity_rejects_readable_key(pki, tmp_path):
    import shutil

    d = tmp_path / "copy"
    shutil.copytree(pki, d)
    os.chmod(d / "slave-key.pem", 0o644)
    with pytest.raises(Exception, match="accessible by others"):
        load_identity(str(d), "slave")


# --------------------------------------------------------------------------- configuration


def test_access_control_is_default_deny_per_role():
    acl = access_control()
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    assert acl["subjects"] == [
        {"id": "master", "cert_common_names": ["master"]},
        {"id": "slave", "cert_common_names": ["slave"]},
        {"id": "admin", "cert_common_names": ["admin"]},
    ]
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in rules.values())
    puts_in = {
        p["subjects"][0]: [
            k
            for rid in p["rules"]
            if rules[rid]["flows"] == ["ingress"] and rules[rid]["messages"] == ["put"]
            for k in rules[rid]["key_exprs"]
        ]
        for p in acl["policies"]
    }
    assert puts_in == {"master": ["teleop/*/m2s/sent"], "slave": ["teleop/*/s2m/sent"], "admin": []}
    # only the admin may query the relay's admin key (and receive the reply), nothing else
    on_admin_key = {
        (p["subjects"][0], rules[rid]["flows"][0], m)
        for p in acl["policies"]
        for rid in p["rules"]
        if ADMIN_KEY in rules[rid]["key_exprs"]
        for m in rules[rid]["messages"]
    }
    assert on_admin_key == {("admin", "ingress", "query"), ("admin", "egress", "reply")}
    admin_rules = next(p["rules"] for p in acl["policies"] if p["subjects"] == ["admin"])
    assert all(rules[rid]["key_exprs"] == [ADMIN_KEY] for rid in admin_rules)
    assert access_control(["a", "b"])["rules"][0]["key_exprs"] == [
        "teleop/a/m2s/sent",
        "teleop/b/m2s/sent",
    ]


def test_relay_own_session_is_not_subject_to_acl(pki):
    """The ACL filters transport faces only: the relay's in-process entities keep working."""
    port = free_port()
    conf = zenoh_config("router", listen=f"tls/127.0.0.1:{port}")
    apply_relay_security(conf, load_identity(str(pki), "relay"))
    got = []
    with zenoh.open(conf) as router:
        # a key no rule allows to anyone
        sub = router.declare_subscriber("teleop/@netem/x", lambda s: got.append(1))
        pub = router.declare_publisher("teleop/@netem/x")
        for _ in range(5):
            pub.put(b"x")
        assert wait_for(lambda: len(got) == 5, 2)
        # and a master client receives what the relay publishes on s2m/delivered
        cconf = zenoh_config(
            "client",
            connect=f"tls/127.0.0.1:{port}",
            path=station_config_path(str(pki), "master"),
        )
        seen = []
        with zenoh.open(cconf) as master:
            master.declare_subscriber("teleop/p/s2m/delivered", lambda s: seen.append(1))
            time.sleep(0.3)
            dpub = router.declare_publisher("teleop/p/s2m/delivered")
            for _ in range(5):
                dpub.put(b"f")
            assert wait_for(lambda: len(seen) == 5, 2)
        del sub


# --------------------------------------------------------------------------- mTLS refusals

# (case, client TLS files, substring in the client's stderr, substring in the relay's stderr)
REFUSALS = [
    ("no_certificate", "ca_only", "CertificateRequired", "peer sent no certificates"),
    ("rogue_ca_cn_master", "rogue", "UnknownCA", "UnknownIssuer"),
    ("same_name_rogue_ca_cn_master", "twin", "DecryptError", "BadSignature"),
    ("plain_tcp", "tcp", "early eof", "InvalidContentType"),
]


@pytest.mark.parametrize(("case", "tls", "client_says", "relay_says"), REFUSALS)
def test_client_without_valid_certificate_cannot_connect(
    case, tls, client_says, relay_says, pki, rogue, twin, secure_relay, tmp_path
):
    endpoint, relay = secure_relay
    if tls == "ca_only":
        proc = client(tmp_path, case, endpoint, str(pki / "ca.pem"))
    elif tls in ("rogue", "twin"):
        # trusts the real CA (so the client accepts the relay) but presents a rogue cert
        _, cert, key = files(rogue if tls == "rogue" else twin, "master")
        proc = client(tmp_path, case, endpoint, str(pki / "ca.pem"), cert, key)
    else:
        proc = client(tmp_path, case, endpoint.replace("tls/", "tcp/"))
    assert proc.wait(30) == 3, proc.stderr()
    res = proc.result()
    assert res["open"] is False
    assert "Unable to connect to any of" in res["error"]
    assert client_says in proc.log()
    assert wait_for(lambda: relay_says in relay.log(), 5), relay.log()
    print(f"[{case}] python: {res['error']}")
    print(f"[{case}] client: {_first(proc.log(), client_says)}")
    print(f"[{case}] relay: {_first(relay.log(), relay_says)}")


def _first(text: str, needle: str) -> str:
    return next(ln for ln in text.splitlines() if needle in ln)


def test_valid_certificate_connects(pki, secure_relay, tmp_path):
    endpoint, relay = secure_relay
    proc = client(tmp_path, "intruder", endpoint, *files(pki, "intruder"))
    assert proc.wait(30) == 0, proc.stderr()
    assert proc.result()["open"] is True


# --------------------------------------------------------------------------- access control


def test_slave_certificate_cannot_publish_commands(pki, secure_relay, tmp_path):
    """Commands from the slave's (or an unknown role's) certificate never reach the slave."""
    endpoint, relay = secure_relay
    k = keys("acl")
    receiver = client(
        tmp_path, "receiver", endpoint, *files(pki, "slave"), mode="sub", key=k.m2s_delivered, dur=6
    )
    try:
        assert wait_for(lambda: '"ready"' in receiver.stdout(), 15), receiver.stderr()
        time.sleep(0.3)
        pubs = [
            client(tmp_path, role, endpoint, *files(pki, role), mode="pub", key=k.m2s_sent, n=20)
            for role in ("slave", "intruder", "master")
        ]
        for p in pubs:
            assert p.wait(30) == 0, p.stderr()
        assert receiver.proc.wait(30) == 0
    finally:
        receiver.stop()
    got = receiver.result()["got"]
    assert got == [f"master.pem:{i}" for i in range(20)]
    relay.stop()
    # the relay saw only the master's 20 commands (denied puts never reach its subscriber)
    assert "teleop-netem m2s: in=20 out=20" in relay.stdout(), relay.stdout()


def test_slave_certificate_cannot_subscribe_to_commands_sent(pki, secure_relay, tmp_path):
    """Eavesdropping on another role's key is denied too (master's sent commands)."""
    endpoint, _ = secure_relay
    k = keys("acl2")
    spy = client(tmp_path, "spy", endpoint, *files(pki, "slave"), mode="sub", key=k.m2s_sent, dur=4)
    try:
        assert wait_for(lambda: '"ready"' in spy.stdout(), 15), spy.stderr()
        m = client(tmp_path, "m", endpoint, *files(pki, "master"), mode="pub", key=k.m2s_sent, n=10)
        assert m.wait(30) == 0
        assert spy.proc.wait(30) == 0
    finally:
        spy.stop()
    assert spy.result()["got"] == []


# --------------------------------------------------------------------------- stations


def test_secure_end_to_end(pki, secure_relay, tmp_path):
    endpoint, relay = secure_relay
    common = ["--connect", endpoint, "--security", str(pki), "--pair", "sec"]
    slave = Proc(
        ["-m", "slave_station.station", *common, "--record", str(tmp_path / "s.mcap")],
        tmp_path,
        "slave",
    )
    master = Proc(
        [
            "-m",
            "master_station.station",
            *common,
            "--record",
            str(tmp_path / "m.mcap"),
            "--set",
            "reference.draw_s=3",
            "--set",
            "reference.hold_s=1",
        ],
        tmp_path,
        "master",
    )
    try:
        assert master.proc.wait(timeout=60) == 0, master.stderr()
    finally:
        master.stop()
        slave.stop()
    k = keys("sec")
    n_cmd = sum(1 for _ in iter_records(tmp_path / "s.mcap", [k.m2s_delivered]))
    n_fb = sum(1 for _ in iter_records(tmp_path / "m.mcap", [k.s2m_delivered]))
    n_sent = sum(1 for _ in iter_records(tmp_path / "m.mcap", [k.m2s_sent]))
    assert n_sent > 1000
    assert n_cmd == n_sent
    assert n_fb > 0.8 * n_sent
    for p in (slave, master):
        assert INSECURE_WARNING not in p.stderr()
        assert "WARN" not in p.stderr(), p.stderr()


def test_insecure_default_warns(tmp_path, capsys):
    import threading

    stop = threading.Event()
    stop.set()
    conf = client_config(f"tcp/127.0.0.1:{free_port()}")
    assert open_session(conf, stop, lambda: None) is None
    err = capsys.readouterr().err
    assert f"warning: {INSECURE_WARNING} (tcp/127.0.0.1:" in err
    relay = Proc(
        ["-m", "netem.relay", "--listen", f"tcp/127.0.0.1:{free_port()}"], tmp_path, "relay"
    )
    try:
        assert wait_for(lambda: "listening on" in relay.stderr(), 15)
    finally:
        relay.stop()
    assert f"teleop-netem: {INSECURE_WARNING} (tcp/127.0.0.1:" in relay.stderr()


def test_security_flags_bad_input(pki, tmp_path, capsys):
    tcp = f"tcp/127.0.0.1:{free_port()}"
    assert relay_main(["--listen", tcp, "--security", str(pki)]) == 2
    assert "needs --listen tls/" in capsys.readouterr().err
    rec = str(tmp_path / "s.mcap")
    assert slave_main(["--connect", tcp, "--security", str(pki), "--record", rec]) == 2
    assert "needs a tls/HOST:PORT endpoint" in capsys.readouterr().err
    tls = tcp.replace("tcp/", "tls/")
    argv = ["--connect", tls, "--security", str(pki), "--zenoh-config", "x.json5", "--record", rec]
    assert slave_main(argv) == 2
    assert "mutually exclusive" in capsys.readouterr().err
    argv = ["--connect", tls, "--security", str(tmp_path), "--record", rec]
    assert slave_main(argv) == 2
    assert "run teleop-certs" in capsys.readouterr().err
    assert not os.path.exists(rec)


def _status(pki: Path, endpoint: str) -> dict:
    """The relay's status (profiles and counters), queried with the admin certificate."""
    conf = zenoh_config("client", connect=endpoint)
    conf.insert_json5("transport/link/tls", json.dumps(client_tls(*files(pki, "admin"))))
    with zenoh.open(conf) as s:
        reply = next(iter(s.get(ADMIN_KEY, timeout=5.0)))
        return json.loads(reply.ok.payload.to_string())


@pytest.mark.slow
def test_only_admin_changes_a_secure_relays_profile(pki, secure_relay, tmp_path):
    endpoint, relay = secure_relay
    netem = [PY, "-m", "netem.relay", "set", "--connect", endpoint, "--security", str(pki)]

    def run(*extra: str) -> subprocess.CompletedProcess:
        return subprocess.run([*netem, *extra], capture_output=True, text=True, timeout=60)

    ok = run("--delay", "constant:0.05")
    assert ok.returncode == 0, ok.stderr
    assert "set m2s pair=*: constant:0.05" in ok.stdout
    assert _status(pki, endpoint)["profiles"]["defaults"]["s2m"]["spec"] == "constant:0.05"
    changes = relay.stderr().count("profile m2s pair=*")
    for role in ("master", "slave", "intruder"):
        refused = run("--delay", "constant:0.3", "--role", role)
        assert refused.returncode == 2, refused.stderr
        assert refused.stderr.count("\n") == 1
        assert refused.stderr.startswith(f"teleop-netem: error: the relay at {endpoint} refused")
        assert f"role {role!r}" in refused.stderr
    scenario = tmp_path / "bad.toml"
    scenario.write_text("[[phase]]\nat_s = 2\ndelay = 'constant:0.3'\n")
    import shutil

    no_admin = tmp_path / "no-admin"
    shutil.copytree(pki, no_admin)
    (no_admin / "admin.pem").unlink()
    for extra, needle in (
        (["--scenario", str(scenario)], "no m2s phase at at_s = 0"),
        (["--delay", "constant:0.3", "--security", str(no_admin)], "no certificate"),
        (["--delay", "constant:0.3", "--connect", endpoint.replace("tls/", "tcp/")], "tls/"),
    ):
        bad = run(*extra)
        assert bad.returncode == 2, bad.stderr
        assert bad.stderr.count("\n") == 1
        assert needle in bad.stderr
    # nothing changed: the profile of the admin's request stays, the relay logged no change
    assert _status(pki, endpoint)["profiles"]["defaults"]["m2s"]["spec"] == "constant:0.05"
    assert relay.stderr().count("profile m2s pair=*") == changes
    assert relay.proc.poll() is None
