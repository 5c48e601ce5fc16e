"""Who may talk to the editor: Host and Origin checks, the launch token, the page's headers.

Any web page open in the user's browser can send requests to a server on loopback, and with DNS
rebinding (a name of the attacker's that resolves to 127.0.0.1) even read the answers. So:

- **Host** (every HTTP request and the websocket handshake) must name the bound address: for a
  loopback server ``127.0.0.1``, ``localhost`` or ``[::1]``; for a server bound to one address,
  that address (or name); for a wildcard bind (``0.0.0.0``, ``::``), an IP literal, this
  machine's name, or a name given in `allowed_hosts`. A rebinding page's Host is its own
  domain, so it is refused; the port must be the server's.
- **Origin**, when a browser sends one, must be the page's own: ``http://`` + the request's
  (allowed) Host. ``Origin: null`` (sandboxed frames, ``file://`` pages) and foreign origins
  are refused. Clients that are not browsers send no Origin; they still need the token.
- **Token**: a random per-launch secret in the page's URL (``/?token=...``) that the websocket
  must present (``/ws?token=...``), as Jupyter does, so nothing reaches the editor without the
  link the server printed. It is required always, whatever the host.
- **Headers**: the Content-Security-Policy is built from the bound address, never from the
  request; framing is refused (``frame-ancestors 'none'``), referrers are not sent (the URL
  holds the token).
"""

from __future__ import annotations

import hmac
import ipaddress
import re
import secrets
import socket
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlsplit

__all__ = ["AccessPolicy", "exposure_warning", "is_loopback", "is_wildcard", "new_token"]

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
_NAME = re.compile(r"^[a-z0-9]([a-z0-9.\-_]{0,252})$")
_IPV6 = re.compile(r"^[0-9a-f:.]{2,45}$")


def new_token() -> str:
    """A fresh launch token (32 bytes of randomness, URL-safe)."""
    return secrets.token_urlsafe(32)


def is_wildcard(host: str) -> bool:
    """Whether binding `host` listens on every interface (``""``, ``0.0.0.0``, ``::``)."""
    return host.strip("[]") in ("", "0.0.0.0", "::")


def is_loopback(host: str) -> bool:
    """Whether `host` (an address or ``localhost``) is reachable from this machine only."""
    h = host.strip("[]").lower()
    if h == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


def exposure_warning(host: str) -> str | None:
    """The warning to print before listening on `host`, or None for a loopback address."""
    if is_loopback(host):
        return None
    where = "every network interface" if is_wildcard(host) else f"{host!r}"
    return (
        f"WARNING: --host {host} listens on {where}: other machines that can reach this port can "
        "connect. Only someone with the printed link (it carries a secret token) can use the editor, "
        "but the traffic, the token included, is plain HTTP, readable on the network. Use the default "
        "--host 127.0.0.1 unless you mean to serve other machines."
    )


def _split_host(value: str) -> tuple[str, int | None] | None:
    """``name[:port]`` or ``[v6][:port]`` -> (lowercase name, port or None); None if malformed."""
    value = value.strip().lower()
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            return None
        name, rest = value[1:end], value[end + 1 :]
        if not _IPV6.match(name):
            return None
    else:
        name, sep, port = value.partition(":")
        rest = sep + port
        if not _NAME.match(name):
            return None
    if rest == "":
        return name.rstrip("."), None
    if rest.startswith(":") and rest[1:].isdigit() and len(rest) <= 6:
        return name.rstrip("."), int(rest[1:])
    return None


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _bracket(name: str) -> str:
    return f"[{name}]" if ":" in name else name


