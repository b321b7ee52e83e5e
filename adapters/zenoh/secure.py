"""A Zenoh configuration for a real cell: mutual TLS and an access-control list (see ``docs/deployment.md``).

Topology: the **device host** (the computer wired to the arm, camera and stethoscope) runs a Zenoh
*router* listening on ``tls/...`` only; the **exam host** and any **operator** consoles connect to it as
*clients*. Clients only talk through the router, so the router's access-control list (ACL) sees, and
filters, every message. Every link is TLS 1.3 with client certificates (mTLS): a peer without a
certificate signed by the cell's CA cannot open a session at all, and plain TCP is not offered.

The router identifies each client by its certificate's common name (CN) and applies (default deny):

* exam host (``exam.<cell>``): everything under ``auscultation/<cell>/**`` (commands, replies, state
  streams, liveliness);
* operator consoles (``operator.<cell>``): read-only monitoring of ``auscultation/<cell>/**`` (subscribe,
  liveliness) and ``put``/``get`` on ``auscultation/<cell>/operator/**`` (abort, pause, review). They
  cannot query or put the arm's command keys ``auscultation/<cell>/arm/**``;
* anyone else (a valid certificate with another CN): nothing.

Certificates live in one folder per host: ``ca.pem`` (the cell CA), ``<role>.pem`` and ``<role>.key``
(PEM, PKCS#8 key). :func:`generate_dev_pki` makes such folders with the ``openssl`` CLI for tests and
bench cells; a hospital deployment uses its own PKI.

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
from pathlib import Path
from typing import Any, Literal

import zenoh

__all__ = [
    "ROLES",
    "SecureConfigError",
    "access_control",
    "cert_paths",
    "common_name",
    "generate_dev_pki",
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


class SecureConfigError(ValueError):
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
                "there (see docs/deployment.md, or generate_dev_pki() for a test cell)"
            )
    return paths


def access_control(
    cell: str,
    exam_names: Sequence[str] | None = None,
    operator_names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The router's ACL (zenoh 1.x ``access_control`` section) for ``cell``; see the module doc."""
    _check_cell(cell)
    exam = list(exam_names) if exam_names is not None else [common_name("exam", cell)]
    ops = list(operator_names) if operator_names is not None else [common_name("operator", cell)]
    if not exam:
        raise SecureConfigError("at least one exam host certificate name is needed")
    root = f"auscultation/{cell}"
    rules = [
        {
            "id": "exam-all",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": list(ALL_MESSAGES),
            "key_exprs": [f"{root}/**"],
        },
        {
            "id": "watch-in",
            "permission": "allow",
            "flows": ["ingress"],
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": [f"{root}/**"],
        },
        {
            "id": "watch-out",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put", "delete", "liveliness_token", "reply"],
            "key_exprs": [f"{root}/**"],
        },
        {
            "id": "operator-commands",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": ["put", "query", "reply", "declare_queryable", "declare_subscriber"],
            "key_exprs": [f"{root}/operator/**"],
        },
    ]
    subjects = [{"id": "exam-host", "cert_common_names": exam}]
    policies = [{"id": "exam", "rules": ["exam-all"], "subjects": ["exam-host"]}]
    if ops:
        subjects.append({"id": "operators", "cert_common_names": ops})
        policies.append(
            {
                "id": "operators",
                "rules": ["watch-in", "watch-out", "operator-commands"],
                "subjects": ["operators"],
            }
        )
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
        conf["access_control"] = access_control(cell, exam_names, operator_names)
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
) -> zenoh.Config:
    """A ``zenoh.Config`` for ``role`` (``device`` listens as a router with the ACL; ``exam`` and ``operator``
    connect as clients) with mutual TLS from ``certs_dir`` (``ca.pem``, ``<role>.pem``, ``<role>.key``)."""
    d = secure_config_dict(
        role,
        certs_dir,
        cell=cell,
        listen=listen,
        connect=connect,
        exam_names=exam_names,
        operator_names=operator_names,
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
