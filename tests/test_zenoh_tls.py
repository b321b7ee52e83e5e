"""Secure Zenoh deployment on loopback: mutual TLS with generated test certificates and the cell's ACL."""

from __future__ import annotations

import shutil
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from auscultate.adapters.zenoh.secure import (
    SecureConfigError,
    access_control,
    generate_dev_pki,
    issue_certificate,
    secure_config,
    secure_config_dict,
)

pytestmark = pytest.mark.skipif(
    shutil.which("openssl") is None, reason="the openssl CLI is needed to make test certificates"
)

CELL = "cell1"
ARM = f"auscultation/{CELL}/arm/press"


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


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("pki")
    generate_dev_pki(d, CELL, days=1)
    # a valid certificate from the same CA with a name the ACL does not know
    issue_certificate(d, "intruder", f"laptop.{CELL}", days=1)
    rogue = tmp_path_factory.mktemp("rogue")
    generate_dev_pki(rogue, CELL, days=1)  # another CA, same names: must not get in
    return {"dir": d, "rogue": rogue}


class Cell:
    def __init__(self, pki: dict[str, Path], exam_names: list[str] | None = None) -> None:
        self.dir = pki["dir"]
        self.endpoint = f"tls/127.0.0.1:{_free_port()}"
        conf = secure_config("device", self.dir, cell=CELL, listen=[self.endpoint], exam_names=exam_names)
        self.router = zenoh.open(conf)
        self.queries: list[str] = []
        self.puts: list[bytes] = []

        def on_query(q: zenoh.Query) -> None:
            self.queries.append(str(q.key_expr))
            q.reply(q.key_expr, b"pressed")

        self.entities: list[Any] = [
            self.router.declare_queryable(f"auscultation/{CELL}/arm/*", on_query),
            self.router.declare_subscriber(
                f"auscultation/{CELL}/arm/**", lambda s: self.puts.append(s.payload.to_bytes())
            ),
        ]
        self.pub = self.router.declare_publisher(f"auscultation/{CELL}/arm/joint_state")
        self.entities.append(self.router.liveliness().declare_token(f"auscultation/{CELL}/arm/alive"))
        self.sessions: list[zenoh.Session] = []

    def client(self, role: str, certs_dir: Path | None = None, stem: str | None = None) -> zenoh.Session:
        d = certs_dir or self.dir
        if stem is not None:  # a certificate under another file name: present it as this role's files
            tmp = d / f"as-{stem}"
            tmp.mkdir(exist_ok=True)
            shutil.copy(d / "ca.pem", tmp / "ca.pem")
            shutil.copy(d / f"{stem}.pem", tmp / f"{role}.pem")
            shutil.copy(d / f"{stem}.key", tmp / f"{role}.key")
            d = tmp
        s = zenoh.open(secure_config(role, d, cell=CELL, connect=[self.endpoint]))
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in self.sessions:
            s.close()
        for e in self.entities:
            e.undeclare()
        self.pub.undeclare()
        self.router.close()


@pytest.fixture()
def cell(pki: dict[str, Path]) -> Iterator[Cell]:
    c = Cell(pki)
    yield c
    c.close()


def _get(s: zenoh.Session, key: str) -> list[bytes]:
    return [r.ok.payload.to_bytes() for r in s.get(key, timeout=1.0) if r.ok is not None]


def test_exam_host_commands_the_arm(cell: Cell) -> None:
    exam = cell.client("exam")
    assert _wait(lambda: _get(exam, ARM) == [b"pressed"])
    exam.put(f"auscultation/{CELL}/arm/stop", b"stop")
    assert _wait(lambda: b"stop" in cell.puts)


def _alive(s: zenoh.Session) -> list[str]:
    return [
        str(r.ok.key_expr) for r in s.liveliness().get(f"auscultation/{CELL}/*/alive", timeout=1.0) if r.ok
    ]


