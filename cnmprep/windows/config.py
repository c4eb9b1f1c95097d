"""Settings of window generation (:class:`WindowConfig`) and the names of the windows file format."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cnmprep.errors import InputError

__all__ = ["FILTERS", "KEYFRAME_DISTANCE", "REFERENCES", "SELECTIONS", "WINDOWS_FORMAT", "WINDOWS_FORMAT_VERSION",
           "WindowConfig"]


WINDOWS_FORMAT = "cnmprep-windows"


WINDOWS_FORMAT_VERSION = 1
#: Reasons a candidate window is dropped, in the order they are tested (each window counts under one).


FILTERS = ("missing_frames", "invalid_pose", "low_valid_depth", "too_little_motion", "too_much_motion")


REFERENCES = ("middle", "last")


SELECTIONS = ("interval", "pose")


KEYFRAME_DISTANCE = 0.1  # DeepVideoMVS's keyframe threshold


@dataclass(frozen=True)
class WindowConfig:
    """How windows are formed and filtered.

    Attributes:
        interval: frames (ids, or positions) between consecutive views; paper: 10.
        views: frames per window including the reference; 3, 5 or 7 for a middle reference (odd), any >= 2
            for a last reference. Paper: 3.
        reference: ``"middle"`` (paper) or ``"last"``.
        stride: reference candidates are the frame ids (positions) divisible by ``stride``; None takes the
            split's ``ref_step`` (3 for the 7-Scenes protocol) or 1. Not applied to explicit frame lists.
        min_valid_depth: minimum fraction (0..1) of reference depth pixels that are valid (non-zero).
        min_motion: minimum pose distance (metres-like, DeepVideoMVS) between the reference and every source.
        max_motion: maximum pose distance between the reference and every source; None = no limit.
        select: ``"interval"`` (sources at fixed id offsets, the paper) or ``"pose"`` (DeepVideoMVS keyframes: a
            frame becomes a keyframe when its pose distance to the previous keyframe is at least
            ``keyframe_distance``; references are keyframes and their sources the neighbouring keyframes,
            ordered by pose distance to the reference, as DeepVideoMVS's keyframe buffer and SimpleRecon's
            tuples).
        keyframe_distance: the keyframe threshold of ``select="pose"`` (pose distance, metres-like); 0.1 as
            DeepVideoMVS.
    """

    interval: int = 10
    views: int = 3
    reference: str = "middle"
    stride: int | None = None
    min_valid_depth: float = 0.0
    min_motion: float = 0.0
    max_motion: float | None = None
    select: str = "interval"
    keyframe_distance: float = KEYFRAME_DISTANCE

    def __post_init__(self) -> None:
        if self.select not in SELECTIONS:
            raise InputError(f"select: expected one of {SELECTIONS}, got {self.select!r}")
        if not (np.isfinite(self.keyframe_distance) and self.keyframe_distance > 0):
            raise InputError(f"keyframe_distance: expected a finite value > 0, got {self.keyframe_distance}")
        if not isinstance(self.interval, int) or self.interval < 1:
            raise InputError(f"interval: expected an integer >= 1, got {self.interval!r}")
        if self.reference not in REFERENCES:
            raise InputError(f"reference: expected one of {REFERENCES}, got {self.reference!r}")
        if not isinstance(self.views, int) or self.views < 2:
            raise InputError(f"views: expected an integer >= 2, got {self.views!r}")
        if self.reference == "middle" and self.views % 2 == 0:
            raise InputError(f"views: a middle reference needs an odd number of views (3, 5, 7), got {self.views}")
        if self.stride is not None and (not isinstance(self.stride, int) or self.stride < 1):
            raise InputError(f"stride: expected an integer >= 1 or None, got {self.stride!r}")
        if not 0.0 <= self.min_valid_depth <= 1.0:
            raise InputError(f"min_valid_depth: expected a fraction in [0, 1], got {self.min_valid_depth}")
        if not self.min_motion >= 0.0:
            raise InputError(f"min_motion: expected >= 0, got {self.min_motion}")
        if self.max_motion is not None and not self.max_motion >= self.min_motion:
            raise InputError(f"max_motion: expected >= min_motion ({self.min_motion}), got {self.max_motion}")

    def source_offsets(self) -> tuple[int, ...]:
        """Offsets of the sources from the reference, in source order (see the module docstring); for
        ``select="pose"`` the offsets in keyframes (neighbouring keyframes), before ordering by distance."""
        if self.reference == "middle":
            out: list[int] = []
            step = 1 if self.select == "pose" else self.interval
            for k in range(1, (self.views - 1) // 2 + 1):
                out += [k * step, -k * step]
            return tuple(out)
        return tuple(-k * (1 if self.select == "pose" else self.interval) for k in range(1, self.views))

    def rule(self) -> dict:
        """The selection rule, as recorded in the header line of a windows file."""
        if self.select == "pose":
            return {"select": "pose", "keyframe_distance": self.keyframe_distance,
                    "distance": "sqrt(|t|^2 + r^2), r = sqrt(2 (1 - tr(R)/3)) of the relative pose (DeepVideoMVS)",
                    "keyframe": "first valid pose; then each frame at distance >= keyframe_distance from the "
                                "previous keyframe", "reference": self.reference, "views": self.views,
                    "sources": "the neighbouring keyframes (before and after for a middle reference, before for a "
                               "last one), ordered by pose distance to the reference"}
        return {"select": "interval", "interval": self.interval, "reference": self.reference, "views": self.views,
                "source_offsets": list(self.source_offsets())}
