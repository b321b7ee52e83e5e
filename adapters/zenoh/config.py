"""Zenoh session configuration: explicit endpoints, no multicast scouting, no gossip, loopback or TLS.

Every Zenoh-facing command builds its session here (see ``docs/zenoh.md``). Defaults are the safe ones
for a single machine: the mode is given, listen/connect endpoints are explicit (a peer's default would
listen on every interface), multicast scouting and gossip are off. Secure by default: an endpoint whose
host is not a loopback address (``127.0.0.0/8``, ``::1``, ``localhost``) is refused unless the session
runs with mutual TLS and the cell's access list (``tls``: a cell folder of ``auscultate cell init``,
see :mod:`auscultate.adapters.zenoh.secure`); with ``tls`` every endpoint is ``tls/...``, and a
``tls/...`` endpoint needs ``tls``. ``allow_non_loopback`` (``--allow-remote``) no longer opens a
plain-TCP endpoint to the network. eclipse-zenoh 1.10's ``Config.insert_json5`` takes JSON5 *strings*;
we build them with ``json``.
"""

from __future__ import annotations

import ipaddress
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol

import zenoh

from auscultate.adapters.zenoh.errors import ZenohConfigError

__all__ = [
    "DEFAULT_ENDPOINT",
    "KEY_ROOT",
    "NEEDS_TLS",
    "TlsSettings",
    "ZenohConfigError",
    "ZenohSettings",
    "check_endpoint",
    "device_key",
    "make_config",
    "open_session",
]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
KEY_ROOT = "auscultation"
Mode = Literal["peer", "client", "router"]
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|ws)/(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})$")
_CELL = re.compile(r"^[A-Za-z0-9_\-]+$")


NEEDS_TLS = (
    "a cell reachable from other machines runs with mutual TLS only: run `auscultate cell init DIR --cell NAME "
    "--host HOST` and pass --tls DIR with a tls/HOST:PORT endpoint"
)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_endpoint(endpoint: str, allow_non_loopback: bool = False) -> str:
    """Validate ``proto/host:port``; refuse non-loopback hosts unless ``allow_non_loopback`` (which only
    a TLS session sets: see :meth:`ZenohSettings.validate`)."""
    m = _ENDPOINT.match(endpoint.strip()) if isinstance(endpoint, str) else None
    if m is None:
        raise ZenohConfigError(
            f"endpoint {endpoint!r} is not of the form tcp/127.0.0.1:7447 (proto/host:port)"
        )
    host, port = m.group(2).strip("[]"), int(m.group(3))
    if not 0 <= port <= 65535:
        raise ZenohConfigError(f"endpoint {endpoint!r}: port {port} is outside 0..65535")
    if not allow_non_loopback and not is_loopback(host):
        raise ZenohConfigError(f"endpoint {endpoint!r} is not a loopback address; {NEEDS_TLS}")
    return endpoint.strip()


def check_cell(cell: str) -> str:
    if not isinstance(cell, str) or not _CELL.match(cell):
        raise ZenohConfigError(
            f"cell name {cell!r} must be letters, digits, '_' or '-' (it is a key segment)"
        )
    return cell


def device_key(cell: str, device: str, op: str) -> str:
    """``auscultation/<cell>/<device>/<op>``."""
    return f"{KEY_ROOT}/{check_cell(cell)}/{device}/{op}"


@dataclass(frozen=True)
class TlsSettings:
    """Mutual TLS from a cell folder (``auscultate cell init``) for one ``role``: device, exam, operator."""

    certs_dir: Path
    role: str