def test_liveliness_passes_the_acl_for_exam_and_operator(cell: Cell) -> None:
    """The exam detects a lost device by its liveliness token: the ACL must let tokens through."""
    exam = cell.client("exam")
    op = cell.client("operator")
    assert _wait(lambda: _alive(exam) == [f"auscultation/{CELL}/arm/alive"])
    assert _wait(lambda: _alive(op) == [f"auscultation/{CELL}/arm/alive"])
    intruder = cell.client("exam", stem="intruder")
    assert _alive(intruder) == []


def test_operator_certificate_cannot_command_the_arm(cell: Cell) -> None:
    exam = cell.client("exam")
    assert _wait(lambda: _get(exam, ARM) == [b"pressed"])  # the queryable is reachable...
    n = len(cell.queries)
    op = cell.client("operator")
    assert _get(op, ARM) == []  # ...but not for the operator's certificate
    op.put(f"auscultation/{CELL}/arm/press", b"evil")
    time.sleep(0.3)
    assert len(cell.queries) == n and b"evil" not in cell.puts


def test_control_the_same_operator_certificate_named_in_the_acl_gets_through(pki: dict[str, Path]) -> None:
    """The denial above comes from the ACL: list the operator's CN as an exam host and its get is answered."""
    c = Cell(pki, exam_names=[f"exam.{CELL}", f"operator.{CELL}"])
    try:
        op = c.client("operator")
        assert _wait(lambda: _get(op, ARM) == [b"pressed"])
    finally:
        c.close()


def test_operator_watches_state_and_reaches_the_exam(cell: Cell) -> None:
    exam = cell.client("exam")
    op = cell.client("operator")
    seen: list[bytes] = []
    sub = op.declare_subscriber(
        f"auscultation/{CELL}/arm/joint_state", lambda s: seen.append(s.payload.to_bytes())
    )
    got: list[bytes] = []
    exam_sub = exam.declare_subscriber(
        f"auscultation/{CELL}/operator/**", lambda s: got.append(s.payload.to_bytes())
    )
    assert _wait(lambda: (cell.pub.put(b"state"), bool(seen))[1])
    assert _wait(lambda: (op.put(f"auscultation/{CELL}/operator/abort", b"abort"), b"abort" in got)[1])
    sub.undeclare()
    exam_sub.undeclare()


def test_unknown_certificate_name_gets_nothing(cell: Cell) -> None:
    exam = cell.client("exam")
    assert _wait(lambda: _get(exam, ARM) == [b"pressed"])
    intruder = cell.client("exam", stem="intruder")  # signed by the cell CA, CN laptop.cell1
    assert _get(intruder, ARM) == []
    seen: list[bytes] = []
    sub = intruder.declare_subscriber(f"auscultation/{CELL}/**", lambda s: seen.append(s.payload.to_bytes()))
    for _ in range(5):
        cell.pub.put(b"state")
        time.sleep(0.05)
    assert seen == []
    sub.undeclare()


def test_foreign_ca_and_plain_tcp_are_refused(cell: Cell, pki: dict[str, Path]) -> None:
    rogue = pki["rogue"]
    with pytest.raises(zenoh.ZError):
        zenoh.open(secure_config("exam", rogue, cell=CELL, connect=[cell.endpoint]))
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{cell.endpoint.replace("tls/", "tcp/")}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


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


def test_config_dict_names_the_subjects(pki: dict[str, Path]) -> None:
    d = secure_config_dict("device", pki["dir"], cell=CELL, listen=["tls/127.0.0.1:7447"])
    acl = d["access_control"]
    assert acl["default_permission"] == "deny" and d["mode"] == "router"
    names = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert names == {"exam-host": [f"exam.{CELL}"], "operators": [f"operator.{CELL}"]}
    assert d["transport"]["link"]["tls"]["enable_mtls"] is True
    exam = secure_config_dict("exam", pki["dir"], cell=CELL, connect=["tls/127.0.0.1:7447"])
    assert "access_control" not in exam and exam["mode"] == "client"


def test_deployment_doc_configs_are_valid_zenoh_and_match_the_code() -> None:
    """zenoh rejects unknown keys and values, so loading the documented JSON5 checks every key in the doc."""
    import json
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "deployment.md").read_text()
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
