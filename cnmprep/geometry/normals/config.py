"""The settings of the normal estimators: one frozen :class:`NormalConfig`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from cnmprep.errors import InputError
from cnmprep.geometry.noise import KINECT_SIGMA0

__all__ = ["ADAPTIVE_WINDOWS", "FIT_MODES", "NormalConfig"]

ADAPTIVE_WINDOWS = (5, 9, 15, 21, 27, 45)
"""Window sizes (pixels, odd) the adaptive estimator chooses from. Sizes that are odd multiples of 3 from 9
up are evaluated on the 3x3-cell grid (:mod:`cnmprep.geometry.normals.adaptive`), the others per pixel."""

FIT_MODES = ("inverse_depth", "ray", "pca", "release")


@dataclass(frozen=True)
class NormalConfig:
    """Settings of :func:`~cnmprep.geometry.normals.normals_from_depth` (saved with the outputs they produce).

    Attributes:
        window: odd window size in pixels of the fixed-window fit (ignored when ``adaptive``).
        adaptive: choose the window per pixel for sensor depth (no gradients): each pixel starts at the
            smallest size in ``windows`` whose predicted normal uncertainty under the noise model reaches
            ``target_deg`` and steps down while the fit residual says the window straddles an edge or crease
            (residual variance above ``residual_factor`` times the noise variance) or its plane misses the
            pixel's own point; then windows shifted so that the pixel sits at a corner; then the smallest
            window with the depth-edge gate. Only with ``fit="inverse_depth"``.
        min_depth, max_depth: depths outside (min_depth, max_depth) metres, or non-finite, are invalid.
        edge_threshold: depth-discontinuity gate of the fixed-window fit, as relative depth change per pixel
            of offset: a neighbour ``d`` pixels away (Chebyshev) counts only if
            ``|z_nb - z| <= edge_threshold * d * z + 3 sqrt(2) sigma(z)``. None = no gate (the release's
            fit, fastest; the training loss uses it). The adaptive fallback uses 0.01 when None.
        noise_sigma0: depth noise coefficient of :mod:`cnmprep.geometry.noise` (metres per metre squared).
        fit: ``"inverse_depth"`` (least squares on ``1/z`` as an affine function of the pixel coordinates:
            maximum likelihood under ``sigma_z ~ z^2``), ``"ray"`` (``n ~ C^-1 mu``, ML for noise along the
            ray), ``"pca"`` (total least squares; about twice the error on sensor depth) or ``"release"``
            (the release's ``n . X = 1`` fit, the values of
            :func:`~cnmprep.geometry.normals.normals_unfold_reference` at a fraction of the cost).
        min_points: fewest valid points a window needs.
        windows: odd window sizes of the adaptive estimator (stored sorted, without repeats).
        residual_factor: how many times the expected noise variance a window's residual may reach
            (adaptive). 1.0 was tuned on synthetic rooms (seeds 0, 1, 3) against 1.5 and 2.0.
        target_deg: adaptive estimator's target normal uncertainty (degrees, one sigma).
    """

    window: int = 9
    adaptive: bool = False
    min_depth: float = 0.0
    max_depth: float = 10.0
    edge_threshold: float | None = None
    noise_sigma0: float = KINECT_SIGMA0
    fit: str = "inverse_depth"
    min_points: int = 6
    windows: tuple[int, ...] = ADAPTIVE_WINDOWS
    residual_factor: float = 1.0
    target_deg: float = 0.5

    def __post_init__(self) -> None:
        w = self.window
        if isinstance(w, bool) or not isinstance(w, int) or w < 3 or w % 2 == 0:
            raise InputError(f"window: expected an odd integer >= 3, got {w!r}")
        if not isinstance(self.adaptive, bool):
            raise InputError(f"adaptive: expected True or False, got {self.adaptive!r}")
        if not (0 <= self.min_depth < self.max_depth):
            raise InputError(f"min_depth, max_depth: expected 0 <= min_depth < max_depth metres, got "
                             f"{self.min_depth!r}, {self.max_depth!r}")
        if self.edge_threshold is not None and not self.edge_threshold > 0:
            raise InputError(f"edge_threshold: expected None or > 0, got {self.edge_threshold!r}")
        if not self.noise_sigma0 > 0:
            raise InputError(f"noise_sigma0: expected > 0, got {self.noise_sigma0!r}")
        if self.fit not in FIT_MODES:
            raise InputError(f"fit: expected one of {FIT_MODES}, got {self.fit!r}")
        if isinstance(self.min_points, bool) or not isinstance(self.min_points, int) or self.min_points < 3:
            raise InputError(f"min_points: expected an integer >= 3, got {self.min_points!r}")
        values = [] if isinstance(self.windows, str | bytes) else list(self.windows)
        if not values or any(isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 3 or s % 2 == 0
                             for s in values):
            raise InputError(f"windows: expected odd sizes >= 3, got {self.windows!r}")
        object.__setattr__(self, "windows", tuple(sorted({int(s) for s in values})))
        if not self.residual_factor > 0:
            raise InputError(f"residual_factor: expected > 0, got {self.residual_factor!r}")
        if not 0 < self.target_deg < 90:
            raise InputError(f"target_deg: expected in (0, 90) degrees, got {self.target_deg!r}")
        if self.adaptive and self.fit != "inverse_depth":
            raise InputError(f"fit: the adaptive estimator fits inverse depth ('inverse_depth'), got {self.fit!r}")

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form of the settings."""
        out = dataclasses.asdict(self)
        out["windows"] = list(self.windows)
        return out
