"""The Zenoh data bus: telemetry out, commands in, and a status queryable.

Key expressions (``docs/bus.md`` has the payloads):

``rig/<rig_id>/<topic>``
    telemetry, one JSON message per sample (``rig.messages.encode``), encoding
    ``application/json``, attachment = the log time ``t_ns`` as 8 bytes little-endian;
``rig/<rig_id>/cmd/<name>``
    commands: a query whose payload is the command's JSON object, answered with one
    :class:`rig.commands.CommandReply`;
``rig/<rig_id>/status``
    a query answered with the rig's latest status (JSON object).

The session opens only the endpoints the configuration names: by default it listens on
``tcp/127.0.0.1:7447`` (loopback only: Zenoh's own default would bind every interface),
connects nowhere, and neither multicast nor gossip scouting runs.

Who may command (``commands_require_auth``): Zenoh authenticates a transport by user/password
(``transport/auth/usrpwd``: once the rig has a dictionary, a peer without valid credentials
cannot open a transport at all) or by a client certificate (mutual TLS). Only Zenoh's router
knows which transport a query arrived on, so the rig asks Zenoh's access control to do the
check: with ``commands_require_auth`` the session's ACL hides the command queryable from, and
drops command queries of, every transport whose authenticated identity is not an operator's
(the username ``user``, or a certificate common name in ``command_cert_common_names``). What
reaches :class:`CommandServer` then came from an operator, which is what its handler's
``authenticated`` argument says. Queries whose key is not literal (wildcards) are refused by
the server itself, since an ACL rule only covers the keys it includes.

Zenoh calls back on its own threads; nothing here raises into those callbacks, and
:class:`RigClient` bridges into asyncio with ``loop.call_soon_threadsafe``. Sessions opened
here must be closed (a process with callback subscribers otherwise hangs at exit):
:class:`RigClient` is a context manager, and the rig's I/O process closes its session on exit.
"""

from __future__ import annotations

import asyncio
import contextlib
import heapq
import itertools
import json
import math
import re
import shutil
import struct
import tempfile
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import Future, InvalidStateError
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import msgspec

from drivers.errors import RigError
from rig import commands
from rig.commands import CommandReply, encode_reply
from rig.messages import FORMAT_VERSION

if TYPE_CHECKING:
    import zenoh

DEFAULT_PORT = 7447
DEFAULT_LISTEN = (f"tcp/127.0.0.1:{DEFAULT_PORT}",)
REPLY_TIMEOUT_S = 1.0
"""How long the rig's bus side waits for the control loop to answer a command."""
UNTHROTTLED_TOPICS = frozenset({"events", "calibration"})
"""Topics published at full rate whatever ``telemetry_rate_hz`` says (rare and important)."""
T_NS = struct.Struct("<q")
"""The attachment of every telemetry sample: its log time in ns, little-endian int64."""

_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_LOCATOR = re.compile(r"^(?P<proto>[a-z-]+)/(?P<addr>[^?#\s]+)(?P<meta>\?[^#\s]*)?(?P<conf>#\S*)?$")
_HOSTPORT = re.compile(
    r"^(?P<host>\[[0-9A-Fa-f:.]+(?:%[\w.-]+)?\]|[A-Za-z0-9](?:[A-Za-z0-9.-]*[A-Za-z0-9])?)"
    r":(?P<port>\d{1,5})$"
)
_CHUNK = re.compile(r"^[A-Za-z0-9_-]+$")
_CMD_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_OPERATOR_ACL_KEY = "rig/*/cmd/**"


class BusError(RigError):
    """The bus could not be opened, or a peer could not be reached."""

    hint = "check [bus] in rig.toml (endpoints, TLS files, credentials); see docs/bus.md"


# --- configuration ----------------------------------------------------------------------------


def _split_locator(endpoint: str) -> tuple[str, str, int | None]:
    """(protocol, host, port) of a Zenoh locator; ValueError saying what is wrong."""
    m = _LOCATOR.match(endpoint)
    if m is None:
        raise ValueError(f"{endpoint!r} is not a Zenoh locator like 'tcp/127.0.0.1:7447'")
    proto, addr = m["proto"], m["addr"]
    if proto == "unixsock-stream":
        return proto, addr, None
    if proto not in _IP_PROTOCOLS:
        valid = ", ".join((*_IP_PROTOCOLS, "unixsock-stream"))
        raise ValueError(f"{endpoint!r}: unknown protocol {proto!r}; valid: {valid}")
    hp = _HOSTPORT.match(addr)
    if hp is None:
        raise ValueError(f"{endpoint!r}: the address must be HOST:PORT (IPv6 in brackets)")
    port = int(hp["port"])
    if port > 65535:
        raise ValueError(f"{endpoint!r}: port {port} is out of range 0..65535")
    host = hp["host"]
    if re.fullmatch(r"[\d.]+", host):
        octets = host.split(".")
        if len(octets) != 4 or any(int(o) > 255 for o in octets if o):
            raise ValueError(f"{endpoint!r}: {host!r} is not an IPv4 address")
    return proto, host, port


