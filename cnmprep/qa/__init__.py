"""Visual QA of shards: panels with documented colour mappings, per-scan statistics, a static HTML report."""

from cnmprep.qa.colors import normals_to_rgb, overlay_planes, plane_palette, scalar_to_rgb
from cnmprep.qa.panels import frame_metrics, frame_panel, frame_point_cloud
from cnmprep.qa.report import QaConfig, build_report, build_scan_report

__all__ = ["QaConfig", "build_report", "build_scan_report", "frame_metrics", "frame_panel", "frame_point_cloud",
           "normals_to_rgb", "overlay_planes", "plane_palette", "scalar_to_rgb"]