@dataclass
class AccessPolicy:
    """The editor's access rules for one bound address (see the module docstring).

    **Arguments:**

    - `host`: the address the server is bound to.
    - `port`: its port (once bound: port 0 is resolved by the server first).
    - `token`: the launch token the websocket must present.
    - `allowed_hosts`: more names the page may be served under (for a wildcard bind).
    """

    host: str
    port: int
    token: str
    allowed_hosts: tuple[str, ...] = ()
    _names: frozenset[str] = field(init=False, repr=False)

    def __post_init__(self):
        names = set(LOOPBACK_NAMES) | {h.strip("[]").lower().rstrip(".") for h in self.allowed_hosts}
        bound = self.host.strip("[]").lower()
        if is_wildcard(bound):
            for name in (socket.gethostname(), socket.getfqdn()):
                if name:
                    names.add(name.lower().rstrip("."))
        else:
            names.add(bound)
        self._names = frozenset(n for n in names if n)

    # ------------------------------------------------------------------ checks

    def host_allowed(self, value: str | None) -> bool:
        """Whether a Host header value names this server (its bound address and port)."""
        if not value:
            return False
        parsed = _split_host(value)
        if parsed is None:
            return False
        name, port = parsed
        if (port if port is not None else 80) != self.port:
            return False
        if name in self._names:
            return True
        return is_wildcard(self.host) and _is_ip(name)

    def origin_allowed(self, origin: str, host: str) -> bool:
        """Whether `origin` is the editor's own page, served under the (allowed) Host `host`."""
        try:
            u = urlsplit(origin)
        except ValueError:
            return False
        if u.scheme != "http" or u.path not in ("", "/") or u.query or u.fragment or u.username or u.password:
            return False
        a, b = _split_host(u.netloc), _split_host(host)
        if a is None or b is None:
            return False
        return (a[0], a[1] or 80) == (b[0], b[1] or 80)

    def token_valid(self, query: str) -> bool:
        """Whether the query string carries the launch token (compared in constant time)."""
        try:
            values = parse_qs(query, max_num_fields=8).get("token", [])
        except ValueError:  # more fields than any page sends
            return False
        return len(values) == 1 and hmac.compare_digest(values[0].encode(), self.token.encode())

    def refuse(self, headers, *, websocket: bool, query: str = "") -> tuple[int, str] | None:
        """(status, reason) to refuse a request with these headers, or None to serve it."""
        hosts = headers.get_all("Host")
        if len(hosts) != 1 or not self.host_allowed(hosts[0]):
            shown = hosts[0][:80] if hosts else "(none)"
            return 403, (
                f"refused: Host {shown!r} does not name this editor; open the address "
                f"that `jaxhand gui` printed (DNS rebinding protection)"
            )
        origins = headers.get_all("Origin")
        if len(origins) > 1 or (origins and not self.origin_allowed(origins[0], hosts[0])):
            shown = origins[0][:80] if origins else ""
            return 403, f"refused: Origin {shown!r} is not this editor's page (another web site cannot drive it)"
        if websocket and not self.token_valid(query):
            return 403, (
                "refused: missing or wrong token; open the link that `jaxhand gui` printed "
                "(it ends with ?token=...)"
            )
        return None

    # ------------------------------------------------------------------ headers

    def websocket_sources(self) -> list[str]:
        """The ``ws://`` sources of the page's ``connect-src``: the bound address and the
        loopback names (never a value taken from a request)."""
        return [f"ws://{_bracket(n)}:{self.port}" for n in sorted(self._names)]

    def content_security_policy(self) -> str:
        return (
            "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
            f"img-src 'self' data: blob:; connect-src 'self' {' '.join(self.websocket_sources())}; "
            "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
        )

    def page_headers(self) -> list[tuple[str, str]]:
        """Headers of every static file: CSP, no framing, no sniffing, no referrer, no caching."""
        return [
            ("Content-Security-Policy", self.content_security_policy()),
            ("X-Frame-Options", "DENY"),
            ("X-Content-Type-Options", "nosniff"),
            ("Referrer-Policy", "no-referrer"),
            ("Cache-Control", "no-store"),
        ]

    # ------------------------------------------------------------------ addresses

    @property
    def local_host(self) -> str:
        """The address to print and to open on this machine (loopback for a wildcard bind)."""
        return "127.0.0.1" if is_wildcard(self.host) else _bracket(self.host.strip("[]"))

    @property
    def origin(self) -> str:
        return f"http://{self.local_host}:{self.port}"
