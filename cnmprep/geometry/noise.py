"""The depth noise model, defined once for the normals, the planes and the synthetic renderer.

Axial (along the optical axis) noise of structured-light and time-of-flight depth grows with the square of
the depth: ``sigma(z) = sigma0 * z**2`` metres, z in metres, with ``sigma0 = KINECT_SIGMA0`` for the
Kinect v1 (Khoshelham and Elberink 2012). Depth stored in millimetre steps adds a uniform quantisation
error of variance :data:`QUANTISATION_VAR`. In inverse depth ``rho = 1/z`` the first term becomes the
constant ``sigma0`` (``d rho = dz / z**2``), which is why a least-squares plane fit on ``1/z`` is the
maximum-likelihood fit under this model.
"""

from __future__ import annotations

from typing import TypeVar, cast

import numpy as np

__all__ = ["KINECT_SIGMA0", "QUANTISATION_VAR", "depth_sigma", "inverse_depth_variance"]

KINECT_SIGMA0 = 1.425e-3
"""Kinect v1 axial depth noise coefficient: ``sigma(z) = KINECT_SIGMA0 * z**2`` metres (z in metres)."""

QUANTISATION_VAR = 1e-3 ** 2 / 12
"""Variance (m^2) of millimetre depth quantisation: the noise floor at short range."""

ArrayT = TypeVar("ArrayT")


def depth_sigma(z: ArrayT, sigma0: float = KINECT_SIGMA0, out: np.ndarray | None = None) -> ArrayT:
    """Axial noise sigma (metres) of depth ``z`` (metres; numpy array, torch tensor or float): ``sigma0 z^2``;
    ``out``: a float numpy array of z's shape to write it into (it may be ``z`` itself)."""
    if out is not None:
        values = cast(np.ndarray, z)
        np.multiply(values, values, out=out)
        out *= sigma0
        return out  # type: ignore[return-value]  # the numpy array the caller gave
    return z * z * sigma0  # type: ignore[operator]  # any array type with arithmetic


def inverse_depth_variance(rho: ArrayT, sigma0: float = KINECT_SIGMA0) -> ArrayT:
    """Noise variance of inverse depth ``rho = 1/z`` (1/m, any array type): ``sigma0^2`` from the axial noise
    plus the millimetre quantisation ``QUANTISATION_VAR * rho^4``."""
    rho_sq = rho * rho  # type: ignore[operator]  # any array type with arithmetic
    return rho_sq * rho_sq * QUANTISATION_VAR + sigma0 * sigma0
