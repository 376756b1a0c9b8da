"""Acquisition: sessions, configuration, aligned sweeps recorded to PLUS sequence files."""

from usacq.acquisition.config import ConfigError, SessionConfig, SweepConfig, load_config
from usacq.acquisition.live import SlicerLink, SlicerLinkStats
from usacq.acquisition.session import Session, SweepResult

__all__ = [
    "ConfigError",
    "Session",
    "SessionConfig",
    "SlicerLink",
    "SlicerLinkStats",
    "SweepConfig",
    "SweepResult",
    "load_config",
]
