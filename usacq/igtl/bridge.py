"""The robot bridge protocol (``docs/protocol.md``): device names, the command grammar and
its parser, shared by both ends: the host's client (:class:`usacq.devices.igtl_robot.IGTLRobot`)
and any robot side (the simulator's :class:`usacq.sim.robot_peer.RobotPeer`, a Sunrise or
ROS bridge written after the same document).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

__all__ = [
    "ACK_PREFIX",
    "AUTH_VERB",
    "COMMAND_PREFIX",
    "DEFAULT_ROBOT_PORT",
    "DONE_PREFIX",
    "ERROR_DEVICE",
    "ERROR_PREFIX",
    "HEARTBEAT_DEVICE",
    "MAX_HEARTBEAT",
    "MAX_ID_LENGTH",
    "OPEN_VERBS",
    "POSE_DEVICE",
    "VERBS",
    "WRENCH_DEVICE",
    "CommandSyntaxError",
    "RobotCommand",
    "format_command",
    "parse_command",
    "parse_command_id",
]

#: TCP port of the robot bridge (18944, OpenIGTLink's default, stays Slicer's / PLUS's).
DEFAULT_ROBOT_PORT = 18945
#: TRANSFORM device name of the pose stream: ``tcp2base``, translation mm.
POSE_DEVICE = "TCPToBase"
#: SENSOR device name of the optional wrench stream (robot's estimate, {tcp}, N and N m).
WRENCH_DEVICE = "TCPWrench"
#: Device-name prefixes of commands and replies, followed by the command id.
COMMAND_PREFIX = "CMD_"
ACK_PREFIX = "ACK_"
DONE_PREFIX = "DONE_"
ERROR_PREFIX = "ERROR_"
#: Device name of an error that belongs to no command (bad device name, safety stop while idle).
ERROR_DEVICE = "ERROR"
#: STRING device name of the host's heartbeat, text ``<timeout s>``: once a client has
#: sent one, the robot side stops on its own (holds, force mode off, ``ERROR``) when
#: nothing comes from that client for ``timeout`` s (the host fell silent).
HEARTBEAT_DEVICE = "HEARTBEAT"
#: Longest heartbeat timeout a robot side accepts, s.
MAX_HEARTBEAT = 10.0
#: Longest command id: ``ERROR_<id>`` must fit OpenIGTLink's 20-byte device name.
MAX_ID_LENGTH = 20 - len(ERROR_PREFIX)

#: The verb that presents the motion token (``AUTH <token>``, once per connection).
AUTH_VERB = "AUTH"
#: Verbs carried out without the token: none of them starts a motion (STOP ends one).
OPEN_VERBS = frozenset({"PING", "STOP", AUTH_VERB})

#: Verb -> number of numeric arguments (ROTATE also takes its axis first, AUTH its token).
VERBS: dict[str, int] = {
    "AUTH": 0,
    "PING": 0,
    "STOP": 0,
    "POSITION_MODE": 0,
    "WAIT": 1,
    "FORCE_MODE": 2,
    "FORCE_TRACK": 2,
    "ROTATE": 2,
    "MOVE_LINEAR": 4,
    "MOVE_TO": 17,
}
_AXES = ("x", "y", "z")


class CommandSyntaxError(ValueError):
    """A command text or command device name that does not follow the grammar."""


@dataclass(frozen=True)
class RobotCommand:
    """One command as it travels (wire units: mm, mm/s, rad, rad/s, N, N/m, s).

    Attributes
    ----------
    verb : str
        A key of :data:`VERBS`.
    numbers : tuple of float
        The numeric arguments, finite, as many as ``VERBS[verb]``.
    axis : {"x", "y", "z"} or None
        ROTATE only.
    token : str or None
        AUTH only: the motion token (:mod:`usacq.security`); never in ``repr``.
    """

    verb: str
    numbers: tuple[float, ...] = ()
    axis: str | None = None
    token: str | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if self.verb not in VERBS:
            raise CommandSyntaxError(
                f"unknown command {self.verb!r} (known: {', '.join(sorted(VERBS))})"
            )
        numbers = tuple(float(v) for v in self.numbers)
        if len(numbers) != VERBS[self.verb]:
            raise CommandSyntaxError(
                f"{self.verb}: expected {VERBS[self.verb]} number(s), got {len(numbers)}"
            )
        bad = [v for v in numbers if not math.isfinite(v)]
        if bad:
            raise CommandSyntaxError(f"{self.verb}: non-finite argument(s) {bad}")
        if self.verb == "FORCE_TRACK" and numbers[1] not in (0.0, 1.0):
            raise CommandSyntaxError(
                f"FORCE_TRACK: normal tracking must be 0 or 1, got {numbers[1]!r}"
            )
        if (self.verb == "ROTATE") != (self.axis is not None):
            raise CommandSyntaxError(f"{self.verb}: an axis is for ROTATE only, got {self.axis!r}")
        if self.axis is not None and self.axis not in _AXES:
            raise CommandSyntaxError(f"ROTATE: axis must be x, y or z, got {self.axis!r}")
        if (self.verb == AUTH_VERB) != (self.token is not None):
            raise CommandSyntaxError(f"{self.verb}: a token is for AUTH only")
        if self.token is not None and (not self.token or any(c.isspace() for c in self.token)):
            raise CommandSyntaxError("AUTH: the token must be one word")
        object.__setattr__(self, "numbers", numbers)

    def encode(self) -> str:
        """The command text (numbers in Python's shortest round-trip form)."""
        if self.token is not None:
            return f"{AUTH_VERB} {self.token}"
        words = [self.verb] + ([self.axis] if self.axis is not None else [])
        return " ".join(words + [repr(v) for v in self.numbers])


def format_command(verb: str, *numbers: float, axis: str | None = None) -> str:
    """Command text, e.g. ``format_command("WAIT", 0.5) == "WAIT 0.5"``."""
    return RobotCommand(verb, tuple(numbers), axis).encode()


def parse_command(text: str) -> RobotCommand:
    """Parse a command text.

    Grammar (ASCII, words separated by white space, verbs upper case)::

        PING | STOP | POSITION_MODE
        AUTH <token>                                          (the motion token)
        WAIT <duration s>
        FORCE_MODE <force N> <stiffness N/m>
        FORCE_TRACK <force N> <normal tracking: 0 or 1>
        ROTATE <x|y|z> <angle rad> <angular velocity rad/s>
        MOVE_LINEAR <dx mm> <dy mm> <dz mm> <speed mm/s>      (TCP frame at the start)
        MOVE_TO <16 numbers: tcp2base row by row, translation mm> <speed mm/s>

    Raises
    ------
    CommandSyntaxError
        Naming what is wrong (unknown verb, argument count, a word that is not a
        number, a non-finite number, a bad axis).
    """
    words = text.split()
    if not words:
        raise CommandSyntaxError("empty command")
    verb, rest = words[0], words[1:]
    if verb not in VERBS:
        raise CommandSyntaxError(
            f"unknown command {verb[:20]!r} (known: {', '.join(sorted(VERBS))})"
        )
    if verb == AUTH_VERB:  # the token is never quoted back
        if len(rest) != 1:
            raise CommandSyntaxError(f"AUTH: expected 1 token, got {len(rest)} words")
        return RobotCommand(AUTH_VERB, token=rest[0])
    axis = None
    if verb == "ROTATE":
        if not rest:
            raise CommandSyntaxError("ROTATE: expected an axis (x, y or z) and 2 numbers")
        axis, rest = rest[0], rest[1:]
        if axis not in _AXES:
            raise CommandSyntaxError(f"ROTATE: axis must be x, y or z, got {axis!r}")
    if len(rest) != VERBS[verb]:
        raise CommandSyntaxError(f"{verb}: expected {VERBS[verb]} number(s), got {len(rest)}")
    numbers = []
    for word in rest:
        try:
            numbers.append(float(word))
        except ValueError:
            raise CommandSyntaxError(f"{verb}: {word!r} is not a number") from None
    return RobotCommand(verb, tuple(numbers), axis)


def parse_command_id(device_name: str, prefix: str = COMMAND_PREFIX) -> str:
    """The id in ``<prefix><id>`` (1 to :data:`MAX_ID_LENGTH` ASCII letters or digits).

    Raises
    ------
    CommandSyntaxError
        If the name does not start with ``prefix`` or the id is empty or malformed.
    """
    if not device_name.startswith(prefix):
        raise CommandSyntaxError(f"device name {device_name!r}: a command is named {prefix}<id>")
    cid = device_name[len(prefix) :]
    if not (0 < len(cid) <= MAX_ID_LENGTH and cid.isascii() and cid.isalnum()):
        raise CommandSyntaxError(
            f"device name {device_name!r}: the id must be 1 to {MAX_ID_LENGTH} letters or digits"
        )
    return cid
