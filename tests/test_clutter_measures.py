"""The plane measures of issue 11 on a cluttered synthetic room at 640x480 with Kinect-like noise and holes, in
both plane scopes, on a held-out seed (203: never used while tuning the scan planes, which used seed 1;
the README's figures come from seeds 200-209 with ``benchmarks/bench_scan_planes.py``).

Pinned here: what the scan scope reaches (no curved frame over 5 %, no merge across 60 deg, ids consistent,
CNM within 0.5 deg) and that it beats the frame scope; the IoU and recall targets of the issue (0.92, 0.95)
are not reached yet (see the README), so their current level is pinned instead.
"""

from __future__ import annotations

import pytest

from cnmprep.cnm import CnmConfig
from cnmprep.qa.plane_measures import measure_build_cnm
from cnmprep.synth import SynthConfig

SEED = 203


@pytest.fixture(scope="module")
def measures(tmp_path_factory):
    config = SynthConfig(seed=SEED, num_frames=12, clutter=True, step_scale=4.0)
    tmp = tmp_path_factory.mktemp("clutter")
    return {scope: measure_build_cnm(config, CnmConfig(plane_scope=scope), tmp) for scope in ("frame", "scan")}


def test_scan_scope_meets_the_curved_merge_id_and_cnm_targets(measures):
    scan = measures["scan"]
    assert scan["frames"] == 12 and scan["gt_planes"] >= 40
    assert scan["curved_planar_max"] <= 0.05
    assert scan["crossing_merges"] == 0
    assert scan["id_consistency"] >= 0.97
    assert scan["cnm_deg"] <= 0.5
    assert scan["normal_err_median_deg"] <= 0.5


def test_scan_scope_beats_frame_scope(measures):
    frame, scan = measures["frame"], measures["scan"]
    assert scan["id_consistency"] > frame["id_consistency"] + 0.2
    assert scan["mean_iou"] >= frame["mean_iou"] - 0.01
    assert scan["cnm_deg"] <= frame["cnm_deg"] + 0.05  # both well within the 0.5 deg target on this seed
    assert frame["crossing_merges"] == 0
    # the targets are 0.92 and 0.95; this is the level reached today
    assert scan["mean_iou"] >= 0.8 and scan["recall"] >= 0.85


def test_thin_planes_are_where_the_iou_is_lost(measures):
    """By the GT planes' width (area / bounding-box diagonal at 640x480): the thin ones (10-20 px: legs, rims, board
    edges) are labelled worst in both scopes, and the scan scope labels them better (this seed today: 0.75 against
    0.68, wide planes 0.92 and 0.93)."""
    frame, scan = measures["frame"], measures["scan"]
    for m in (frame, scan):
        assert 0 <= m["iou_thin"] < m["iou_wide"] <= 1 and 0 < m["deficit_thin_share"] < 1
    assert scan["iou_thin"] >= frame["iou_thin"] + 0.03


@pytest.fixture(scope="module")
def real_noise_measures(tmp_path_factory):
    from cnmprep.synth.sequence import CORRELATED_KINECT_NOISE

    config = SynthConfig(seed=SEED, num_frames=12, clutter=True, step_scale=4.0, **CORRELATED_KINECT_NOISE)
    tmp = tmp_path_factory.mktemp("clutter_real_noise")
    return {scope: measure_build_cnm(config, CnmConfig(plane_scope=scope), tmp) for scope in ("frame", "scan")}


def test_scan_scope_keeps_its_lead_under_a_real_sensors_noise(real_noise_measures):
    """The same room with the noise of real Kinect frames (correlated over pixels, 1.8x stronger): the scan scope
    still beats the frame scope on every measure (this seed today: IoU 0.887 against 0.835, recall 0.985 against
    0.838, ids 1.0 against 0.64, CNM 0.49 against 0.91 deg)."""
    frame, scan = real_noise_measures["frame"], real_noise_measures["scan"]
    assert scan["mean_iou"] >= frame["mean_iou"] + 0.02 and scan["recall"] >= frame["recall"] + 0.05
    assert scan["id_consistency"] >= 0.97 and scan["id_consistency"] > frame["id_consistency"] + 0.2
    assert scan["cnm_deg"] <= 0.75 * frame["cnm_deg"]
    assert scan["crossing_merges"] == 0 and scan["curved_planar_max"] <= 0.05
    assert scan["mean_iou"] >= 0.85 and scan["recall"] >= 0.95  # the level reached today


