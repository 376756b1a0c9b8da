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
from usacq.devices.igtl_images import IGTLImageSource, IGTLImageStats
from usacq.devices.igtl_robot import DEFAULT_ROBOT_PORT, IGTLRobot, IGTLRobotStats
from usacq.devices.netft import NetFTCalibration, NetFTSensor, NetFTStats

__all__ = [
    "DEFAULT_ROBOT_PORT",
    "DeviceError",
    "ForceSensor",
    "IGTLImageSource",
    "IGTLImageStats",
    "IGTLRobot",
    "IGTLRobotStats",
    "ImageFrame",
    "ImageSource",
    "NetFTCalibration",
    "NetFTSensor",
    "NetFTStats",
    "PoseBatch",
    "Robot",
    "WrenchBatch",
]
