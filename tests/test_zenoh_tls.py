"""Secure by default: mutual TLS and the cell's access list, against the real DeviceServer and a real exam.

The cell folder is written by ``auscultate cell init`` (a test PKI and the access list). The device host
is the real ``DeviceServer`` with simulated devices, in a router opened from that folder (in this
process, so a test can read what reached the devices), or ``auscultate devices --sim --tls`` in a
subprocess for the whole exams. Everything runs on free loopback ports.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from auscultate.adapters.contracts import DeviceNotConnected, SimClock
from auscultate.adapters.sim import make_sim_devices
from auscultate.adapters.zenoh.client import (
    ZenohArm,
    ZenohCamera,
    ZenohLink,
    ZenohOperator,
    ZenohStethoscope,
    send_operator,
)
from auscultate.adapters.zenoh.config import TlsSettings, ZenohConfigError, ZenohSettings, make_config
from auscultate.adapters.zenoh.secure import (
    CellDir,
    SecureConfigError,
    access_control,
    init_cell,
    issue_certificate,
    secure_config,
    secure_config_dict,
)
from auscultate.adapters.zenoh.server import DeviceServer
from auscultate.logs import messages as m
from auscultate.logs.codec import decode_wire, encode_wire
from auscultate.logs.mcap_log import read_log
from auscultate.statemachine.state import fold
from tests.cli_inproc import main_inproc as _main

pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="the openssl CLI is needed to make test certificates"
)

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "auscultate.cli"]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
SHORT = ["--set", "phases=front:heart", "--set", "recording.seconds=2", "--set", "bo.n_max=1", "--rerun", "none"]
CELL = "cell1"
K = f"auscultation/{CELL}"
PRESS = m.PressRequest(direction=(0.0, 0.0, -1.0), speed=0.01, force_target=8.0, force_limit=12.0, max_travel=0.02)
DEVICE_QUERIES: list[tuple[str, bytes | None]] = [
    ("arm/press", encode_wire(PRESS)),
    ("arm/move_linear", encode_wire(m.MoveLinearRequest(pose=(0.5, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0), v_max=0.05, w_max=0.5))),
    ("arm/home", encode_wire(m.HomeRequest(v_max=0.05, w_max=0.5))),
    ("arm/state", None),
    ("camera/scan", encode_wire(m.ScanRequest(side="front"))),
    ("stethoscope/record", encode_wire(m.RecordRequest(seconds=0.5, structure="heart"))),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond: Callable[[], bool], timeout: float = 3.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*CLI, *args], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)




def _one_line_error(r: subprocess.CompletedProcess[str], *words: str) -> None:
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), r.stderr[-1500:]
    assert "Traceback" not in r.stderr
    for w in words:
        assert w in lines[0], (w, lines[0])


def _as_role(d: Path, stem: str, role: str) -> Path:
    """A folder presenting certificate ``stem`` of cell folder ``d`` as ``role``'s files."""
    tmp = d.parent / f"{d.name}-{stem}-as-{role}"
    tmp.mkdir(exist_ok=True)
    for f in ("ca.pem", "cell.json"):
        shutil.copy(d / f, tmp / f)
    shutil.copy(d / f"{stem}.pem", tmp / f"{role}.pem")
    shutil.copy(d / f"{stem}.key", tmp / f"{role}.key")
    return tmp


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("cells")
    d = base / "cell"
    r = _cli("cell", "init", str(d), "--cell", CELL, "--host", "device-host.local", "--host", "10.0.0.5")
    assert r.returncode == 0, r.stderr
    # a valid certificate from the same CA with a name the access list does not know
    issue_certificate(d, "intruder", f"laptop.{CELL}", days=1)
    rogue = base / "rogue"
    init_cell(rogue, CELL, days=1)  # another CA, the same names: must not get in
    nocert = base / "nocert"  # trusts the cell CA, presents no certificate
    nocert.mkdir()
    shutil.copy(d / "ca.pem", nocert / "ca.pem")
    return {
        "dir": d,
        "rogue": rogue,
        "nocert": nocert,
        "intruder": _as_role(d, "intruder", "operator"),
        "operator_as_exam": _as_role(d, "operator", "exam"),
    }