def is_loopback(endpoint: str) -> bool:
    """Whether a locator names this machine's loopback interface only."""
    proto, host, _ = _split_locator(endpoint)
    if proto == "unixsock-stream":
        return True
    return host == "localhost" or host.startswith("127.") or host in ("[::1]",)


@dataclass(frozen=True, slots=True)
class BusConfig:
    """The ``[bus]`` section: how the rig (and :class:`RigClient`) joins the Zenoh network."""

    enabled: bool = field(
        default=True, metadata={"unit": "", "doc": "publish telemetry and serve commands"}
    )
    mode: str = field(
        default="peer",
        metadata={
            "unit": "",
            "doc": "peer: listen and accept dashboards; client: connect to a Zenoh router",
            "choices": ("peer", "client"),
        },
    )
    listen: tuple[str, ...] = field(
        default=DEFAULT_LISTEN,
        metadata={
            "unit": "",
            "doc": "locators to listen on (peer mode); loopback unless you name an interface",
        },
    )
    connect: tuple[str, ...] = field(
        default=(),
        metadata={
            "unit": "",
            "doc": "locators to connect to (a router, other peers; RigClient: the rig)",
        },
    )
    multicast_scouting: bool = field(
        default=False,
        metadata={
            "unit": "",
            "doc": "discover peers by UDP multicast and gossip (off: only listed endpoints)",
        },
    )
    telemetry_rate_hz: float = field(
        default=50.0,
        metadata={
            "unit": "Hz",
            "doc": "per-topic cap of what is published (0: every sample); the log keeps all",
            "ge": 0.0,
            "le": 10000.0,
        },
    )
    tls_root_ca: str = field(
        default="",
        metadata={"unit": "", "doc": "PEM CA that signs the peers' certificates ('' = off)"},
    )
    tls_cert: str = field(
        default="",
        metadata={"unit": "", "doc": "PEM certificate of this node for tls/ endpoints"},
    )
    tls_key: str = field(default="", metadata={"unit": "", "doc": "PEM private key of tls_cert"})
    tls_mutual: bool = field(
        default=False,
        metadata={"unit": "", "doc": "mutual TLS: both ends present and verify certificates"},
    )
    user: str = field(
        default="",
        metadata={"unit": "", "doc": "Zenoh user name ('' = no user/password authentication)"},
    )
    password: str = field(
        default="",
        repr=False,
        metadata={"unit": "", "doc": "password of user; prefer password_file"},
    )
    password_file: str = field(
        default="",
        metadata={"unit": "", "doc": "file whose first line is the password of user"},
    )
    users_file: str = field(
        default="",
        metadata={
            "unit": "",
            "doc": "rig: further accepted accounts, 'name:password' lines (viewers, not operators)",
        },
    )
    commands_require_auth: bool = field(
        default=False,
        metadata={
            "unit": "",
            "doc": "accept commands only from operators: peers authenticated as user, or by a "
            "certificate named in command_cert_common_names",
        },
    )
    command_cert_common_names: tuple[str, ...] = field(
        default=(),
        metadata={"unit": "", "doc": "client-certificate common names allowed to command (mTLS)"},
    )
    command_rate_limit_hz: float = field(
        default=20.0,
        metadata={
            "unit": "Hz",
            "doc": "commands accepted per second (bursts: one second's worth); estop is exempt",
            "gt": 0.0,
            "le": 1000.0,
        },
    )

    def __post_init__(self) -> None:
        for name in ("listen", "connect"):
            for i, ep in enumerate(getattr(self, name)):
                try:
                    _split_locator(ep)
                except ValueError as err:
                    raise ValueError(f"{name}[{i}]: {err}") from None
        if self.mode == "client":
            if self.listen not in ((), DEFAULT_LISTEN):
                raise ValueError("listen: a client does not listen; leave it out in client mode")
            if not self.connect:
                raise ValueError("connect: client mode needs the router's endpoint")
            if self.commands_require_auth:
                raise ValueError(
                    "commands_require_auth: in client mode every query arrives through the "
                    "router, whose peers the rig cannot tell apart; use peer mode (or the "
                    "router's own access control)"
                )
        elif self.enabled and not self.listen and not self.connect:
            raise ValueError(
                "listen: give an endpoint to listen on (or connect), or enabled = false"
            )
        for name in ("tls_root_ca", "tls_cert", "tls_key", "password_file", "users_file"):
            path = getattr(self, name)
            if path and not _is_file(path):
                raise ValueError(f"{name}: no such file {path!r}")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ValueError("tls_key: give tls_cert and tls_key together")
        uses_tls = any(_split_locator(ep)[0] in ("tls", "quic") for ep in self.listen)
        if uses_tls and self.mode == "peer" and not self.tls_cert:
            raise ValueError("tls_cert: a tls/ or quic/ listen endpoint needs tls_cert and tls_key")
        if self.tls_mutual and not (self.tls_root_ca and self.tls_cert):
            raise ValueError("tls_mutual: needs tls_root_ca, tls_cert and tls_key")
        if self.command_cert_common_names and not self.tls_mutual:
            raise ValueError("command_cert_common_names: needs tls_mutual = true")
        if any(not cn.strip() for cn in self.command_cert_common_names):
            raise ValueError("command_cert_common_names: names must not be empty")
        if self.user:
            if any(c in self.user for c in ":\n\r\t ") or not self.user.isprintable():
                raise ValueError(f"user: no ':', spaces or control characters, got {self.user!r}")
            if bool(self.password) == bool(self.password_file):
                raise ValueError("password_file: give exactly one of password and password_file")
        elif self.password or self.password_file:
            raise ValueError("user: a password needs a user")
        if "\n" in self.password or "\r" in self.password:
            raise ValueError("password: must be one line")
        if self.commands_require_auth and not (self.user or self.command_cert_common_names):
            raise ValueError(
                "commands_require_auth: no peer could ever command; set user and password "
                "(the operator account) or tls_mutual with command_cert_common_names"
            )

    def resolved_password(self) -> str:
        """The password, from ``password`` or the first line of ``password_file``."""
        if self.password_file:
            text = Path(self.password_file).expanduser().read_text(encoding="utf-8")
            return text.splitlines()[0] if text else ""
        return self.password

    def redacted(self) -> BusConfig:
        """A copy without the password, for logs and ``rig config show``."""
        return replace(self, password="***" if self.password else "")


