"""Who may bind a server where, and who may command it: the operator panel and the remote
policy server follow one rule.

Loopback (127.0.0.0/8, ::1, ``localhost``) is the default and needs no token. Any other
address exposes the server to the network, so it requires a token: on the panel every
client may watch and only a client that entered the token may control; the policy server
refuses a client without it. ``require_token=True`` forces the same check on a loopback bind
(the path tests use: a sandbox cannot bind outside).
"""

from __future__ import annotations

import hmac
import ipaddress


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an IP address or ``localhost``) only listens on this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name other than localhost may resolve anywhere
        return False


def require_token_for(host: str, token: str | None, require_token: bool | None = None, *,
                      what: str = "panel", flag: str = "--panel-token", noun: str = "an operator token") -> bool:
    """Whether commands need the token on this bind; ``ValueError`` when a bind that needs
    one has none. ``require_token`` None: needed exactly when the bind is not loopback.
    ``what``, ``flag`` and ``noun`` name the server, its token option and the token in the message."""
    needed = (not is_loopback(host)) if require_token is None else bool(require_token)
    if not is_loopback(host) and not needed:
        raise ValueError(f"{what} host {host!r}: a non-loopback bind always requires {noun}")
    if needed and not token:
        raise ValueError(f"{what} host {host!r}: binding a non-loopback address (or require_token) needs "
                         f"{noun} ({flag} TOKEN, at least 8 characters)")
    if token is not None and len(token) < 8:
        raise ValueError(f"{what} token: expected at least 8 characters")
    return needed


def token_matches(given: str | None, token: str | None) -> bool:
    """Constant-time comparison; no token configured matches nothing."""
    if not token or not given:
        return False
    return hmac.compare_digest(given.encode(), token.encode())