@dataclass(frozen=True)
class ZenohSettings:
    """What a session needs: mode, endpoints, scouting; see the module docstring for the defaults."""

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False
    allow_non_loopback: bool = False
    tls: TlsSettings | None = None

    @staticmethod
    def of(
        mode: Mode = "peer",
        listen: str | Sequence[str] | None = None,
        connect: str | Sequence[str] | None = None,
        allow_non_loopback: bool = False,
        tls: TlsSettings | None = None,
    ) -> ZenohSettings:
        def tup(v: str | Sequence[str] | None) -> tuple[str, ...]:
            if v is None:
                return ()
            return (v,) if isinstance(v, str) else tuple(v)

        return ZenohSettings(
            mode=mode, listen=tup(listen), connect=tup(connect), allow_non_loopback=allow_non_loopback, tls=tls
        )

    def validate(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ZenohConfigError(f"mode={self.mode!r} must be 'peer', 'client' or 'router'")
        for ep in self.listen + self.connect:
            try:
                ep = check_endpoint(ep, allow_non_loopback=self.tls is not None)
            except ZenohConfigError as e:
                if self.allow_non_loopback and "loopback" in str(e):  # the old --allow-remote: no longer enough
                    raise ZenohConfigError(f"{e} (--allow-remote alone no longer opens a plain endpoint)") from None
                raise
            if self.tls is None and ep.startswith("tls/"):
                raise ZenohConfigError(
                    f"endpoint {ep!r} needs the cell's certificates: pass --tls DIR (a folder written by "
                    "`auscultate cell init DIR --cell NAME`)"
                )
            if self.tls is not None and not ep.startswith("tls/"):
                raise ZenohConfigError(
                    f"endpoint {ep!r}: with --tls every endpoint is tls/HOST:PORT (a secure cell offers TLS only)"
                )
        if self.mode == "client" and self.listen:
            raise ZenohConfigError("a client session does not listen; give connect endpoints only")
        if self.mode == "client" and not self.connect:
            raise ZenohConfigError("a client session needs a connect endpoint, e.g. tcp/127.0.0.1:7447")
        if self.mode in ("peer", "router") and not self.listen and not self.connect:
            raise ZenohConfigError(f"a {self.mode} session needs a listen or connect endpoint")
        if self.tls is not None:
            want = "router" if self.tls.role == "device" else "client"
            if self.mode != want:
                raise ZenohConfigError(
                    f"with --tls the {self.tls.role} host runs a zenoh {want}, not a {self.mode} (peers would "
                    "bypass the router's access list)"
                )
            from auscultate.adapters.zenoh.secure import CellDir

            CellDir.load(self.tls.certs_dir).check(self.tls.role)


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """A ``zenoh.Config`` for ``settings`` (validated first)."""
    settings.validate()
    if settings.tls is not None:
        from auscultate.adapters.zenoh.secure import CellDir

        cell = CellDir.load(settings.tls.certs_dir)
        return cell.config(settings.tls.role, listen=settings.listen, connect=settings.connect)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    if settings.mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(settings.multicast_scouting)))
    conf.insert_json5("scouting/gossip/enabled", json.dumps(bool(settings.gossip)))
    return conf


class Declared(Protocol):
    """A Zenoh entity that is undeclared when done with (subscriber, queryable, publisher, token)."""

    def undeclare(self) -> None: ...


def undeclare(*entities: Declared | None) -> None:
    """Undeclare Zenoh entities (subscribers, queryables, publishers, tokens), last first; ``None`` and
    entities already gone (a closing session) are passed over."""
    for e in reversed(entities):
        if e is None:
            continue
        try:
            e.undeclare()
        except zenoh.ZError:
            pass


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a session; a failure to connect or listen is a :class:`ConnectionError` with the endpoints."""
    conf = make_config(settings)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        eps = ", ".join(settings.listen + settings.connect)
        hint = ""
        if settings.tls is not None and settings.connect:
            hint = (
                f" (with --tls {settings.tls.certs_dir}: is the device host up, and does it trust the same cell CA,"
                " with a certificate for this host name?)"
            )
        raise ConnectionError(f"cannot open a zenoh {settings.mode} session on {eps}: {e}{hint}") from None
