"""Device interfaces and backends (simulator, OpenIGTLink robot bridge, ATI Net F/T)."""

from usacq.devices.base import (
    DeviceError,
    ForceSensor,
    ImageFrame,
    ImageSource,
    PoseBatch,
    Robot,
    WrenchBatch,
)
from usacq.devices.netft import NetFTCalibration, NetFTSensor, NetFTStats

__all__ = [
    "DeviceError",
    "ForceSensor",
    "ImageFrame",
    "ImageSource",
    "NetFTCalibration",
    "NetFTSensor",
    "NetFTStats",
    "PoseBatch",
    "Robot",
    "WrenchBatch",
]
