"""usacq: robotic 3D ultrasound acquisition.

Force-based probe normal alignment (plugin ``normal_align``), compliant sweeps,
tracked-frame recording, bone evaluation; hardware or the built-in simulator.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