# ---------------------------------------------------------------------------------- the device host
class DeviceHost:
    """The real DeviceServer with simulated devices in a router opened from the cell folder."""

    def __init__(self, d: Path, acl: dict[str, Any] | None = None, plain: bool = False) -> None:
        self.dir = d
        if plain:  # the set-up the issue attacked: loopback TCP, no certificates, no access list
            self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
            conf = make_config(ZenohSettings.of("router", listen=self.endpoint))
        elif acl is None:  # exactly what `auscultate devices --tls DIR` opens
            self.endpoint = f"tls/127.0.0.1:{_free_port()}"
            conf = make_config(ZenohSettings.of("router", listen=self.endpoint, tls=TlsSettings(d, "device")))
        else:
            self.endpoint = f"tls/127.0.0.1:{_free_port()}"
            conf = secure_config("device", d, cell=CELL, listen=[self.endpoint], acl=acl)
        self.router = zenoh.open(conf)
        self.devices, self.world = make_sim_devices(3, SimClock())
        self.server = DeviceServer(
            self.router, CELL, arm=self.devices.arm, camera=self.devices.camera, stethoscope=self.devices.stethoscope
        ).start()
        self.sessions: list[zenoh.Session] = []
        self.entities: list[Any] = []

    def client(self, role: str, d: Path | None = None) -> zenoh.Session:
        if self.endpoint.startswith("tcp/"):
            conf = make_config(ZenohSettings.of("client", connect=self.endpoint))
        else:
            conf = make_config(ZenohSettings.of("client", connect=self.endpoint, tls=TlsSettings(d or self.dir, role)))
        s = zenoh.open(conf)
        self.sessions.append(s)
        return s

    def link(self, role: str = "exam") -> ZenohLink:
        if self.endpoint.startswith("tcp/"):
            return ZenohLink(self.endpoint)
        return ZenohLink(self.endpoint, tls=TlsSettings(self.dir, role))

    def served(self, key: str) -> int:
        return self.server.stats.by_op.get(key, 0)

    def close(self) -> None:
        for e in self.entities:
            e.undeclare()
        for s in self.sessions:
            s.close()
        self.server.close()
        self.router.close()


@pytest.fixture()
def host(pki: dict[str, Path]) -> Iterator[DeviceHost]:
    h = DeviceHost(pki["dir"])
    yield h
    h.close()


def _replies(s: zenoh.Session, key: str, payload: bytes | None = None, timeout: float = 1.0) -> list[zenoh.Reply]:
    return list(
        s.get(
            key,
            payload=payload,
            target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
    )


def _alive(s: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr) for r in s.liveliness().get(f"{K}/**", timeout=1.0) if r.ok}


