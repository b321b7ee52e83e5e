"""A Zenoh configuration for a real cell: mutual TLS and an access-control list (see ``docs/deployment.md``).

Topology: the **device host** (the computer wired to the arm, camera and stethoscope) runs a Zenoh
*router* listening on ``tls/...`` only, with the device servers in its own session; the **exam host**
and any **operator** consoles connect to it as *clients*. Clients only talk through the router, so the
router's access-control list (ACL) sees, and filters, every message. Every link is TLS 1.3 with client
certificates (mTLS): a peer without a certificate signed by the cell's CA cannot open a session at all,
and plain TCP is not offered. The router identifies each client by its certificate's common name (CN,
``<role>.<cell>``) and applies :func:`access_control` (default deny).

A **cell folder** (``auscultate cell init DIR --cell NAME``, :func:`init_cell`) holds ``ca.pem`` (the
cell CA), ``<role>.pem``/``<role>.key`` for ``device``, ``exam`` and ``operator``, the router's ACL
``access_control.json5`` (read back by the router: edit it to add certificate names) and ``cell.json``
(the cell name). ``--tls DIR`` on ``auscultate devices``, ``exam --connect``, ``operator`` and ``abort``
reads it (:class:`CellDir`); each command uses its role's certificate. The certificates are made with the
``openssl`` CLI (the ``cryptography`` package is not a dependency); a hospital deployment uses its own PKI.

Config keys are those of zenoh 1.x (checked on eclipse-zenoh 1.10.2 against ``zenoh.Config()`` defaults
and exercised in ``tests/test_zenoh_tls.py``): ``transport/link/tls/{root_ca_certificate,
listen_certificate, listen_private_key, connect_certificate, connect_private_key, enable_mtls,
verify_name_on_connect, close_link_on_expiration}``, ``transport/link/protocols`` and
``access_control/{enabled, default_permission, rules, subjects, policies}`` with
``subjects[].cert_common_names``.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from auscultate.adapters.zenoh.errors import ZenohConfigError

__all__ = [
    "ACL_FILE",
    "CELL_FILE",
    "ROLES",
    "CellDir",
    "SecureConfigError",
    "access_control",
    "cert_paths",
    "common_name",
    "generate_dev_pki",
    "init_cell",
    "issue_certificate",
    "secure_config",
    "secure_config_dict",
]

Role = Literal["device", "exam", "operator"]
ROLES: tuple[str, ...] = ("device", "exam", "operator")

_CELL_RE = re.compile(r"^[A-Za-z0-9_-]+$")

#: Every ACL message type of zenoh 1.x.
ALL_MESSAGES = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)


class SecureConfigError(ZenohConfigError):
    """A secure configuration could not be built (bad role, endpoint, cell name, missing certificate)."""


def common_name(role: str, cell: str) -> str:
    """The certificate common name of ``role`` in ``cell``: ``<role>.<cell>``."""
    return f"{role}.{cell}"


def _check_cell(cell: str) -> None:
    if not isinstance(cell, str) or not _CELL_RE.match(cell):
        raise SecureConfigError(f"cell name {cell!r} must be letters, digits, '-' or '_' (it is a key chunk)")


def cert_paths(certs_dir: str | Path, role: str) -> tuple[Path, Path, Path]:
    """``(ca.pem, <role>.pem, <role>.key)`` in ``certs_dir``; a missing file is a clear error."""
    d = Path(certs_dir)
    paths = (d / "ca.pem", d / f"{role}.pem", d / f"{role}.key")
    for p in paths:
        if not p.is_file():
            raise SecureConfigError(
                f"certificate file {p} is missing; put the cell CA as ca.pem and this host's {role}.pem/{role}.key "
                "there (see docs/deployment.md; `auscultate cell init DIR --cell NAME` makes a test cell)"
            )
    return paths


def _rule(rid: str, flows: Sequence[str], messages: Sequence[str], keys: Sequence[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": list(flows), "messages": list(messages), "key_exprs": list(keys)}


def access_control(
    cell: str,
    exam_names: Sequence[str] | None = None,
    operator_names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The router's ACL (zenoh 1.x ``access_control`` section) for ``cell``; default deny.

    ``ingress`` is what the router accepts from a client, ``egress`` what it forwards to one. The device
    servers run in the router's own session, which the ACL does not filter: only the device host
    declares queryables on device keys and answers them; no rule lets a client do so.

    * exam (``exam.<cell>``): query the device keys ``arm/*``, ``camera/*``, ``stethoscope/*`` (motion,
      scans, audio) and get the replies; watch ``arm/joint_state`` and every liveliness token; declare its
      lease token ``arm/lease/**`` and its operator inbox (queryable ``operator/input``, publisher
      ``operator/status``, token ``operator/alive``);
    * operator (``operator.<cell>``): query ``operator/input`` (abort, pause, review, confirm) and get the
      exam's acknowledgement; watch ``operator/status``, ``arm/joint_state`` and liveliness tokens. No
      query on a device key (so no motion, no scan, no audio), no queryable, no token;
    * anyone else, with a certificate of the cell CA: nothing.
    """
    _check_cell(cell)
    exam = list(exam_names) if exam_names is not None else [common_name("exam", cell)]
    ops = list(operator_names) if operator_names is not None else [common_name("operator", cell)]
    if not exam:
        raise SecureConfigError("at least one exam host certificate name is needed")
    root = f"auscultation/{cell}"
    devices = [f"{root}/arm/*", f"{root}/camera/*", f"{root}/stethoscope/*"]
    state = [f"{root}/arm/joint_state"]
    inbox, status = f"{root}/operator/input", f"{root}/operator/status"
    live = ["declare_liveliness_subscriber", "liveliness_query"]
    rules = [
        _rule("exam-query-devices", ["ingress"], ["query"], devices),
        _rule("exam-device-replies", ["egress"], ["reply"], devices),
        _rule("watch-state", ["ingress"], ["declare_subscriber"], state),
        _rule("watch-state-out", ["egress"], ["put"], state),
        _rule("watch-liveliness", ["ingress"], live, [f"{root}/**"]),
        _rule("watch-liveliness-out", ["egress"], ["liveliness_token"], [f"{root}/**"]),
        _rule("exam-lease", ["ingress"], ["liveliness_token"], [f"{root}/arm/lease/**"]),
        _rule("exam-inbox", ["ingress"], ["declare_queryable", "reply"], [inbox]),
        _rule("exam-inbox-out", ["egress"], ["query"], [inbox]),
        _rule("exam-status", ["ingress"], ["put", "liveliness_token"], [status, f"{root}/operator/alive"]),
        _rule("exam-status-out", ["egress"], ["declare_subscriber"], [status]),
        _rule("operator-send", ["ingress"], ["query"], [inbox]),
        _rule("operator-send-out", ["egress"], ["reply"], [inbox]),
        _rule("operator-watch", ["ingress"], ["declare_subscriber"], [status]),
        _rule("operator-watch-out", ["egress"], ["put"], [status]),
    ]
    exam_rules = [
        "exam-query-devices", "exam-device-replies", "watch-state", "watch-state-out", "watch-liveliness",
        "watch-liveliness-out", "exam-lease", "exam-inbox", "exam-inbox-out", "exam-status", "exam-status-out",
    ]  # fmt: skip
    op_rules = [
        "operator-send", "operator-send-out", "operator-watch", "operator-watch-out", "watch-state",
        "watch-state-out", "watch-liveliness", "watch-liveliness-out",
    ]  # fmt: skip
    subjects = [{"id": "exam-host", "cert_common_names": exam}]
    policies = [{"id": "exam", "rules": exam_rules, "subjects": ["exam-host"]}]
    if ops:
        subjects.append({"id": "operators", "cert_common_names": ops})
        policies.append({"id": "operators", "rules": op_rules, "subjects": ["operators"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def secure_config_dict(
    role: str,
    certs_dir: str | Path,
    *,
    cell: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    exam_names: Sequence[str] | None = None,
    operator_names: Sequence[str] | None = None,
    acl: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The configuration of :func:`secure_config` as a plain dict (JSON5-ready: write it for ``zenohd -c``)."""
    if role not in ROLES:
        raise SecureConfigError(f"role {role!r} is not one of {', '.join(ROLES)}")
    _check_cell(cell)
    listen, connect = list(listen), list(connect)
    for ep in listen + connect:
        if not isinstance(ep, str) or not ep.startswith("tls/"):
            raise SecureConfigError(
                f"endpoint {ep!r} is not a tls/HOST:PORT endpoint; a secure cell offers TLS only"
            )
    if role == "device" and not listen:
        raise SecureConfigError("the device host listens: give listen=['tls/<address>:<port>']")
    if role != "device" and (listen or not connect):
        raise SecureConfigError(
            f"the {role} host is a client: give connect=['tls/<device host>:<port>'] and no listen endpoints"
        )
    ca, cert, key = cert_paths(certs_dir, role)
    tls: dict[str, Any] = {
        "root_ca_certificate": str(ca.resolve()),
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }
    if role == "device":
        tls |= {"listen_certificate": str(cert.resolve()), "listen_private_key": str(key.resolve())}
    else:
        tls |= {"connect_certificate": str(cert.resolve()), "connect_private_key": str(key.resolve())}
    conf: dict[str, Any] = {
        "mode": "router" if role == "device" else "client",
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"protocols": ["tls"], "tls": tls}},
    }
    if role == "device":
        conf["access_control"] = acl if acl is not None else access_control(cell, exam_names, operator_names)
    return conf


def secure_config(
    role: str,
    certs_dir: str | Path,
    *,
    cell: str,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    exam_names: Sequence[str] | None = None,
    operator_names: Sequence[str] | None = None,
    acl: dict[str, Any] | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config`` for ``role`` (``device`` listens as a router with the ACL; ``exam`` and ``operator``
    connect as clients) with mutual TLS from ``certs_dir`` (``ca.pem``, ``<role>.pem``, ``<role>.key``).
    ``acl`` replaces the router's :func:`access_control` (e.g. the one read from a cell folder)."""
    d = secure_config_dict(
        role,
        certs_dir,
        cell=cell,
        listen=listen,
        connect=connect,
        exam_names=exam_names,
        operator_names=operator_names,
        acl=acl,
    )
    conf = zenoh.Config()
    try:
        conf.insert_json5("mode", json.dumps(d["mode"]))
        conf.insert_json5("listen/endpoints", json.dumps(d["listen"]["endpoints"]))
        conf.insert_json5("connect/endpoints", json.dumps(d["connect"]["endpoints"]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("transport/link/protocols", json.dumps(d["transport"]["link"]["protocols"]))
        conf.insert_json5("transport/link/tls", json.dumps(d["transport"]["link"]["tls"]))
        if "access_control" in d:
            conf.insert_json5("access_control", json.dumps(d["access_control"]))
    except Exception as e:  # zenoh raises its own ZError for a key it does not know
        raise SecureConfigError(f"zenoh rejected the secure configuration: {e}") from None
    return conf


# ----------------------------------------------------------------------------------- development PKI
def _openssl(args: list[str], openssl: str) -> None:
    exe = shutil.which(openssl)
    if exe is None:
        raise SecureConfigError(
            f"the {openssl!r} command is needed to generate certificates; install OpenSSL"
        )
    r = subprocess.run([exe, *args], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise SecureConfigError(f"openssl {args[0]} failed: {r.stderr.strip().splitlines()[-1:]}")


def issue_certificate(
    certs_dir: str | Path,
    stem: str,
    cn: str,
    *,
    hosts: Sequence[str] = (),
    days: int = 30,
    ca_dir: str | Path | None = None,
    openssl: str = "openssl",
) -> tuple[Path, Path]:
    """Write ``<stem>.pem``/``<stem>.key`` (EC P-256, CN ``cn``, SANs ``hosts``) signed by the CA in ``ca_dir``
    (``ca.pem``/``ca.key``; default ``certs_dir``). Returns (certificate, key)."""
    d = Path(certs_dir)
    ca = Path(ca_dir) if ca_dir is not None else d
    d.mkdir(parents=True, exist_ok=True)
    key, csr, pem, ext = d / f"{stem}.key", d / f"{stem}.csr", d / f"{stem}.pem", d / f"{stem}.ext"
    _openssl(
        ["req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes", "-keyout", str(key),
         "-out", str(csr), "-subj", f"/CN={cn}"],
        openssl,
    )  # fmt: skip
    sans = [
        f"IP:{h}" if re.fullmatch(r"[0-9.]+|[0-9a-fA-F:]*:[0-9a-fA-F:]*", h) else f"DNS:{h}" for h in hosts
    ]
    lines = [
        "basicConstraints=CA:FALSE",
        "keyUsage=digitalSignature",
        "extendedKeyUsage=serverAuth,clientAuth",
    ]
    if sans:
        lines.append("subjectAltName=" + ",".join(sans))
    ext.write_text("\n".join(lines) + "\n")
    _openssl(
        ["x509", "-req", "-in", str(csr), "-CA", str(ca / "ca.pem"), "-CAkey", str(ca / "ca.key"),
         "-CAcreateserial", "-out", str(pem), "-days", str(days), "-extfile", str(ext)],
        openssl,
    )  # fmt: skip
    csr.unlink(missing_ok=True)
    ext.unlink(missing_ok=True)
    key.chmod(0o600)
    return pem, key


def generate_dev_pki(
    certs_dir: str | Path,
    cell: str,
    *,
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    days: int = 30,
    openssl: str = "openssl",
) -> dict[str, Path]:
    """A throw-away CA and one certificate per role for a test or bench cell, in ``certs_dir``.

    Writes ``ca.pem``/``ca.key`` and ``<role>.pem``/``<role>.key`` for ``device`` (SANs ``hosts``: the
    names clients use to reach it), ``exam`` and ``operator`` (CN ``<role>.<cell>``). Not for patients:
    keep a real CA's key off the cell's computers."""
    _check_cell(cell)
    d = Path(certs_dir)
    d.mkdir(parents=True, exist_ok=True)
    _openssl(
        ["req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
         "-keyout", str(d / "ca.key"), "-out", str(d / "ca.pem"), "-days", str(days),
         "-subj", f"/CN=auscultation {cell} test CA"],
        openssl,
    )  # fmt: skip
    (d / "ca.key").chmod(0o600)
    out = {"ca": d / "ca.pem"}
    for role in ROLES:
        pem, _ = issue_certificate(
            d,
            role,
            common_name(role, cell),
            hosts=hosts if role == "device" else (),
            days=days,
            openssl=openssl,
        )
        out[role] = pem
    return out


# ------------------------------------------------------------------------------------- cell folder
CELL_FILE = "cell.json"
ACL_FILE = "access_control.json5"
_HOST_RE = re.compile(r"^(?:[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")
_CELL_FILES = ("ca.pem", "ca.key", "ca.srl", CELL_FILE, ACL_FILE) + tuple(
    f"{r}.{ext}" for r in ROLES for ext in ("pem", "key")
)


def _check_host(host: str) -> str:
    import ipaddress

    h = host.strip()
    try:
        return str(ipaddress.ip_address(h.strip("[]")))
    except ValueError:
        pass
    if not _HOST_RE.match(h) or len(h) > 253:
        raise SecureConfigError(
            f"--host {host!r} is not a host name or an IP address (the name clients use to reach the device host)"
        )
    return h


@dataclass(frozen=True)
class CellDir:
    """A cell folder made by :func:`init_cell` (``auscultate cell init``): certificates, ACL, cell name."""

    path: Path
    cell: str

    @staticmethod
    def load(path: str | Path) -> CellDir:
        d = Path(path)
        hint = f"run `auscultate cell init {d} --cell NAME` first (or give the folder it wrote)"
        if not d.is_dir():
            raise SecureConfigError(f"--tls {d}: no such folder; {hint}")
        f = d / CELL_FILE
        try:
            meta = json.loads(f.read_text())
            cell = meta["cell"]
        except FileNotFoundError:
            raise SecureConfigError(f"--tls {d} is not a cell folder (no {CELL_FILE}); {hint}") from None
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SecureConfigError(f"--tls {d}: {f} is unreadable ({type(e).__name__}); {hint}") from None
        _check_cell(cell)
        return CellDir(d, cell)

    def acl(self) -> dict[str, Any]:
        """The router's ACL as written in ``access_control.json5`` (parsed and checked by zenoh itself)."""
        f = self.path / ACL_FILE
        if not f.is_file():
            raise SecureConfigError(f"{f} is missing: the device host needs the cell's access list")
        try:
            acl = json.loads(zenoh.Config.from_file(str(f)).get_json("access_control"))
        except Exception as e:  # noqa: BLE001 - zenoh raises its own ZError for a bad file
            raise SecureConfigError(f"{f} is not a valid zenoh access_control file: {e}") from None
        if not isinstance(acl, dict) or acl.get("enabled") is not True:
            raise SecureConfigError(f"{f}: access_control must be enabled (the router refuses to run open)")
        return acl

    def config(self, role: str, *, listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Config:
        """The ``zenoh.Config`` of ``role`` (the device host's includes the ACL from this folder)."""
        acl = self.acl() if role == "device" else None
        return secure_config(role, self.path, cell=self.cell, listen=listen, connect=connect, acl=acl)

    def check(self, role: str) -> None:
        """Raise :class:`SecureConfigError` unless this folder has what ``role`` needs."""
        cert_paths(self.path, role)
        if role == "device":
            self.acl()


def init_cell(
    path: str | Path,
    cell: str,
    hosts: Sequence[str] = (),
    *,
    days: int = 30,
    force: bool = False,
    openssl: str = "openssl",
) -> dict[str, Path]:
    """Write a test cell folder: a CA, the device/exam/operator certificates, the ACL and ``cell.json``.

    The device certificate names ``localhost``, ``127.0.0.1`` and ``hosts`` (how clients reach the
    device host; checked on connect). A non-empty folder is refused unless ``force``. Returns the paths
    written, by name."""
    _check_cell(cell)
    names = list(dict.fromkeys(["localhost", "127.0.0.1", *(_check_host(h) for h in hosts)]))
    if not isinstance(days, int) or not 1 <= days <= 3650:
        raise SecureConfigError(f"--days {days}: give a whole number of days, 1 to 3650")
    d = Path(path)
    if d.exists() and not d.is_dir():
        raise SecureConfigError(f"{d} exists and is not a folder; give a folder path")
    if d.is_dir() and any(d.iterdir()) and not force:
        raise SecureConfigError(f"{d} is not empty; use --force to overwrite a cell folder there or pick another")
    try:
        d.mkdir(parents=True, exist_ok=True)
        for name in _CELL_FILES:
            (d / name).unlink(missing_ok=True)
    except OSError as e:
        raise SecureConfigError(f"cannot write the cell folder {d}: {e.strerror}") from None
    out = generate_dev_pki(d, cell, hosts=names, days=days, openssl=openssl)
    acl = access_control(cell)
    try:
        (d / ACL_FILE).write_text(
            "// Access list of cell " + cell + " (zenoh 1.x access_control; default deny). Written by\n"
            "// `auscultate cell init`; the device host reads it at start. See docs/deployment.md.\n"
            + json.dumps({"access_control": acl}, indent=2)
            + "\n"
        )
        (d / CELL_FILE).write_text(
            json.dumps(
                {
                    "cell": cell,
                    "device_hosts": names,
                    "common_names": {r: common_name(r, cell) for r in ROLES},
                    "days": days,
                },
                indent=2,
            )
            + "\n"
        )
    except OSError as e:
        raise SecureConfigError(f"cannot write the cell folder {d}: {e.strerror}") from None
    out["acl"] = d / ACL_FILE
    out["cell"] = d / CELL_FILE
    return out
