"""Who may write: the control plane's write token (the first line of control.token_file, else the
MMBEV_CONTROL_TOKEN secret, else none: read-only) and the checks of a write (a bearer token, RFC 6750; If-Match,
RFC 9110)."""
from __future__ import annotations

import hashlib
import hmac
import logging
from pathlib import Path
from typing import Mapping, Optional

from mmbev.config.schema import ConfigError
from mmbev.config.store import ConfigStore
from mmbev.control.problems import TOKEN_ENV, HTTPProblem

log = logging.getLogger("mmbev.control")

MIN_TOKEN_CHARS = 16
# deploy/control-token.example's value (a test keeps them equal): published, so it never opens writes
PLACEHOLDER_TOKENS = frozenset({"change-me-example-token-not-for-use"})
REALM = "mmbev"


def load_token(token_file: str, environ: Mapping[str, str]) -> Optional[str]:
    """The write token: the first line of `token_file`, else the MMBEV_CONTROL_TOKEN secret, else None (read-only:
    writes refused). A configured but unreadable, empty, short or published (the shipped placeholder) token is a
    ConfigError: never silently open, never open with a token everyone knows. A token file that is a character
    device (/dev/null: docker-compose.yml's secret when no MMBEV_CONTROL_TOKEN_FILE is given) means no token."""
    if token_file and Path(token_file).is_char_device():
        return None
    if token_file:
        try:
            text = Path(token_file).read_text()
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(f"control.token_file: cannot read {token_file}: {err}") from None
        token, source = (text.strip().splitlines() or [""])[0].strip(), f"control.token_file {token_file}"
    elif environ.get(TOKEN_ENV) is not None:
        token, source = environ[TOKEN_ENV].strip(), TOKEN_ENV
    else:
        return None
    if len(token) < MIN_TOKEN_CHARS or not token.isascii() or not token.isprintable():
        raise ConfigError(f"{source}: the token must be at least {MIN_TOKEN_CHARS} printable ASCII characters")
    if token in PLACEHOLDER_TOKENS:
        raise ConfigError(f"{source}: this is the example placeholder shipped in deploy/control-token.example, "
                          "known to everyone: write a secret of your own (e.g. head -c 24 /dev/urandom | base64) "
                          "or give no token for a read-only control plane")
    return token


def startup_token(cc, environ: Mapping[str, str]) -> Optional[str]:
    """load_token for the control section `cc`, with the warnings an operator should see at start."""
    if cc.host not in ("127.0.0.1", "localhost", "::1"):
        log.warning("control plane listens on %s: reachable from other hosts", cc.host)
    token = load_token(cc.token_file, environ)
    if token is None:
        log.warning("no write token (control.token_file or %s): read-only, writes are answered 403", TOKEN_ENV)
    return token


class WriteAccess:
    """The checks every write passes: the bearer token (none configured: writes disabled) and If-Match."""

    def __init__(self, token: Optional[str], require_if_match: bool = True):
        self.token, self.require_if_match = token, require_if_match
        self.fingerprint = hashlib.sha256(token.encode()).hexdigest()[:8] if token else None

    def authorize(self, authorization: Optional[str], actor_header: Optional[str]) -> str:
        """-> the actor of a write; raises HTTPProblem 403 (writes disabled) or 401 (no or a wrong token)."""
        if self.token is None:  # no token can open writes here: say so instead of asking for one
            raise HTTPProblem(403, f"writes are disabled: this control plane has no write token (control.token_file "
                                   f"or {TOKEN_ENV}); it is read-only", "writes-disabled")
        scheme, _, given = (authorization or "").strip().partition(" ")
        if scheme.lower() != "bearer" or not given.strip():
            raise HTTPProblem(401, "a write needs 'Authorization: Bearer <token>'", "unauthorized",
                              {"WWW-Authenticate": f'Bearer realm="{REALM}"'})
        if not hmac.compare_digest(given.strip().encode("utf-8", "replace"), self.token.encode()):
            raise HTTPProblem(401, "the bearer token is not valid", "invalid-token",
                              {"WWW-Authenticate": f'Bearer realm="{REALM}", error="invalid_token", '
                                                   'error_description="the bearer token is not valid"'})
        who = "".join(ch for ch in (actor_header or "") if ch.isprintable()).strip()[:64]
        return f"{who} (token {self.fingerprint})" if who else f"token {self.fingerprint}"

    def precondition(self, store: ConfigStore, if_match: Optional[str]) -> Optional[int]:
        """The expected version from If-Match (None: unconditional). Raises StoreError, or HTTPProblem 428."""
        if if_match is None or not if_match.strip():
            if self.require_if_match:
                raise HTTPProblem(428, "send If-Match: <version> (from GET /v1/config, its ETag) or If-Match: * "
                                       "to write whatever the current version is", "precondition-required")
            return None
        return store.parse_if_match(if_match)
