"""Weight compensation (eq. 19) and fluctuation compensation, FCRF (eq. 20).

Eq. (19) maps the (filtered) sensor measurement to the reaction force in {tcp}::

    tcpF_r = tcp_sR (sF_m - s_bR bW - sF_off)

with the eq. (16) sign of the offset (see :mod:`normal_align.calibration`).

Eq. (20), the fluctuation-compensated reaction force (FCRF), rescales each sample
so that its axial component equals the mean axial force of the rotation::

    tcpF^(i) = (mean(F_z) / F_z(i)) tcpF(i)     if  mean(F_z) / F_z(i) < T1

Our reading of eq. (20): samples with ``0 < mean(F_z)/F_z(i) < T1`` are scaled;
all others are left unscaled.  That covers two cases the paper does not discuss:

* ``ratio >= T1``: ``|F_z(i)|`` dropped below ``|mean| / T1`` -- the contact is
  partly lost, and scaling would amplify noise; the sample is kept as measured.
* ``ratio <= 0``: ``F_z(i)`` has the opposite sign of the mean or is zero (no
  contact); a negative scale would flip the lateral force, so it is kept as measured.

The paper gives no value for ``T1``.  Our default ``T1 = 1.2`` scales samples whose
axial force is at least ``1/1.2 = 83 %`` of the mean (down to about 4.2 N at the
paper's 5 N), which covers the controller fluctuations ``F_c +- Delta F`` seen in
Fig. 8(b) while leaving samples near a contact loss alone.  Samples with a larger
than average axial force (ratio < 1) are always scaled, as eq. (20) states.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from normal_align.calibration import LoadModel

__all__ = ["FCRF_THRESHOLD", "compensate_load", "fcrf", "fcrf_scale"]

#: Default ``T1`` of eq. (20) (the paper gives none).
FCRF_THRESHOLD = 1.2


def _as_forces(value: ArrayLike, name: str) -> NDArray[np.float64]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (n, 3), got {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one sample, got 0")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: {int(np.count_nonzero(~np.isfinite(arr)))} non-finite value(s)")
    return arr


def compensate_load(
    forces_sensor: ArrayLike, tcp2base: ArrayLike, load: LoadModel, sensor2tcp: ArrayLike
) -> NDArray[np.float64]:
    """Weight- and offset-compensated reaction force in {tcp}, eq. (19).

    Parameters
    ----------
    forces_sensor : (n, 3) float, N
        Measured (filtered) forces in the sensor frame.
    tcp2base : (n, 4, 4) float
        Pose at each force sample.
    load : LoadModel
    sensor2tcp : (4, 4) float

    Returns
    -------
    (n, 3) float, N
        Force of the tissue on the probe in {tcp} (``F_z ~ -F_c`` in contact).
    """
    if not isinstance(load, LoadModel):
        raise ValueError(f"load: expected LoadModel, got {type(load).__name__}")
    return load.compensate(forces_sensor, tcp2base, sensor2tcp)


def fcrf_scale(forces_tcp: ArrayLike, threshold: float = FCRF_THRESHOLD) -> NDArray[np.float64]:
    """Per-sample factor of eq. (20): ``mean(F_z)/F_z(i)`` where applied, else 1.

    Parameters
    ----------
    forces_tcp : (n, 3) float, N
        Reaction forces in {tcp}.
    threshold : float
        ``T1`` (> 1).

    Returns
    -------
    (n,) float
    """
    f = _as_forces(forces_tcp, "forces_tcp")
    t1 = float(threshold)
    if not (np.isfinite(t1) and t1 > 1):
        raise ValueError(f"threshold: expected a finite T1 > 1, got {threshold}")
    fz = f[:, 2]
    mean_fz = float(np.mean(fz))
    if mean_fz == 0.0:
        raise ValueError("forces_tcp: mean F_z is 0 N, no contact force to normalise to")
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = mean_fz / fz
    apply = np.isfinite(ratio) & (ratio > 0) & (ratio < t1)
    return np.where(apply, ratio, 1.0)


def fcrf(forces_tcp: ArrayLike, threshold: float = FCRF_THRESHOLD) -> NDArray[np.float64]:
    """Fluctuation-compensated reaction force, eq. (20).

    Parameters
    ----------
    forces_tcp : (n, 3) float, N
    threshold : float
        ``T1``; see the module notes for the reading of eq. (20) taken here.

    Returns
    -------
    (n, 3) float, N
        All three components of each scaled sample are multiplied by the same factor,
        so scaled samples have ``F_z = mean(F_z)``.
    """
    f = _as_forces(forces_tcp, "forces_tcp")
    return f * fcrf_scale(f, threshold)[:, None]
