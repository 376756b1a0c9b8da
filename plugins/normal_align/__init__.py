"""normal_align: force-based probe normal alignment (Jiang et al., IEEE TIE 2021) and beyond."""

from normal_align.result import FitQuality, NormalEstimate, RotationEstimate

__all__ = ["FitQuality", "NormalEstimate", "RotationEstimate"]
