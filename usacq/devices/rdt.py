"""The ATI Net F/T's RDT protocol (``docs/netft.md``): the UDP port, the request and
record layouts, the commands and the unit codes, shared by both ends: the sensor client
(:class:`usacq.devices.netft.NetFTSensor`) and the simulated sensor
(:class:`usacq.sim.netft_peer.NetFTPeer`).
"""

from __future__ import annotations

import struct

__all__ = [
    "CMD_SET_SOFTWARE_BIAS",
    "CMD_START_BUFFERED",
    "CMD_START_REALTIME",
    "CMD_STOP",
    "FORCE_UNITS",
    "FORCE_UNIT_CODES",
    "RDT_HEADER",
    "RDT_PORT",
    "RECORD",
    "RECORD_SIZE",
    "REQUEST",
    "TORQUE_UNITS",
    "TORQUE_UNIT_CODES",
    "canonical_force_unit",
    "canonical_torque_unit",
]

#: UDP port the Net F/T listens on for RDT requests.
RDT_PORT = 49152
#: First field of every RDT request.
RDT_HEADER = 0x1234
#: RDT commands.
CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003
CMD_SET_SOFTWARE_BIAS = 0x0042

#: Request: header, command, sample count (0 = endless); network byte order.
REQUEST = struct.Struct("!HHI")
#: Record: rdt_sequence, ft_sequence, status, Fx, Fy, Fz, Tx, Ty, Tz (counts).
RECORD = struct.Struct("!IIIiiiiii")
RECORD_SIZE = RECORD.size  # 36


_LBF = 4.4482216152605  # N, exact by definition (0.45359237 kg x 9.80665 m/s^2)
_KGF = 9.80665  # N
_INCH = 0.0254  # m
_FOOT = 0.3048  # m

#: Force units the Net F/T can be configured in: canonical name -> newtons per unit.
FORCE_UNITS: dict[str, float] = {
    "lbf": _LBF,
    "N": 1.0,
    "klbf": 1000.0 * _LBF,
    "kN": 1000.0,
    "kgf": _KGF,
    "gf": _KGF / 1000.0,
}
#: Torque units: canonical name -> newton metres per unit.
TORQUE_UNITS: dict[str, float] = {
    "lbf-in": _LBF * _INCH,
    "lbf-ft": _LBF * _FOOT,
    "N-m": 1.0,
    "N-mm": 1e-3,
    "kgf-cm": _KGF * 0.01,
    "kN-m": 1000.0,
}

# Unit codes (cfgfu / cfgtu, and the TCP interface's calibration record), 1-based as
# in the Net F/T manual: force 1 lbf, 2 N, 3 klbf, 4 kN, 5 kgf, 6 gf; torque
# 1 lbf-in, 2 lbf-ft, 3 N-m, 4 N-mm, 5 kgf-cm, 6 kN-m.
#: Net F/T force unit codes (``cfgfu``) -> canonical names.
FORCE_UNIT_CODES: dict[int, str] = {1: "lbf", 2: "N", 3: "klbf", 4: "kN", 5: "kgf", 6: "gf"}
#: Net F/T torque unit codes (``cfgtu``) -> canonical names.
TORQUE_UNIT_CODES: dict[int, str] = {
    1: "lbf-in",
    2: "lbf-ft",
    3: "N-m",
    4: "N-mm",
    5: "kgf-cm",
    6: "kN-m",
}

# Spellings seen in netftapi2.xml and calibration sheets, after _squash().
_FORCE_ALIASES = {
    "lbf": "lbf", "lb": "lbf", "lbs": "lbf", "pound": "lbf", "pounds": "lbf",
    "n": "N", "newton": "N", "newtons": "N",
    "klbf": "klbf", "klb": "klbf", "kilopound": "klbf", "kip": "klbf",
    "kn": "kN", "kilonewton": "kN", "kilonewtons": "kN",
    "kgf": "kgf", "kg": "kgf", "kilogram": "kgf", "kilogramforce": "kgf", "kp": "kgf",
    "gf": "gf", "g": "gf", "gram": "gf", "gramforce": "gf",
}  # fmt: skip
_TORQUE_ALIASES = {
    "lbfin": "lbf-in", "lbin": "lbf-in", "inlbf": "lbf-in", "inlb": "lbf-in",
    "poundinch": "lbf-in",
    "lbfft": "lbf-ft", "lbft": "lbf-ft", "ftlbf": "lbf-ft", "ftlb": "lbf-ft",
    "poundfoot": "lbf-ft",
    "nm": "N-m", "newtonmeter": "N-m", "newtonmetre": "N-m",
    "nmm": "N-mm", "newtonmillimeter": "N-mm", "newtonmillimetre": "N-mm",
    "kgfcm": "kgf-cm", "kgcm": "kgf-cm", "kilogramcentimeter": "kgf-cm",
    "kilogramcentimetre": "kgf-cm",
    "knm": "kN-m", "kilonewtonmeter": "kN-m", "kilonewtonmetre": "kN-m",
}  # fmt: skip


def _squash(text: str) -> str:
    return "".join(ch for ch in text.strip().lower() if ch not in " -_.*\u00b7/")


def _canonical(unit: str | int, aliases: dict[str, str], codes: dict[int, str], what: str) -> str:
    if isinstance(unit, bool):
        raise ValueError(f"{what} unit: expected a name or a code, got {unit!r}")
    if isinstance(unit, int):
        if unit in codes:
            return codes[unit]
        raise ValueError(f"{what} unit code: expected one of {sorted(codes)}, got {unit}")
    text = str(unit).strip()
    if text.isdigit():
        return _canonical(int(text), aliases, codes, what)
    key = _squash(text)
    if key in aliases:
        return aliases[key]
    names = sorted(set(aliases.values()))
    raise ValueError(f"{what} unit: unknown {unit!r} (known: {', '.join(names)})")


def canonical_force_unit(unit: str | int) -> str:
    """Canonical name (a key of :data:`FORCE_UNITS`) of a force unit.

    Parameters
    ----------
    unit : str or int
        A name as the box writes it (``"N"``, ``"lbf"``, ``"kgf"``, case and
        punctuation ignored) or a Net F/T unit code (1 lbf ... 6 gf).

    Raises
    ------
    ValueError
        Naming the unit that was not recognised.
    """
    return _canonical(unit, _FORCE_ALIASES, FORCE_UNIT_CODES, "force")


def canonical_torque_unit(unit: str | int) -> str:
    """Canonical name (a key of :data:`TORQUE_UNITS`) of a torque unit.

    Parameters
    ----------
    unit : str or int
        A name (``"Nm"``, ``"N-mm"``, ``"lbf-in"``, ``"in-lb"`` ...) or a Net F/T unit
        code (1 lbf-in ... 6 kN-m).
    """
    return _canonical(unit, _TORQUE_ALIASES, TORQUE_UNIT_CODES, "torque")