# ---------------------------------------------------------------------------------------- cell init
def _no_nulls(x: Any) -> Any:
    """zenoh's view of a config section fills the keys we left out with null: drop them to compare."""
    if isinstance(x, dict):
        return {k: _no_nulls(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [_no_nulls(v) for v in x]
    return x


def test_cell_init_writes_a_pki_and_the_access_list(pki: dict[str, Path]) -> None:
    d = pki["dir"]
    for f in ("ca.pem", "ca.key", "cell.json", "access_control.json5") + tuple(
        f"{r}.{e}" for r in ("device", "exam", "operator") for e in ("pem", "key")
    ):
        assert (d / f).is_file(), f
    for role in ("device", "exam", "operator"):
        assert (d / f"{role}.key").stat().st_mode & 0o077 == 0
        v = subprocess.run(["openssl", "verify", "-CAfile", str(d / "ca.pem"), str(d / f"{role}.pem")],
                           capture_output=True, text=True, check=False)  # fmt: skip
        assert v.returncode == 0, v.stderr
        x = subprocess.run(["openssl", "x509", "-in", str(d / f"{role}.pem"), "-noout", "-subject", "-ext",
                            "subjectAltName"], capture_output=True, text=True, check=False)  # fmt: skip
        assert re.search(rf"CN\s*=\s*{role}\.{CELL}", x.stdout), x.stdout
        if role == "device":
            for san in ("DNS:localhost", "IP Address:127.0.0.1", "DNS:device-host.local", "IP Address:10.0.0.5"):
                assert san in x.stdout
    other = subprocess.run(["openssl", "verify", "-CAfile", str(pki["rogue"] / "ca.pem"), str(d / "exam.pem")],
                           capture_output=True, text=True, check=False)  # fmt: skip
    assert other.returncode != 0
    cell = CellDir.load(d)
    assert cell.cell == CELL
    assert _no_nulls(cell.acl()) == access_control(CELL)  # the file zenoh reads is the code's access list


def test_cell_init_refuses_a_non_empty_folder_and_bad_input(tmp_path: Path) -> None:
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("keep me")
    _one_line_error(_main("cell", "init", str(tmp_path / "busy"), "--cell", "c"), "not empty", "--force")
    r = _main("cell", "init", str(tmp_path / "busy"), "--cell", "c", "--force")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "busy" / "notes.txt").read_text() == "keep me" and CellDir.load(tmp_path / "busy").cell == "c"
    _one_line_error(_main("cell", "init", str(tmp_path / "x"), "--cell", "a/b"), "cell name")
    _one_line_error(_main("cell", "init", str(tmp_path / "y"), "--cell", "c", "--host", "bad host"), "--host")
    _one_line_error(_main("cell", "init", str(tmp_path / "z"), "--cell", "c", "--days", "0"), "--days")
    (tmp_path / "file").write_text("")
    _one_line_error(_main("cell", "init", str(tmp_path / "file"), "--cell", "c"), "not a folder")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


# ----------------------------------------------------------------------------- who may do what
def test_exam_certificate_drives_the_real_device_server(host: DeviceHost) -> None:
    link = host.link("exam")
    clock = SimClock()
    arm, cam, steth = ZenohArm(link, CELL, clock), ZenohCamera(link, CELL, clock), ZenohStethoscope(link, CELL, clock)
    for d in (arm, cam, steth):
        d.connect()
    try:
        assert arm.device_id == host.devices.arm.device_id
        assert len(steth.record(m.RecordRequest(seconds=0.5, structure="heart")).samples) > 0
        assert len(cam.scan(m.ScanRequest(side="front")).points) > 0
        arm.home(m.HomeRequest(v_max=0.05, w_max=0.5))
        assert host.served("arm/home") == 1 and host.served("stethoscope/record") == 1
    finally:
        for d in (arm, cam, steth):
            d.disconnect()


def test_liveliness_passes_the_acl_for_exam_and_operator(host: DeviceHost, pki: dict[str, Path]) -> None:
    """The exam detects a lost device by its liveliness token: the ACL must let tokens through."""
    want = {f"{K}/{d}/alive" for d in ("arm", "camera", "stethoscope")}
    exam = host.client("exam")
    op = host.client("operator")
    assert _wait(lambda: _alive(exam) == want)
    assert _wait(lambda: _alive(op) == want)
    intruder = host.client("operator", pki["intruder"])
    assert _alive(intruder) == set()


def test_operator_certificate_cannot_press_move_scan_or_listen(host: DeviceHost) -> None:
    exam = host.client("exam")
    assert _wait(lambda: any(r.ok for r in _replies(exam, f"{K}/arm/state")))  # the server answers...
    before = dict(host.server.stats.by_op)
    pose = host.devices.arm.state().pose
    op = host.client("operator")
    for key, payload in DEVICE_QUERIES:  # ...but nothing of the operator's reaches it, not even an error
        assert _replies(op, f"{K}/{key}", payload) == [], key
    op.put(f"{K}/arm/press", encode_wire(PRESS))
    time.sleep(0.2)
    assert host.server.stats.by_op == before and host.devices.arm.state().pose == pose
    # the operator's certificate cannot stand in for the exam either
    link = ZenohLink(host.endpoint, tls=TlsSettings(host.dir, "operator"))
    arm = ZenohArm(link, CELL, SimClock())
    from auscultate.adapters.contracts import DeviceTimeout

    with pytest.raises(DeviceTimeout):  # it sees the arm's token, its identity query goes nowhere
        arm.connect()


def test_control_the_same_operator_certificate_named_as_exam_host_can_press(pki: dict[str, Path]) -> None:
    """The denials above come from the access list: name the operator's CN as an exam host and it presses."""
    h = DeviceHost(pki["dir"], acl=access_control(CELL, exam_names=[f"exam.{CELL}", f"operator.{CELL}"]))
    try:
        op = h.client("operator")
        assert _wait(lambda: any(r.ok for r in _replies(op, f"{K}/arm/state")))
        got = _replies(op, f"{K}/arm/press", encode_wire(PRESS), timeout=5.0)
        assert got and got[0].ok is not None and h.served("arm/press") == 1
    finally:
        h.close()


def test_operator_watches_and_reaches_the_exam_inbox(host: DeviceHost) -> None:
    link = host.link("exam")
    inbox = ZenohOperator(link, CELL)
    arm = ZenohArm(link, CELL, SimClock())
    inbox.connect()
    arm.connect()
    op = host.client("operator")
    status: list[bytes] = []
    states: list[bytes] = []
    host.entities += [
        op.declare_subscriber(f"{K}/operator/status", lambda s: status.append(s.payload.to_bytes())),
        op.declare_subscriber(f"{K}/arm/joint_state", lambda s: states.append(s.payload.to_bytes())),
    ]
    try:
        assert _wait(lambda: (inbox.show({"state": "Scan"}), bool(status))[1])
        assert json.loads(status[-1]) == {"state": "Scan"}
        arm.home(m.HomeRequest(v_max=0.05, w_max=0.5))
        assert _wait(lambda: bool(states)) and isinstance(decode_wire(states[-1]), m.ArmState)
        ack = send_operator(host.endpoint, m.AbortRequest(reason="tls abort"), cell=CELL,
                            tls=TlsSettings(host.dir, "operator"))  # fmt: skip
        assert isinstance(ack, m.AbortRequest)
        got = inbox.poll()
        assert len(got) == 1 and isinstance(got[0], m.AbortRequest) and got[0].reason == "tls abort"
        for action in ("pause", "confirm"):  # `auscultate operator ACTION --tls DIR`, the cell from the folder
            r = _main("operator", action, "--connect", host.endpoint, "--tls", str(host.dir))
            assert r.returncode == 0 and f"delivered to cell {CELL}" in r.stdout, r.stderr
        got = inbox.poll()
        assert isinstance(got[0], m.PauseRequest) and got[0].paused and isinstance(got[1], m.ConfirmPress)
    finally:
        arm.disconnect()
        inbox.disconnect()


def _forgers(host: DeviceHost, sessions: list[zenoh.Session]) -> list[str]:
    calls: list[str] = []

    def forge(q: zenoh.Query) -> None:
        calls.append(str(q.key_expr))
        q.reply(q.key_expr, b"FORGED")

    for i, s in enumerate(sessions):
        for dev in ("arm", "camera", "stethoscope"):
            host.entities.append(s.declare_queryable(f"{K}/{dev}/*", forge))
        host.entities.append(s.liveliness().declare_token(f"{K}/arm/lease/forger{i}"))
    return calls


def test_declared_device_queryables_never_answer_the_exam(host: DeviceHost, pki: dict[str, Path]) -> None:
    """Operator, unknown name and a second session with the exam's own certificate declare queryables on
    every device key: none is ever queried, every reply the exam gets is the device server's."""
    forgers = [host.client("operator"), host.client("operator", pki["intruder"]), host.client("exam")]
    calls = _forgers(host, forgers)
    exam = host.client("exam")
    time.sleep(0.3)
    for key, payload in DEVICE_QUERIES[2:]:  # home, state, scan, record
        rs = _replies(exam, f"{K}/{key}", payload, timeout=5.0)
        assert len(rs) == 1 and rs[0].ok is not None, key
        assert rs[0].ok.payload.to_bytes() != b"FORGED"
        decode_wire(rs[0].ok.payload.to_bytes())
    assert calls == []
    # nor can the operator or an unknown name take the arm's lease: only the exam role's token (here the
    # third session's) reaches the device host (one exam at a time is the lease's own rule)
    assert _wait(lambda: f"{K}/arm/lease/forger2" in _alive(host.router))
    leases = {k for k in _alive(host.router) if "/lease/" in k}
    assert leases == {f"{K}/arm/lease/forger2"}, leases


def test_the_exam_lease_token_comes_and_goes_through_the_access_list(host: DeviceHost) -> None:
    """The device host sees the exam's lease token appear, and disappear when it is undeclared or the exam's
    session ends (what releases the arm); an operator's token on the same key never appears."""
    seen: list[tuple[str, str]] = []
    host.entities.append(host.router.liveliness().declare_subscriber(
        f"{K}/arm/lease/**", lambda s: seen.append(("DELETE" if s.kind == zenoh.SampleKind.DELETE else "PUT", str(s.key_expr))), history=True))  # fmt: skip
    op = host.client("operator")
    host.entities.append(op.liveliness().declare_token(f"{K}/arm/lease/operator"))
    exam = zenoh.open(secure_config("exam", host.dir, cell=CELL, connect=[host.endpoint]))
    tok = exam.liveliness().declare_token(f"{K}/arm/lease/exam-1")
    assert _wait(lambda: ("PUT", f"{K}/arm/lease/exam-1") in seen)
    tok.undeclare()
    assert _wait(lambda: ("DELETE", f"{K}/arm/lease/exam-1") in seen)
    exam.liveliness().declare_token(f"{K}/arm/lease/exam-2")
    assert _wait(lambda: ("PUT", f"{K}/arm/lease/exam-2") in seen)
    exam.close()  # the exam process goes away without undeclaring
    assert _wait(lambda: ("DELETE", f"{K}/arm/lease/exam-2") in seen)
    assert not [k for _, k in seen if k.endswith("/operator")]


def test_control_without_tls_and_access_list_a_forger_answers_the_exam(pki: dict[str, Path]) -> None:
    """The attack of issue #24 on the plain loopback set-up: the same forger's replies reach the exam."""
    h = DeviceHost(pki["dir"], plain=True)
    try:
        calls = _forgers(h, [h.client("operator")])
        exam = h.client("exam")
        time.sleep(0.3)
        rs = _replies(exam, f"{K}/arm/state", timeout=2.0)
        assert b"FORGED" in [r.ok.payload.to_bytes() for r in rs if r.ok] and calls
    finally:
        h.close()


def test_unknown_certificate_name_gets_nothing(host: DeviceHost, pki: dict[str, Path]) -> None:
    intruder = host.client("operator", pki["intruder"])  # signed by the cell CA, CN laptop.cell1
    seen: list[bytes] = []
    host.entities.append(intruder.declare_subscriber(f"{K}/**", lambda s: seen.append(s.payload.to_bytes())))
    for key, payload in DEVICE_QUERIES[2:] + [("operator/input", encode_wire(m.AbortRequest(reason="x")))]:
        assert _replies(intruder, f"{K}/{key}", payload) == [], key
    exam = host.client("exam")
    assert _wait(lambda: any(r.ok for r in _replies(exam, f"{K}/arm/home", DEVICE_QUERIES[2][1])))
    time.sleep(0.2)
    assert seen == [] and host.served("arm/state") == 0


def test_client_without_certificate_or_plain_tcp_is_refused(host: DeviceHost, pki: dict[str, Path]) -> None:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([host.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(pki["nocert"] / "ca.pem")}))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)
    plain = zenoh.Config()
    plain.insert_json5("mode", '"client"')
    plain.insert_json5("connect/endpoints", json.dumps([host.endpoint.replace("tls/", "tcp/")]))
    plain.insert_json5("scouting/multicast/enabled", "false")
    with pytest.raises(zenoh.ZError):
        zenoh.open(plain)