def test_one_face_left_as_two_scan_planes_is_joined(tmp_path):
    """Validation seed 12: a box face that the search and the association leave as two touching scan planes, 0.4 and
    7.9 deg off its normal, each rendering under the cleaning's 500 px (best IoU 0.002 over its 10 frames). The
    consistent merge (``ScanPlaneConfig.merge_consistent_deg``) joins them: the seed's mean IoU 0.849 -> 0.878, the
    normal error unchanged (0.208 -> 0.213 deg)."""
    from cnmprep.geometry.planes.scan import ScanPlaneConfig

    config = SynthConfig(seed=12, num_frames=24, clutter=True, step_scale=4.0)
    on, off = (measure_build_cnm(config, CnmConfig(plane_scope="scan", scan_planes=ScanPlaneConfig(
        merge_consistent_deg=deg)), tmp_path / str(deg)) for deg in (20.0, 0.0))
    assert on["mean_iou"] >= off["mean_iou"] + 0.02
    assert on["recall"] >= off["recall"] + 0.02
    assert on["normal_err_mean_deg"] <= off["normal_err_mean_deg"] + 0.02
    assert on["scan_planes"] < off["scan_planes"]
    assert on["curved_planar_max"] <= off["curved_planar_max"] + 0.005


def test_two_strips_a_step_apart_are_cut_into_two_scan_planes(tmp_path):
    """Validation seed 27: a shelf board's front edge and a side panel's front 2 cm behind it, found by the search
    as one plane through both, turned 4.6 deg by the step. The cut across the plane (``ScanPlaneConfig.split_step_f``)
    makes them two planes: the seed's scan plane normal error 0.418 -> 0.230 deg, its mean IoU 0.840 -> 0.861."""
    from cnmprep.geometry.planes.scan import ScanPlaneConfig

    config = SynthConfig(seed=27, num_frames=24, clutter=True, step_scale=4.0)
    on, off = (measure_build_cnm(config, CnmConfig(plane_scope="scan", scan_planes=ScanPlaneConfig(
        split_step_f=f)), tmp_path / str(f)) for f in (ScanPlaneConfig().split_step_f, 0.0))
    assert ScanPlaneConfig().split_step_f > 0
    assert on["normal_err_mean_deg"] <= off["normal_err_mean_deg"] - 0.1
    assert on["mean_iou"] >= off["mean_iou"] + 0.01
    assert on["scan_planes"] > off["scan_planes"]
    assert on["curved_planar_max"] <= off["curved_planar_max"] + 0.005


def test_tilted_pieces_are_measured_and_the_search_snap_takes_a_propped_slab_level(tmp_path):
    """Validation seed 22 with the tilted pieces (``SynthConfig(tilted=True)``): three GT planes 1-45 deg off upright
    and level are matched, a slanted panel (17 deg), a leaning board (5.6 deg) and a slab propped 4.7 deg. The panel
    and the board keep their tilt (0.01 and 1.0 deg off); the slab, found by the multi-view search, fits 1.5 deg off
    and its snap (``search_snap_deg`` 12 within ``search_snap_chi2`` 15) takes it level, 4.4 deg off: the level reached
    today. With the search's limit at the others' 6.6 it keeps its tilt (1.5 deg), which costs the upright rooms more
    than it gives (docs/scan_planes.md)."""
    from cnmprep.geometry.planes.scan import ScanPlaneConfig

    config = SynthConfig(seed=22, num_frames=24, clutter=True, step_scale=4.0, tilted=True)
    wide, narrow = (measure_build_cnm(config, CnmConfig(plane_scope="scan", scan_planes=ScanPlaneConfig(
        search_snap_chi2=chi2)), tmp_path / str(chi2)) for chi2 in (ScanPlaneConfig().search_snap_chi2, 6.6))
    assert wide["tilted_planes"] >= 3 and narrow["tilted_planes"] == wide["tilted_planes"]
    assert 3.0 <= wide["normal_err_tilted_max_deg"] <= 5.0 and wide["normal_err_tilted_mean_deg"] <= 2.0
    assert narrow["normal_err_tilted_max_deg"] <= 2.0
    assert narrow["mean_iou"] == pytest.approx(wide["mean_iou"], abs=0.002)
