"""Motion tokens: who may move the robot (``docs/safety.md``, "Threat model / network").

A motion command from the network (the robot bridge, ``docs/protocol.md``) or from the GUI
is carried out only when it comes with the session's **motion token**, a random secret
printed once at start (``usacq sim serve`` prints it with the ports; a robot side may
instead be configured with one) or configured (``[robot] token`` in ``lab.toml``, the
environment variable :data:`TOKEN_ENV`).  The token is never logged: log
:func:`fingerprint` to tell tokens apart.

The same check serves every face that can move the robot: the robot side answers
``AUTH <token>`` with :meth:`MotionToken.check`, a GUI guards its motion actions with
:meth:`MotionToken.require`.

Examples
--------
>>> token = MotionToken.generate()
>>> token.check(token.secret)
True
>>> token.check("guess")
False
>>> len(fingerprint(token.secret))
8
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
from dataclasses import dataclass, field

__all__ = [
    "TOKEN_ENV",
    "TOKEN_MIN_LENGTH",
    "MotionToken",
    "NotAuthorisedError",
    "fingerprint",
    "new_token",
    "redact",
    "token_from_environment",
    "validate_token",
]

#: Environment variable a client reads the motion token from when none is configured.
TOKEN_ENV = "USACQ_TOKEN"
#: Shortest token accepted (characters); :func:`new_token` makes 32 (192 random bits).
TOKEN_MIN_LENGTH = 16
_ALPHABET = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_")


class NotAuthorisedError(PermissionError):
    """A motion was asked for without the motion token (or with a wrong one)."""


def new_token() -> str:
    """A fresh random token: 32 URL-safe characters, 192 bits from :mod:`secrets`."""
    return secrets.token_urlsafe(24)


def validate_token(token: str, where: str = "token") -> str:
    """``token`` if it can serve as a motion token, else ``ValueError`` naming ``where``.

    At least :data:`TOKEN_MIN_LENGTH` characters of ``A-Z a-z 0-9 - _`` (one word on the
    bridge's command line).  The message never quotes the token.
    """
    if not isinstance(token, str):
        raise ValueError(f"{where}: expected a string, got {type(token).__name__}")
    if len(token) < TOKEN_MIN_LENGTH or not set(token) <= _ALPHABET:
        raise ValueError(
            f"{where}: expected at least {TOKEN_MIN_LENGTH} characters of A-Z a-z 0-9 - _ "
            f"(got {len(token)} characters)"
        )
    return token


def token_from_environment() -> str | None:
    """The token in :data:`TOKEN_ENV`, validated; None when it is not set."""
    value = os.environ.get(TOKEN_ENV)
    if not value:
        return None
    return validate_token(value, f"environment variable {TOKEN_ENV}")


def fingerprint(token: str) -> str:
    """8 hex digits of the token's SHA-256: safe to log, tells two tokens apart."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()[:8]


def redact(text: str, token: str | None) -> str:
    """``text`` with every occurrence of ``token`` replaced (before logging a command)."""
    if not token:
        return text
    return text.replace(token, f"<token {fingerprint(token)}>")


@dataclass(frozen=True)
class MotionToken:
    """The secret that authorises motion, compared in constant time.

    Attributes
    ----------
    secret : str
        Not shown by ``repr`` (only its fingerprint is).
    """

    secret: str = field(repr=False)

    def __post_init__(self) -> None:
        validate_token(self.secret)

    @classmethod
    def generate(cls) -> MotionToken:
        """A fresh random token (:func:`new_token`)."""
        return cls(new_token())

    @classmethod
    def resolve(cls, configured: str | None = None) -> MotionToken:
        """The configured token, else the environment's, else a fresh one."""
        if configured:
            return cls(configured)
        env = token_from_environment()
        return cls(env) if env else cls.generate()

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.secret)

    def check(self, offered: str | None) -> bool:
        """True when ``offered`` is the token (constant-time comparison)."""
        if not isinstance(offered, str):
            return False
        return hmac.compare_digest(offered.encode("utf-8"), self.secret.encode("utf-8"))

    def require(self, offered: str | None, action: str = "motion") -> None:
        """Raise :class:`NotAuthorisedError` unless ``offered`` is the token."""
        if not self.check(offered):
            raise NotAuthorisedError(
                f"{action}: not authorised (the motion token printed at start, "
                f"or {TOKEN_ENV}, is needed)"
            )

    def __repr__(self) -> str:
        return f"MotionToken(fingerprint={self.fingerprint!r})"
