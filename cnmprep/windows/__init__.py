"""Frame windows: a reference frame and its source frames, filtered, written as JSON Lines.

A window is a reference frame id and the ids of its sources. With a middle reference the sources are, in
this order, ``[ref + interval, ref - interval, ref + 2 interval, ref - 2 interval, ...]`` (the release's
2-view evaluation: source 1 is the frame ``interval`` after the reference, source 2 the one before); with a
last reference they are ``[ref - interval, ref - 2 interval, ...]``. Ids are the shard's ``frame_id`` values
(or list positions for splits with ``units="position"``, see :mod:`cnmprep.formats.splits`).

Every candidate window that is dropped is counted under exactly one reason, the first that applies, in
the order of :data:`FILTERS`: a frame missing from the shard, a frame with an invalid pose, a reference
depth valid fraction below ``min_valid_depth``, a source closer than ``min_motion`` or farther than
``max_motion`` from the reference (DeepVideoMVS pose distance, :func:`cnmprep.geometry.camera.pose_distance`).

Output (``docs/windows.md``): one JSON object per line, ``{"scan", "shard", "ref", "sources", "split",
"ref_valid_depth", "motion"}``, sorted by scan name then reference id; the settings and counters go to the
side file ``<output stem>.settings.json``, written last, which marks the output complete.
"""

from __future__ import annotations

from cnmprep.windows.config import (
    FILTERS,
    KEYFRAME_DISTANCE,
    REFERENCES,
    SELECTIONS,
    WINDOWS_FORMAT,
    WINDOWS_FORMAT_VERSION,
    WindowConfig,
)
from cnmprep.windows.generate import (
    ScanWindows,
    WindowsSummary,
    empty_counters,
    generate_windows,
    pose_distances,
    select_keyframes,
    windows_for_table,
)
from cnmprep.windows.io import (
    WINDOW_KEYS,
    Window,
    iter_window_records,
    read_windows,
    run_settings,
    settings_path,
    shard_fingerprints,
    window_lines,
    window_records,
    windows_output_state,
    write_windows,
)
from cnmprep.windows.tables import (
    FrameTable,
    FrameTableTask,
    frame_table_job,
    frame_valid_depth_fraction,
    read_frame_table,
)

__all__ = ["FILTERS", "KEYFRAME_DISTANCE", "REFERENCES", "SELECTIONS", "WINDOW_KEYS", "WINDOWS_FORMAT",
           "WINDOWS_FORMAT_VERSION", "empty_counters", "frame_table_job", "frame_valid_depth_fraction", "FrameTable",
           "FrameTableTask", "generate_windows", "iter_window_records", "pose_distances", "read_frame_table",
           "read_windows", "run_settings", "ScanWindows", "select_keyframes", "settings_path", "shard_fingerprints",
           "Window", "window_lines", "window_records", "WindowConfig", "windows_for_table", "windows_output_state",
           "WindowsSummary", "write_windows"]