def _is_file(path: str) -> bool:
    try:
        return Path(path).expanduser().is_file()
    except RuntimeError:  # "~name/..." of an unknown user: no home directory to expand
        return False


def zenoh_config(
    cfg: BusConfig,
    *,
    role: Literal["rig", "client"] = "rig",
    dictionary_file: str | Path | None = None,
    connect: Iterable[str] | None = None,
) -> zenoh.Config:
    """The Zenoh configuration of the rig (``role="rig"``) or of a :class:`RigClient`.

    Endpoints are always written out (also as empty lists), so that Zenoh's own defaults, which
    listen on every interface, never apply. With user/password, the rig must accept the
    credentials from a dictionary file: :func:`open_session` writes one and removes it once
    the session is open; pass ``dictionary_file`` only when you open the session yourself.
    """
    import zenoh

    scouting = cfg.multicast_scouting
    doc: dict[str, Any] = {
        "scouting": {"multicast": {"enabled": scouting}, "gossip": {"enabled": scouting}},
        "adminspace": {"enabled": False},
        "transport": {"link": {}, "auth": {}},
    }
    if role == "rig":
        doc["mode"] = cfg.mode
        doc["listen"] = {"endpoints": list(cfg.listen) if cfg.mode == "peer" else []}
        doc["connect"] = {"endpoints": list(cfg.connect)}
    else:
        doc["mode"] = "client"
        doc["listen"] = {"endpoints": []}
        doc["connect"] = {
            "endpoints": list(connect) if connect is not None else client_endpoints(cfg)
        }
    tls: dict[str, Any] = {}
    if cfg.tls_root_ca:
        tls["root_ca_certificate"] = str(Path(cfg.tls_root_ca).expanduser())
    if cfg.tls_cert:
        cert, key = str(Path(cfg.tls_cert).expanduser()), str(Path(cfg.tls_key).expanduser())
        if role == "rig":
            tls["listen_certificate"], tls["listen_private_key"] = cert, key
        if role == "client" or cfg.tls_mutual:
            tls["connect_certificate"], tls["connect_private_key"] = cert, key
    if cfg.tls_mutual:
        tls["enable_mtls"] = True
    if tls:
        doc["transport"]["link"]["tls"] = tls
    usrpwd: dict[str, Any] = {}
    if cfg.user:
        usrpwd["user"], usrpwd["password"] = cfg.user, cfg.resolved_password()
    if role == "rig" and (cfg.user or cfg.users_file):
        if dictionary_file is None:
            raise BusError(
                "bus: the rig's user/password dictionary is missing",
                hint="open the session with rig.bus.open_session(cfg)",
            )
        usrpwd["dictionary_file"] = str(dictionary_file)
    if usrpwd:
        doc["transport"]["auth"]["usrpwd"] = usrpwd
    if role == "rig" and cfg.commands_require_auth:
        doc["access_control"] = operator_acl(cfg)
    try:
        return zenoh.Config.from_json5(json.dumps(doc))
    except zenoh.ZError as err:
        raise BusError(f"bus: Zenoh rejected the configuration: {err}") from err


