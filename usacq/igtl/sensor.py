"""SENSOR messages (OpenIGTLink protocol 2) and the packed 64-bit SI unit.

pyigtl has no SENSOR message, so the codec is ours.  Content layout, from the
specification page "SensorData" (big-endian):

=========  ===============  ================================================
field      type             meaning
=========  ===============  ================================================
LARRAY     uint8            number of values, 0..255
STATUS     uint8            sensor status (reserved; 0)
UNIT       uint64           packed SI unit, see :func:`pack_unit`
DATA       float64[LARRAY]  the values
=========  ===============  ================================================

The unit field (specification page "Unit"): bits 63..60 SI prefix, then six
10-bit groups, each a 6-bit unit code and a 4-bit two's-complement exponent
(``0xF`` = -1), from the most significant end.  This is what the reference C
library's ``igtl_unit_pack`` produces; note the worked example on the "SensorData"
page writes exponents of 0 for N*m, and ``igtl::Unit::Append`` in OpenIGTLink 1.11
overwrites its first slot on every call, so neither is followed here.

A wrench travels as one SENSOR of 6 values ``[Fx, Fy, Fz, Tx, Ty, Tz]``.  A SENSOR
carries one unit for all its values: wrench messages say newton
(:data:`UNIT_NEWTON`) and, by the convention of this project, the last three
values are newton metres.  Use :meth:`Sensor.from_wrench` / :meth:`Sensor.as_wrench`.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from usacq.igtl.framing import DecodeError

__all__ = [
    "PREFIX_MILLI",
    "PREFIX_NONE",
    "UNIT_METER",
    "UNIT_NEWTON",
    "UNIT_NEWTON_METER",
    "Sensor",
    "decode_sensor",
    "encode_sensor",
    "pack_unit",
    "unpack_unit",
]

PREFIX_NONE = 0x0
PREFIX_MILLI = 0xB
_UNIT_CODE_METER = 0x01
_UNIT_CODE_NEWTON = 0x0B

_SENSOR_HEADER = struct.Struct(">BBQ")


def pack_unit(prefix: int, terms: Sequence[tuple[int, int]]) -> int:
    """Pack an SI unit into OpenIGTLink's 64-bit unit field.

    Parameters
    ----------
    prefix : int
        SI prefix code, 0..15 (0 none, 0x3 kilo, 0xB milli, 0xC micro; see the
        specification page "Unit").
    terms : sequence of (unit code, exponent), at most 6
        Unit codes 0..63 (0x01 metre, 0x02 gram, 0x03 second, 0x0B newton, ...);
        exponents -7..7.

    Returns
    -------
    int
        The uint64 field.

    Examples
    --------
    >>> hex(pack_unit(0, [(0x0B, 1), (0x01, 1)]))  # N*m
    '0x2c4110000000000'
    """
    if not 0 <= prefix <= 0xF:
        raise ValueError(f"unit prefix: expected 0..15, got {prefix!r}")
    if len(terms) > 6:
        raise ValueError(f"unit: at most 6 (unit, exponent) terms, got {len(terms)}")
    value = prefix << 60
    for index, (code, exponent) in enumerate(terms):
        if not 0 <= code <= 0x3F:
            raise ValueError(f"unit term {index}: unit code expected 0..63, got {code!r}")
        if not -7 <= exponent <= 7:
            raise ValueError(f"unit term {index}: exponent expected -7..7, got {exponent!r}")
        group = (code << 4) | (exponent & 0xF)
        value |= group << (50 - 10 * index)
    return value


def unpack_unit(value: int) -> tuple[int, tuple[tuple[int, int], ...]]:
    """Inverse of :func:`pack_unit`: ``(prefix, ((code, exponent), ...))``, empty slots omitted."""
    if not 0 <= value < 2**64:
        raise ValueError(f"unit: expected a uint64, got {value!r}")
    prefix = value >> 60
    terms = []
    for index in range(6):
        group = (value >> (50 - 10 * index)) & 0x3FF
        code, exp4 = group >> 4, group & 0xF
        if code == 0 and exp4 == 0:
            continue
        terms.append((code, exp4 - 16 if exp4 >= 8 else exp4))
    return prefix, tuple(terms)


#: newton
UNIT_NEWTON: int = pack_unit(PREFIX_NONE, [(_UNIT_CODE_NEWTON, 1)])
#: newton metre
UNIT_NEWTON_METER: int = pack_unit(PREFIX_NONE, [(_UNIT_CODE_NEWTON, 1), (_UNIT_CODE_METER, 1)])
#: metre
UNIT_METER: int = pack_unit(PREFIX_NONE, [(_UNIT_CODE_METER, 1)])


@dataclass(frozen=True, eq=False)
class Sensor:
    """SENSOR content: an array of float64 readings with one unit.

    Attributes
    ----------
    data : (n,) float64 ndarray, read-only, n <= 255
        Values in the unit ``unit``.
    unit : int
        Packed 64-bit SI unit (:func:`pack_unit`); 0 = unspecified.
    status : int
        uint8, reserved by the specification; 0.
    """

    data: NDArray[np.float64]
    unit: int = 0
    status: int = 0

    def __post_init__(self) -> None:
        try:
            arr = np.array(self.data, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"sensor data: expected numbers, got {self.data!r}") from exc
        if arr.ndim != 1:
            raise ValueError(f"sensor data: expected shape (n,), got {arr.shape}")
        if arr.shape[0] > 255:
            raise ValueError(f"sensor data: at most 255 values, got {arr.shape[0]}")
        if not 0 <= int(self.unit) < 2**64:
            raise ValueError(f"sensor unit: expected a uint64, got {self.unit!r}")
        if not 0 <= int(self.status) <= 255:
            raise ValueError(f"sensor status: expected 0..255, got {self.status!r}")
        arr.setflags(write=False)
        object.__setattr__(self, "data", arr)
        object.__setattr__(self, "unit", int(self.unit))
        object.__setattr__(self, "status", int(self.status))

    @classmethod
    def from_wrench(cls, wrench: ArrayLike, status: int = 0) -> Sensor:
        """SENSOR for one wrench.

        Parameters
        ----------
        wrench : (6,) array_like
            ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in N and N m.
        """
        arr = np.asarray(wrench, dtype=np.float64)
        if arr.shape != (6,):
            raise ValueError(f"wrench: expected shape (6,), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("wrench: non-finite value(s) (NaN or inf)")
        return cls(arr, UNIT_NEWTON, status)

    def as_wrench(self) -> NDArray[np.float64]:
        """The 6 values as a wrench, ``[Fx, Fy, Fz, Tx, Ty, Tz]`` in N and N m.

        Raises
        ------
        ValueError
            If there are not 6 values or the unit is neither newton nor unspecified.
        """
        if self.data.shape != (6,):
            raise ValueError(f"wrench: expected 6 sensor values, got {self.data.shape[0]}")
        if self.unit not in (0, UNIT_NEWTON):
            raise ValueError(
                f"wrench: expected unit newton (0x{UNIT_NEWTON:016x}) or 0, got 0x{self.unit:016x}"
            )
        return self.data.copy()


def encode_sensor(sensor: Sensor) -> bytes:
    """SENSOR content bytes."""
    header = _SENSOR_HEADER.pack(sensor.data.shape[0], sensor.status, sensor.unit)
    return header + sensor.data.astype(">f8").tobytes()


def decode_sensor(content: memoryview) -> Sensor:
    """Parse SENSOR content.

    Raises
    ------
    DecodeError
        If the content length does not match ``10 + 8 * LARRAY``.
    """
    if len(content) < _SENSOR_HEADER.size:
        raise DecodeError(
            f"SENSOR: content of {len(content)} bytes is shorter than its 10-byte header"
        )
    larray, status, unit = _SENSOR_HEADER.unpack(content[: _SENSOR_HEADER.size])
    expected = _SENSOR_HEADER.size + 8 * larray
    if len(content) != expected:
        raise DecodeError(
            f"SENSOR: LARRAY={larray} needs {expected} content bytes, got {len(content)}"
        )
    data = np.frombuffer(content[_SENSOR_HEADER.size :], dtype=">f8").astype(np.float64)
    return Sensor(data, unit, status)