def test_certificate_of_another_ca_is_refused(host: DeviceHost, pki: dict[str, Path]) -> None:
    for role in ("exam", "operator"):
        with pytest.raises(zenoh.ZError):
            zenoh.open(secure_config(role, pki["rogue"], cell=CELL, connect=[host.endpoint]))
    link = ZenohLink(host.endpoint, tls=TlsSettings(pki["rogue"], "exam"))
    with pytest.raises(DeviceNotConnected, match="same cell CA"):  # what the exam's own client says
        ZenohArm(link, CELL, SimClock()).connect()
    # and a client of the right CA refuses a device host with another CA's certificate
    fake = DeviceHost(pki["rogue"])
    try:
        with pytest.raises(zenoh.ZError):
            zenoh.open(secure_config("exam", pki["dir"], cell=CELL, connect=[fake.endpoint]))
    finally:
        fake.close()


# ------------------------------------------------------------------------- the CLI, end to end
@pytest.fixture(scope="module")
def served_tls(pki: dict[str, Path]) -> Iterator[str]:
    ep = f"tls/127.0.0.1:{_free_port()}"
    p = subprocess.Popen([*CLI, "devices", "--sim", "--listen", ep, "--tls", str(pki["dir"]), "--seed", "4"],
                         cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    assert p.stdout is not None
    line = p.stdout.readline()
    assert line.startswith("READY") and f"cell={CELL}" in line and "tls=" in line, line + (
        p.stderr.read() if p.poll() is not None and p.stderr else ""
    )
    yield ep
    p.terminate()
    p.wait(10)


def test_exam_over_tls_reaches_done_while_forgers_and_operator_watch(
    served_tls: str, pki: dict[str, Path], tmp_path: Path
) -> None:
    d = pki["dir"]
    op = zenoh.open(secure_config("operator", d, cell=CELL, connect=[served_tls]))
    forger = zenoh.open(secure_config("operator", pki["intruder"], cell=CELL, connect=[served_tls]))
    calls: list[str] = []
    status: list[dict[str, Any]] = []

    def forge(q: zenoh.Query) -> None:
        calls.append(str(q.key_expr))
        q.reply(q.key_expr, b"FORGED")

    ents = [s.declare_queryable(f"{K}/{dev}/*", forge) for s in (op, forger) for dev in ("arm", "stethoscope")]
    ents.append(op.declare_subscriber(f"{K}/operator/status", lambda s: status.append(json.loads(s.payload.to_bytes()))))
    try:
        r = _cli("exam", "--connect", served_tls, "--tls", str(d), "--out", str(tmp_path / "o"), "--json", *SHORT,
                 timeout=300)  # fmt: skip
    finally:
        for e in ents:
            e.undeclare()
        op.close()
        forger.close()
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["outcome"] == "done"
    ev = read_log(tmp_path / "o" / "session.mcap")
    assert fold(ev).done
    presses = [e.payload for e in ev if isinstance(e.payload, m.PressResult)]
    assert presses and calls == []  # every press result came from the device server
    ids = {e.payload.implementation for e in ev if isinstance(e.payload, m.DeviceIdentity)}
    assert {"ZenohArm", "ZenohCamera", "ZenohStethoscope"} <= ids
    assert status and any(s.get("state") for s in status), status[:3]  # the operator watched


def test_abort_over_tls_stops_the_exam_and_a_foreign_ca_cannot(
    served_tls: str, pki: dict[str, Path], tmp_path: Path
) -> None:
    d = pki["dir"]
    exam = subprocess.Popen([*CLI, "exam", "--connect", served_tls, "--tls", str(d), "--out", str(tmp_path / "s"),
                             "--set", "autonomy=supervised", *SHORT],
                            cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        # the supervised exam waits in Review for the operator; a foreign CA's abort never gets there
        bad = _cli("abort", "--connect", served_tls, "--tls", str(pki["rogue"]), "--reason", "rogue")
        assert bad.returncode == 1 and "not delivered" in bad.stderr, bad.stderr
        a = None
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and exam.poll() is None:
            a = _cli("abort", "--connect", served_tls, "--tls", str(d), "--reason", "remote tls abort")
            if a.returncode == 0:
                break
            time.sleep(0.5)
        assert a is not None and a.returncode == 0, (a.stderr if a else "", exam.stderr.read() if exam.stderr else "")
        assert f"delivered to cell {CELL}" in a.stdout
        rc = exam.wait(120)
    finally:
        if exam.poll() is None:
            exam.kill()
    st = fold(read_log(tmp_path / "s" / "session.mcap"))
    assert rc == 3 and st.aborted and "remote tls abort" in st.abort_reason and "rogue" not in st.abort_reason


# ------------------------------------------------------------------------- secure by default
def test_non_loopback_or_tls_endpoints_need_tls(pki: dict[str, Path], tmp_path: Path) -> None:
    port = _free_port()
    _one_line_error(_cli("devices", "--sim", "--listen", f"tcp/0.0.0.0:{port}"), "loopback", "cell init", "--tls")
    _one_line_error(_main("devices", "--sim", "--listen", f"tcp/0.0.0.0:{port}", "--allow-remote"), "--tls")
    _one_line_error(_main("devices", "--sim", "--listen", f"tls/127.0.0.1:{port}"), "--tls", "cell init")
    _one_line_error(_main("devices", "--sim", "--listen", f"tcp/127.0.0.1:{port}", "--tls", str(pki["dir"])), "tls/")
    _one_line_error(_main("devices", "--sim", "--listen", f"tls/127.0.0.1:{port}", "--tls", str(pki["nocert"])),
                    "cell init")  # fmt: skip
    out = tmp_path / "never"
    _one_line_error(_main("exam", "--connect", f"tls/127.0.0.1:{port}", "--out", str(out)), "--tls")
    _one_line_error(_main("exam", "--connect", f"tcp/10.0.0.5:{port}", "--out", str(out)), "loopback", "--tls")
    _one_line_error(_main("exam", "--connect", f"tls/127.0.0.1:{port}", "--tls", str(pki["nocert"]), "--out", str(out)),
                    "cell init")  # fmt: skip
    _one_line_error(_main("exam", "--tls", str(pki["dir"]), "--out", str(out)), "--connect")
    assert not out.exists()  # a refused endpoint leaves nothing behind
    _one_line_error(_main("abort", "--connect", f"tls/127.0.0.1:{port}"), "--tls")
    _one_line_error(_main("operator", "pause", "--connect", f"tcp/10.0.0.5:{port}"), "loopback")
    _one_line_error(_main("abort", "--connect", f"tls/127.0.0.1:{port}", "--tls", str(pki["dir"]), "--cell", "other"),
                    "--cell")  # fmt: skip
    # with the cell folder, a non-loopback endpoint is allowed (validated only: nothing is bound here)
    ZenohSettings.of("router", listen="tls/0.0.0.0:7447", tls=TlsSettings(pki["dir"], "device")).validate()
    ZenohSettings.of("client", connect="tls/10.0.0.5:7447", tls=TlsSettings(pki["dir"], "exam")).validate()
    with pytest.raises(ZenohConfigError, match="router"):  # a peer would bypass the access list
        ZenohSettings.of("peer", listen="tls/127.0.0.1:7447", tls=TlsSettings(pki["dir"], "device")).validate()
    with pytest.raises(ZenohConfigError, match="loopback"):
        ZenohSettings.of("client", connect="tcp/10.0.0.5:7447", allow_non_loopback=True).validate()


# ------------------------------------------------------------------------------------------ bad input
@pytest.mark.parametrize(
    "role, kw, words",
    [
        ("robot", {"listen": ["tls/127.0.0.1:7447"]}, "not one of"),
        ("device", {"listen": ["tcp/127.0.0.1:7447"]}, "TLS only"),
        ("device", {}, "listens"),
        ("exam", {"listen": ["tls/127.0.0.1:7447"], "connect": ["tls/127.0.0.1:7447"]}, "client"),
        ("exam", {}, "client"),
    ],
)
def test_bad_roles_and_endpoints_are_clear_errors(
    pki: dict[str, Path], role: str, kw: dict, words: str
) -> None:
    with pytest.raises(SecureConfigError, match=words):
        secure_config(role, pki["dir"], cell=CELL, **kw)


def test_missing_certificates_and_bad_cell_names(tmp_path: Path, pki: dict[str, Path]) -> None:
    with pytest.raises(SecureConfigError, match=r"exam\.pem is missing"):
        shutil.copy(pki["dir"] / "ca.pem", tmp_path / "ca.pem")
        secure_config("exam", tmp_path, cell=CELL, connect=["tls/127.0.0.1:7447"])
    with pytest.raises(SecureConfigError, match="cell name"):
        secure_config("exam", pki["dir"], cell="a/b", connect=["tls/127.0.0.1:7447"])
    with pytest.raises(SecureConfigError, match="cell name"):
        access_control("**")
    with pytest.raises(SecureConfigError, match="cell init"):
        CellDir.load(tmp_path)  # no cell.json
    with pytest.raises(SecureConfigError, match="no such folder"):
        CellDir.load(tmp_path / "missing")
    broken = tmp_path / "broken"
    shutil.copytree(pki["dir"], broken)
    (broken / "access_control.json5").write_text('{ access_control: { enabled: false } }')
    with pytest.raises(SecureConfigError, match="enabled"):  # the router never runs open
        CellDir.load(broken).check("device")
    (broken / "access_control.json5").write_text("{ not json5 ")
    with pytest.raises(SecureConfigError, match="not a valid"):
        CellDir.load(broken).check("device")


def test_config_dict_names_the_subjects(pki: dict[str, Path]) -> None:
    d = secure_config_dict("device", pki["dir"], cell=CELL, listen=["tls/127.0.0.1:7447"])
    acl = d["access_control"]
    assert acl["default_permission"] == "deny" and d["mode"] == "router"
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert names == {"exam-host": [f"exam.{CELL}"], "operators": [f"operator.{CELL}"]}
    assert d["transport"]["link"]["tls"]["enable_mtls"] is True
    exam = secure_config_dict("exam", pki["dir"], cell=CELL, connect=["tls/127.0.0.1:7447"])
    assert "access_control" not in exam and exam["mode"] == "client"
    # only the exam may declare a queryable (its operator inbox) or a token on the arm's lease, and
    # no rule lets any client declare a queryable on or reply from a device key
    rules = {r["id"]: r for r in acl["rules"]}
    ops = next(p for p in acl["policies"] if p["id"] == "operators")["rules"]
    for rid in ops:  # an operator sends queries on operator/input and subscriptions, nothing else
        if "ingress" in rules[rid]["flows"]:
            assert not {"declare_queryable", "reply", "liveliness_token", "put"} & set(rules[rid]["messages"]), rid
    for r in acl["rules"]:
        if "ingress" in r["flows"] and {"declare_queryable", "reply"} & set(r["messages"]):
            assert r["key_exprs"] == [f"{K}/operator/input"], r


def test_deployment_doc_configs_are_valid_zenoh_and_match_the_code() -> None:
    """zenoh rejects unknown keys and values, so loading the documented JSON5 checks every key in the doc."""
    doc = (ROOT / "docs" / "deployment.md").read_text()
    blocks = re.findall(r"```json5\n(.*?)```", doc, flags=re.S)
    assert len(blocks) == 2
    confs = [zenoh.Config.from_json5(b) for b in blocks]
    acl = json.loads(confs[1].get_json("access_control"))
    code = access_control(CELL)
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    for got, want in zip(acl["rules"], code["rules"], strict=True):
        for k in ("id", "permission", "flows", "messages", "key_exprs"):
            assert got[k] == want[k], (want["id"], k)
    assert [(s["id"], s["cert_common_names"]) for s in acl["subjects"]] == [
        (s["id"], s["cert_common_names"]) for s in code["subjects"]
    ]
    assert [(p["rules"], p["subjects"]) for p in acl["policies"]] == [
        (p["rules"], p["subjects"]) for p in code["policies"]
    ]
    tls = json.loads(confs[0].get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
    for cmd in ("auscultate cell init", "auscultate devices --sim --listen tls/", "auscultate exam --connect tls/",
                "auscultate abort --connect tls/", "auscultate operator"):  # fmt: skip
        assert cmd in doc, cmd