def operator_acl(cfg: BusConfig) -> dict[str, Any]:
    """The access-control section that admits command queries from operators only.

    Every transport matches the subject ``flowrig-anyone``, whose rule denies queries on, and
    hides queryables of, ``rig/*/cmd/**``; transports authenticated as ``user`` or by a listed
    certificate common name also match an operator subject, whose rule allows both. Zenoh lets
    a message through when any matching subject allows it.
    """
    messages = ["query", "declare_queryable"]
    flows = ["ingress", "egress"]
    subjects: list[dict[str, Any]] = [{"id": "flowrig-anyone"}]
    operators: list[str] = []
    if cfg.user:
        subjects.append({"id": "flowrig-operator-user", "usernames": [cfg.user]})
        operators.append("flowrig-operator-user")
    if cfg.command_cert_common_names:
        subjects.append(
            {
                "id": "flowrig-operator-cert",
                "cert_common_names": list(cfg.command_cert_common_names),
            }
        )
        operators.append("flowrig-operator-cert")
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {
                "id": "flowrig-commands-denied",
                "permission": "deny",
                "flows": flows,
                "messages": messages,
                "key_exprs": [_OPERATOR_ACL_KEY],
            },
            {
                "id": "flowrig-commands-allowed",
                "permission": "allow",
                "flows": flows,
                "messages": messages,
                "key_exprs": [_OPERATOR_ACL_KEY],
            },
        ],
        "subjects": subjects,
        "policies": [
            {
                "id": "flowrig-anyone",
                "rules": ["flowrig-commands-denied"],
                "subjects": ["flowrig-anyone"],
            },
            {
                "id": "flowrig-operators",
                "rules": ["flowrig-commands-allowed"],
                "subjects": operators,
            },
        ],
    }


def client_endpoints(cfg: BusConfig) -> list[str]:
    """Where a :class:`RigClient` connects: ``connect``, else the rig's own listen endpoints.

    A wildcard listen address (``0.0.0.0``, ``[::]``) is reached on loopback; port 0 cannot be
    guessed.
    """
    if cfg.connect:
        return list(cfg.connect)
    out = []
    for ep in cfg.listen:
        proto, host, port = _split_locator(ep)
        if proto == "unixsock-stream":
            out.append(f"{proto}/{host}")
            continue
        if not port:
            continue
        host = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]"}.get(host, host)
        out.append(f"{proto}/{host}:{port}")
    if not out:
        raise BusError(
            "bus.connect: no endpoint to reach the rig (its listen port is 0)",
            hint='set bus.connect = ["tcp/HOST:PORT"]',
        )
    return out


def _dictionary(cfg: BusConfig) -> str:
    lines = []
    if cfg.users_file:
        for raw in Path(cfg.users_file).expanduser().read_text(encoding="utf-8").splitlines():
            line = raw.strip()
            if line and not line.startswith("#"):
                if ":" not in line:
                    raise BusError(f"bus.users_file: {raw!r} is not a 'name:password' line")
                lines.append(line)
    if cfg.user:
        lines.append(f"{cfg.user}:{cfg.resolved_password()}")
    return "\n".join(lines) + "\n"


def open_session(
    cfg: BusConfig,
    *,
    role: Literal["rig", "client"] = "rig",
    connect: Iterable[str] | None = None,
) -> zenoh.Session:
    """Open a Zenoh session from ``cfg``; the caller closes it. Raises :class:`BusError`."""
    import zenoh

    tmp: str | None = None
    try:
        dictionary: Path | None = None
        if role == "rig" and (cfg.user or cfg.users_file):
            tmp = tempfile.mkdtemp(prefix="flowrig-bus-")  # mode 0700
            dictionary = Path(tmp) / "users"
            dictionary.touch(mode=0o600)
            dictionary.write_text(_dictionary(cfg), encoding="utf-8")
        zcfg = zenoh_config(cfg, role=role, dictionary_file=dictionary, connect=connect)
        try:
            return zenoh.open(zcfg)
        except zenoh.ZError as err:
            where = ", ".join(cfg.listen) if role == "rig" and cfg.mode == "peer" else ""
            target = ", ".join(connect) if connect is not None else ""
            if role == "client" and not target:
                target = ", ".join(client_endpoints(cfg))
            detail = f"listen {where}" if where else f"connect {target}"
            raise BusError(f"bus: could not open the Zenoh session ({detail}): {err}") from err
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)  # Zenoh read it when the session opened


# --- telemetry --------------------------------------------------------------------------------


def _check_chunk(what: str, value: str) -> str:
    if not _CHUNK.match(value):
        raise ValueError(f"{what}: must be letters, digits, '-' or '_', got {value!r}")
    return value


