"""Device interfaces and backends (simulator, OpenIGTLink robot bridge, ATI Net F/T)."""

from usacq.devices.base import DeviceError, ForceSensor, PoseBatch, Robot, WrenchBatch

__all__ = ["DeviceError", "ForceSensor", "PoseBatch", "Robot", "WrenchBatch"]