class TelemetryPublisher:
    """Publish telemetry on ``rig/<rig_id>/<topic>``, each topic capped at ``rate_hz``.

    The cap is decided on the samples' own times ``t_ns``, not the wall clock, so the same
    input publishes the same samples: a topic (per ``instance``, e.g. probe or ESC index)
    passes a sample when ``t_ns`` reaches its next slot and then advances the slot by one
    period, re-aligning after a gap or a jump back in time. ``rate_hz = 0`` publishes all;
    :data:`UNTHROTTLED_TOPICS` always go out. Publishers drop under congestion, so a slow
    subscriber never holds up the caller. Not thread-safe: call from one thread.
    """

    def __init__(
        self,
        session: zenoh.Session,
        rig_id: str,
        rate_hz: float,
        *,
        unthrottled: frozenset[str] = UNTHROTTLED_TOPICS,
    ) -> None:
        if not (rate_hz >= 0.0 and math.isfinite(rate_hz)):
            raise ValueError(f"rate_hz: must be >= 0, got {rate_hz}")
        self._session = session
        self._prefix = f"rig/{_check_chunk('rig_id', rig_id)}/"
        self._period_ns = round(1e9 / rate_hz) if rate_hz > 0 else 0
        self._unthrottled = unthrottled
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._next_ns: dict[tuple[str, int | str | None], int] = {}
        self.published = 0
        self.decimated = 0

    def due(self, topic: str, t_ns: int, instance: int | str | None = None) -> bool:
        """Whether a sample of ``topic`` at ``t_ns`` goes out (and, if so, take its slot)."""
        period = self._period_ns
        if not period or topic in self._unthrottled:
            return True
        key = (topic, instance)
        nxt = self._next_ns.get(key)
        if nxt is not None and nxt - period <= t_ns < nxt:
            return False
        if nxt is None or t_ns >= nxt + period or t_ns < nxt - period:
            self._next_ns[key] = t_ns + period  # first sample, a gap, or time went back
        else:
            self._next_ns[key] = nxt + period
        return True

    def publish(
        self, topic: str, payload: bytes, t_ns: int, *, instance: int | str | None = None
    ) -> bool:
        """Publish one JSON payload unless the topic's cap drops it; True if it went out."""
        if not self.due(topic, t_ns, instance):
            self.decimated += 1
            return False
        self.put(topic, payload, t_ns)
        return True

    def put(self, topic: str, payload: bytes, t_ns: int) -> None:
        """Publish without the rate cap (the caller has asked :meth:`due`)."""
        pub = self._publishers.get(topic)
        if pub is None:
            pub = self._declare(topic)
        pub.put(payload, attachment=T_NS.pack(t_ns))
        self.published += 1

    def _declare(self, topic: str) -> zenoh.Publisher:
        import zenoh

        key = self._prefix + _check_chunk("topic", topic)
        pub = self._session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        self._publishers[topic] = pub
        return pub

    def close(self) -> None:
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()


# --- commands ---------------------------------------------------------------------------------

CommandHandler = Callable[[str, bytes, bool], bytes | Future[bytes]]
"""``handler(name, payload, authenticated)`` -> encoded :class:`CommandReply`, or a Future of it."""


def reject(name: str, reason: str, mode: str = "") -> bytes:
    """An encoded refusal."""
    return encode_reply(CommandReply(name, False, reason, mode))


class _TokenBucket:
    """``rate`` tokens a second, holding at most one second's worth (at least one)."""

    def __init__(self, rate_hz: float, clock: Callable[[], float]) -> None:
        self.rate = rate_hz
        self.capacity = max(1.0, rate_hz)
        self._tokens = self.capacity
        self._clock = clock
        self._t = clock()
        self._lock = threading.Lock()

    def take(self) -> bool:
        with self._lock:
            now = self._clock()
            self._tokens = min(self.capacity, self._tokens + (now - self._t) * self.rate)
            self._t = now
            if self._tokens >= 1.0:
                self._tokens -= 1.0
                return True
            return False


class CommandServer:
    """Serve ``rig/<rig_id>/cmd/<name>`` and ``rig/<rig_id>/status`` on a session.

    ``handler(name, payload, authenticated)`` returns the encoded :class:`CommandReply`; it
    runs on a Zenoh thread, so it must be quick, or return a ``concurrent.futures.Future``
    that someone completes later: the reply goes out then, or "rig did not answer" after
    ``reply_timeout_s``. ``status()`` returns the dict to serve (or None before there is one);
    the server adds ``rig_id``, ``format_version``, ``commands_require_auth`` and
    ``command_rate_limit_hz``.

    Before the handler sees a query, the server refuses (with a reason, never an exception
    into Zenoh) keys that are not literal, payloads over ``max_payload_bytes`` or that are
    not a JSON object, commands beyond the rate limit (except ``estop``) and more than
    ``max_in_flight`` unanswered commands. ``require_auth`` must be the
    ``commands_require_auth`` of the session's :class:`BusConfig`: the session's ACL then
    admits operators only, and the handler is told ``authenticated=True``; otherwise the
    peer is not identified and it is told False.
    """

    def __init__(
        self,
        session: zenoh.Session,
        rig_id: str,
        handler: CommandHandler,
        status: Callable[[], Mapping[str, Any] | None],
        *,
        require_auth: bool = False,
        rate_limit_hz: float = 20.0,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
        max_payload_bytes: int = commands.MAX_PAYLOAD_BYTES,
        max_in_flight: int = 64,
        clock: Callable[[], float] = time.monotonic,
        on_refused: Callable[[str, str], None] | None = None,
    ) -> None:
        self.rig_id = _check_chunk("rig_id", rig_id)
        self.on_refused = on_refused
        """``on_refused(name, reason)`` for each command the server refuses itself (the
        handler never saw it), e.g. to log it; called on a Zenoh thread, must not block."""
        self._prefix = f"rig/{rig_id}/cmd/"
        self._handler = handler
        self._status = status
        self.require_auth = require_auth
        self.rate_limit_hz = rate_limit_hz
        self.reply_timeout_s = reply_timeout_s
        self.max_payload_bytes = max_payload_bytes
        self.max_in_flight = max_in_flight
        self._bucket = _TokenBucket(rate_limit_hz, clock)
        self._lock = threading.Condition()
        self._deadlines: list[tuple[float, int, Future[bytes], str]] = []
        self._tie = itertools.count()
        self._in_flight = 0
        self._closed = False
        self._reaper: threading.Thread | None = None
        self.counts = {"accepted": 0, "rejected": 0, "timed_out": 0, "errors": 0}
        self._queryables = [
            session.declare_queryable(f"rig/{rig_id}/cmd/*", self._on_command),
            session.declare_queryable(f"rig/{rig_id}/status", self._on_status),
        ]

    # Zenoh threads call these two; they must not raise.
    def _on_command(self, query: zenoh.Query) -> None:
        try:
            self._command(query)
        except Exception as err:  # a bug here must not kill Zenoh's thread
            self.counts["errors"] += 1
            with contextlib.suppress(Exception):
                self._reply(query, str(query.key_expr), reject("?", f"internal error: {err}"))

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            body: dict[str, Any] = dict(self._status() or {})
            body.update(
                rig_id=self.rig_id,
                format_version=FORMAT_VERSION,
                commands_require_auth=self.require_auth,
                command_rate_limit_hz=self.rate_limit_hz,
            )
            self._send(query, f"rig/{self.rig_id}/status", msgspec.json.encode(body))
        except Exception:
            self.counts["errors"] += 1
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def _command(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        name = key[len(self._prefix) :] if key.startswith(self._prefix) else ""
        if not _CMD_NAME.match(name):
            # A wildcard query (rig/**, rig/*/cmd/arm) slips past ACL rules, which only cover
            # the keys they include: commands need their literal key.
            self._refuse(
                query,
                self._prefix + "_",
                name or "?",
                f"give the command's literal key {self._prefix}<name>, got {key!r}",
            )
            return
        z = query.payload
        payload = z.to_bytes() if z is not None else b""
        if len(payload) > self.max_payload_bytes:
            self._refuse(
                query,
                key,
                name,
                f"{name}: payload of {len(payload)} bytes exceeds {self.max_payload_bytes}",
            )
            return
        if payload.strip():
            try:
                obj = msgspec.json.decode(payload)
            except msgspec.DecodeError as err:
                self._refuse(query, key, name, f"{name}: payload is not valid JSON ({err})")
                return
            if not isinstance(obj, dict):
                self._refuse(query, key, name, f"{name}: payload must be a JSON object")
                return
        if name != "estop" and not self._bucket.take():
            self._refuse(
                query,
                key,
                name,
                f"rate limit: at most {self.rate_limit_hz:g} commands per second "
                "(estop is never limited)",
            )
            return
        with self._lock:
            if self._in_flight >= self.max_in_flight:
                busy = True
            else:
                busy = False
                self._in_flight += 1
        if busy:
            self._refuse(query, key, name, "rig busy: too many unanswered commands")
            return
        try:
            result = self._handler(name, payload, self.require_auth)
        except Exception as err:
            self._done()
            self.counts["errors"] += 1
            self._reply(query, key, reject(name, f"internal error while handling {name}: {err}"))
            return
        if isinstance(result, Future):
            self._defer(query, key, name, result)
        else:
            self._done()
            self._reply(query, key, result)

    def _refuse(self, query: zenoh.Query, key: str, name: str, reason: str) -> None:
        if self.on_refused is not None:
            try:
                self.on_refused(name, reason)
            except Exception:  # never into Zenoh's thread
                self.counts["errors"] += 1
        self._reply(query, key, reject(name, reason))

    def _defer(self, query: zenoh.Query, key: str, name: str, fut: Future[bytes]) -> None:
        deadline = time.monotonic() + self.reply_timeout_s
        with self._lock:
            heapq.heappush(self._deadlines, (deadline, next(self._tie), fut, name))
            if self._reaper is None:
                self._reaper = threading.Thread(
                    target=self._reap, name="flowrig-cmd-timeouts", daemon=True
                )
                self._reaper.start()
            self._lock.notify()

        def finish(f: Future[bytes]) -> None:
            self._done()
            try:
                data = f.result()
            except Exception as err:
                data = reject(name, f"internal error while handling {name}: {err}")
            self._reply(query, key, data)

        fut.add_done_callback(finish)

    def _done(self) -> None:
        with self._lock:
            self._in_flight -= 1

    def _reap(self) -> None:
        """Answer "rig did not answer" for deferred commands past their deadline."""
        with self._lock:
            while not self._closed:
                if not self._deadlines:
                    self._lock.wait()
                    continue
                deadline, _, fut, name = self._deadlines[0]
                wait = deadline - time.monotonic()
                if wait > 0 and not fut.done():
                    self._lock.wait(wait)
                    continue
                heapq.heappop(self._deadlines)
                if not fut.done():
                    self.counts["timed_out"] += 1
                    reason = (
                        f"rig did not answer within {self.reply_timeout_s:g} s "
                        "(the control loop is stalled or stopping)"
                    )
                    self._lock.release()
                    try:
                        _settle(fut, reject(name, reason))
                    finally:
                        self._lock.acquire()

    def _reply(self, query: zenoh.Query, key: str, data: bytes) -> None:
        try:
            try:
                accepted = msgspec.json.decode(data, type=CommandReply).accepted
            except msgspec.MsgspecError:
                accepted = False
            self.counts["accepted" if accepted else "rejected"] += 1
            self._send(query, key, data)
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    @staticmethod
    def _send(query: zenoh.Query, key: str, data: bytes) -> None:
        import zenoh

        with contextlib.suppress(zenoh.ZError):  # e.g. the querier has gone or used a glob
            query.reply(key, data, encoding=zenoh.Encoding.APPLICATION_JSON)

    def close(self) -> None:
        """Stop serving; unanswered commands are told the rig is shutting down."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            pending = [(fut, name) for _, _, fut, name in self._deadlines]
            self._deadlines.clear()
            self._lock.notify_all()
        for q in self._queryables:
            with contextlib.suppress(Exception):
                q.undeclare()
        for fut, name in pending:
            _settle(fut, reject(name, "rig is shutting down"))
        if self._reaper is not None:
            self._reaper.join(2.0)


def _settle(fut: Future[bytes], data: bytes) -> None:
    with contextlib.suppress(InvalidStateError):
        fut.set_result(data)


# --- clients ----------------------------------------------------------------------------------


class Subscription:
    """Live subscriptions of a :class:`RigClient`; ``close()`` undeclares them."""

    def __init__(self, subscribers: list[Any]) -> None:
        self._subscribers = subscribers
        self.received = 0
        self.dropped = 0
        """Samples not delivered: undecodable, the callback raised, or the queue was full."""

    def close(self) -> None:
        for s in self._subscribers:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subscribers.clear()


def _offer(
    queue: asyncio.Queue[tuple[str, dict[str, Any]]],
    item: tuple[str, dict[str, Any]],
    sub: Subscription,
) -> None:
    """Put on a bounded queue, dropping the oldest item when it is full (dashboards want now)."""
    if queue.full():
        with contextlib.suppress(asyncio.QueueEmpty):
            queue.get_nowait()
            sub.dropped += 1
    queue.put_nowait(item)


def _close_quietly(session: zenoh.Session) -> None:
    with contextlib.suppress(Exception):
        session.close()


class RigClient:
    """A dashboard's or script's view of one rig; use as a context manager.

    The session is a Zenoh client of the endpoints in ``bus_cfg.connect`` (or, if empty, the
    rig's own listen endpoints, for a client on the rig's machine), presenting the TLS
    certificate and user/password of ``bus_cfg``. It never listens.
    """

    def __init__(
        self, bus_cfg: BusConfig, rig_id: str, *, connect: Iterable[str] | None = None
    ) -> None:
        self.rig_id = _check_chunk("rig_id", rig_id)
        self.bus_cfg = bus_cfg
        session = open_session(bus_cfg, role="client", connect=connect)
        self._session: zenoh.Session | None = session
        self._subscriptions: list[Subscription] = []
        # Closed at interpreter exit at the latest: Zenoh runs callbacks on (non-daemon) Python
        # threads that end only with the session, and the interpreter waits for them before
        # atexit handlers run; threading's own exit hook runs before that wait.
        self._finalizer = weakref.finalize(self, _close_quietly, session)
        register = getattr(threading, "_register_atexit", None)
        if register is not None:
            with contextlib.suppress(RuntimeError):  # the interpreter is already shutting down
                register(self._finalizer)

    def __enter__(self) -> RigClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise BusError("the RigClient is closed")
        return self._session

    def close(self) -> None:
        """Undeclare every subscription and close the session; safe twice."""
        self._session = None
        for sub in self._subscriptions:
            sub.close()
        self._subscriptions.clear()
        self._finalizer()

    def _keys(self, topics: Iterable[str] | str) -> list[str]:
        names = [topics] if isinstance(topics, str) else list(topics)
        return [
            f"rig/{self.rig_id}/*" if t == "*" else f"rig/{self.rig_id}/{_check_chunk('topic', t)}"
            for t in names
        ]

    def subscribe(
        self, topics: Iterable[str] | str, callback: Callable[[str, dict[str, Any]], None]
    ) -> Subscription:
        """Call ``callback(topic, message_dict)`` for every sample; ``"*"`` is every topic.

        The callback runs on a Zenoh thread; an exception in it is counted, not raised.
        """
        sub = Subscription([])
        skip = len(f"rig/{self.rig_id}/")

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                data = json.loads(sample.payload.to_bytes())
                callback(str(sample.key_expr)[skip:], data)
                sub.received += 1
            except Exception:
                sub.dropped += 1

        session = self.session
        for key in self._keys(topics):
            sub._subscribers.append(session.declare_subscriber(key, on_sample))
        self._subscriptions.append(sub)
        return sub

    def subscribe_asyncio(
        self,
        topics: Iterable[str] | str,
        loop: asyncio.AbstractEventLoop,
        maxsize: int = 1000,
    ) -> asyncio.Queue[tuple[str, dict[str, Any]]]:
        """An asyncio queue of ``(topic, message_dict)``, fed from Zenoh's threads.

        When the queue is full the oldest item makes room (counted in the subscription's
        ``dropped``). Create it from code running in ``loop``.
        """
        queue: asyncio.Queue[tuple[str, dict[str, Any]]] = asyncio.Queue(maxsize=maxsize)
        holder: list[Subscription] = []

        def forward(topic: str, data: dict[str, Any]) -> None:
            with contextlib.suppress(RuntimeError):  # the loop is closed
                loop.call_soon_threadsafe(_offer, queue, (topic, data), holder[0])

        holder.append(self.subscribe(topics, forward))
        return queue

    def status(self, timeout_s: float = 1.0) -> dict[str, Any] | None:
        """The rig's status, or None when it does not answer within ``timeout_s``."""
        for reply in self.session.get(f"rig/{self.rig_id}/status", timeout=timeout_s):
            sample = reply.ok
            if sample is None:
                continue
            try:
                data = json.loads(sample.payload.to_bytes())
            except ValueError:
                continue
            if isinstance(data, dict):
                return data
        return None

    def command(
        self, name: str, payload: Mapping[str, Any] | None = None, timeout_s: float = 2.0
    ) -> CommandReply:
        """Send one command and wait for its reply; a refusal is a reply, never an exception."""
        import zenoh

        if not _CMD_NAME.match(name):
            return CommandReply(name, False, f"not a command name: {name!r}")
        try:
            data = json.dumps(dict(payload or {}), allow_nan=False).encode()
        except (TypeError, ValueError) as err:
            return CommandReply(name, False, f"{name}: payload is not JSON-serialisable ({err})")
        key = f"rig/{self.rig_id}/cmd/{name}"
        started = time.monotonic()
        for reply in self.session.get(
            key, payload=data, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=timeout_s
        ):
            sample = reply.ok
            if sample is None:
                failure = reply.err
                text = failure.payload.to_string() if failure is not None else "error reply"
                return CommandReply(name, False, f"rig answered with an error: {text}")
            try:
                result: CommandReply = msgspec.json.decode(
                    sample.payload.to_bytes(), type=CommandReply
                )
            except msgspec.MsgspecError as err:
                return CommandReply(name, False, f"malformed reply from the rig: {err}")
            return result
        return CommandReply(name, False, self._why_unanswered(timeout_s, started))

    def _why_unanswered(self, timeout_s: float, started: float) -> str:
        where = f"rig/{self.rig_id}"
        status = self.status(timeout_s=min(0.5, timeout_s))
        if status is None:
            return (
                f"no reply from {where} within {timeout_s:g} s "
                "(is the rig running, and are bus.connect and the rig id right?)"
            )
        if status.get("commands_require_auth"):
            return (
                f"{where} accepts commands only from operators (bus.commands_require_auth) "
                "and did not admit this session: connect with the operator's user/password "
                "or a client certificate it lists (docs/bus.md)"
            )
        waited = time.monotonic() - started
        return f"{where} answered its status but not the command (waited {waited:.1f} s)"

    async def acommand(
        self, name: str, payload: Mapping[str, Any] | None = None, timeout_s: float = 2.0
    ) -> CommandReply:
        """:meth:`command` on a worker thread, for asyncio code."""
        return await asyncio.to_thread(self.command, name, payload, timeout_s)


__all__ = [
    "DEFAULT_LISTEN",
    "T_NS",
    "BusConfig",
    "BusError",
    "CommandServer",
    "RigClient",
    "Subscription",
    "TelemetryPublisher",
    "client_endpoints",
    "is_loopback",
    "open_session",
    "operator_acl",
    "reject",
    "zenoh_config",
]
