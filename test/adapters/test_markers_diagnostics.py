"""MarkerArray of correspondences and DiagnosticStatus helpers."""
import math

import numpy as np
import pytest

from msg_adapters import (
    INLIER_ID,
    OUTLIER_ID,
    SOURCE_KEYPOINTS_ID,
    TARGET_KEYPOINTS_ID,
    DiagnosticsError,
    MarkerError,
    correspondences_to_markers,
    format_value,
    level_to_byte,
    make_diagnostic_array,
    make_diagnostic_status,
    subsample_indices,
)

visualization_msgs = pytest.importorskip('visualization_msgs.msg')
diagnostic_msgs = pytest.importorskip('diagnostic_msgs.msg')
Marker = visualization_msgs.Marker
DiagnosticStatus = diagnostic_msgs.DiagnosticStatus


def pairs(count, seed=0, inlier_share=0.7):
    rng = np.random.default_rng(seed)
    source = rng.normal(size=(count, 3))
    target = source + rng.normal(scale=0.01, size=(count, 3))
    return source, target, rng.random(count) < inlier_share


def xyz(points):
    return np.array([[p.x, p.y, p.z] for p in points]).reshape(-1, 3)


def by_ns(array):
    return {m.ns: m for m in array.markers[1:]}


def test_structure_colors_namespaces_and_ids():
    source, target, inliers = pairs(20)
    array = correspondences_to_markers(source, target, inliers, 'map', 4.5)
    first = array.markers[0]
    assert first.action == Marker.DELETEALL
    markers = by_ns(array)
    assert list(markers) == ['vrhcf/inliers', 'vrhcf/outliers', 'vrhcf/source_keypoints',
                             'vrhcf/target_keypoints']
    ids = [m.id for m in array.markers[1:]]
    assert ids == [INLIER_ID, OUTLIER_ID, SOURCE_KEYPOINTS_ID, TARGET_KEYPOINTS_ID]
    assert len(set(ids)) == 4
    good, bad = markers['vrhcf/inliers'], markers['vrhcf/outliers']
    assert good.type == bad.type == Marker.LINE_LIST
    assert good.color.g > 0.5 and good.color.r < 0.5 and good.color.a == 1.0
    assert bad.color.r > 0.5 and bad.color.g < 0.5
    lines = xyz(good.points).reshape(-1, 2, 3)
    np.testing.assert_allclose(lines[:, 0], source[inliers])
    np.testing.assert_allclose(lines[:, 1], target[inliers])
    assert len(bad.points) == 2 * int((~inliers).sum())
    src, tgt = markers['vrhcf/source_keypoints'], markers['vrhcf/target_keypoints']
    assert src.type == tgt.type == Marker.SPHERE_LIST
    np.testing.assert_allclose(xyz(src.points), source)
    np.testing.assert_allclose(xyz(tgt.points), target)
    for m in array.markers:
        assert m.header.frame_id == 'map'
        assert (m.header.stamp.sec, m.header.stamp.nanosec) == (4, 500_000_000)
    assert len({id(m.header) for m in array.markers}) == len(array.markers)  # not shared
    for m in array.markers[1:]:
        assert m.action == Marker.ADD and m.pose.orientation.w == 1.0 and m.scale.x > 0


def test_subsampling_is_deterministic_and_bounded():
    source, target, inliers = pairs(2000, inlier_share=0.25)
    first = correspondences_to_markers(source, target, inliers, 'map', 0, max_lines=100)
    second = correspondences_to_markers(source, target, inliers, 'map', 0, max_lines=100)
    assert first == second
    markers = by_ns(first)
    drawn = len(markers['vrhcf/inliers'].points) + len(markers['vrhcf/outliers'].points)
    assert drawn == 2 * 100
    assert len(markers['vrhcf/source_keypoints'].points) == 100
    share = len(markers['vrhcf/inliers'].points) / drawn
    assert abs(share - inliers.mean()) < 0.1  # even spacing keeps the inlier share


def test_subsample_indices():
    np.testing.assert_array_equal(subsample_indices(5, 10), np.arange(5))
    idx = subsample_indices(1000, 7)
    assert len(idx) == 7 and idx[0] == 0 and idx[-1] == 999 and (np.diff(idx) > 0).all()
    assert len(subsample_indices(10, 0)) == 0


def test_non_finite_pairs_are_dropped_and_empty_markers_omitted():
    source, target, _ = pairs(4)
    source[1, 0] = np.nan
    target[2, 2] = np.inf
    array = correspondences_to_markers(source, target, np.ones(4, bool), 'map', 0)
    markers = by_ns(array)
    assert 'vrhcf/outliers' not in markers
    np.testing.assert_allclose(xyz(markers['vrhcf/source_keypoints'].points), source[[0, 3]])


def test_no_correspondences_gives_only_delete_all():
    array = correspondences_to_markers(np.zeros((0, 3)), np.zeros((0, 3)), None, 'map', 0)
    assert [m.action for m in array.markers] == [Marker.DELETEALL]


def test_mask_none_means_all_inliers_and_namespace_is_configurable():
    source, target, _ = pairs(3)
    array = correspondences_to_markers(source, target, None, 'map', 0, namespace='reg')
    assert list(by_ns(array)) == ['reg/inliers', 'reg/source_keypoints', 'reg/target_keypoints']


@pytest.mark.parametrize('kwargs, match', [
    (dict(source_xyz=np.zeros((3, 2))), 'source_xyz'),
    (dict(target_xyz=np.zeros((4, 3))), 'target_xyz'),
    (dict(inlier_mask=np.ones(3)), 'inlier_mask'),
    (dict(inlier_mask=np.ones(2, bool)), 'inlier_mask'),
    (dict(max_lines=-1), 'max_lines'),
    (dict(frame_id=''), 'frame_id'),
    (dict(line_width_m=0.0), 'line_width_m'),
    (dict(inlier_color=(0, 2, 0, 1)), 'inlier_color'),
])
def test_marker_input_rejection(kwargs, match):
    args = dict(source_xyz=np.zeros((3, 3)), target_xyz=np.ones((3, 3)),
                inlier_mask=np.ones(3, bool), frame_id='map', stamp=0.0)
    args.update(kwargs)
    with pytest.raises(MarkerError, match=match):
        correspondences_to_markers(**args)


# --- diagnostics -----------------------------------------------------------------------------

def test_status_key_values():
    status = make_diagnostic_status(
        'vrhcf: registration', 'warn', 'low fitness',
        {'fitness': 0.123456789, 'num_inliers': np.int64(42), 'converged': False,
         'rmse_m': math.nan, 'total_s': 1234567.0, 'frame': 'lidar', 'shape': (3, 4),
         'ratio': np.float32(0.5)}, hardware_id='kinect0')
    assert status.level == DiagnosticStatus.WARN
    assert (status.name, status.message, status.hardware_id) == (
        'vrhcf: registration', 'low fitness', 'kinect0')
    assert {kv.key: kv.value for kv in status.values} == {
        'fitness': '0.123457', 'num_inliers': '42', 'converged': 'False', 'rmse_m': 'nan',
        'total_s': '1.23457e+06', 'frame': 'lidar', 'shape': '[3, 4]', 'ratio': '0.5'}
    assert [kv.key for kv in status.values][:2] == ['fitness', 'num_inliers']


def test_float_format_is_configurable():
    status = make_diagnostic_status('n', 0, '', {'t': 1734567890.123456}, float_format='.3f')
    assert status.values[0].value == '1734567890.123'


@pytest.mark.parametrize('level, expected', [
    (0, DiagnosticStatus.OK), ('OK', DiagnosticStatus.OK), ('warning', DiagnosticStatus.WARN),
    (2, DiagnosticStatus.ERROR), ('Stale', DiagnosticStatus.STALE),
    (DiagnosticStatus.ERROR, DiagnosticStatus.ERROR)])
def test_levels(level, expected):
    assert level_to_byte(level) == expected


@pytest.mark.parametrize('level', [4, -1, 'fine', True, b'\x07', 1.0])
def test_rejects_bad_levels(level):
    with pytest.raises(DiagnosticsError, match='level'):
        make_diagnostic_status('n', level, '', {})


def test_rejects_bad_status_fields():
    with pytest.raises(DiagnosticsError, match='values'):
        make_diagnostic_status('n', 0, '', [('a', 1)])
    with pytest.raises(DiagnosticsError, match='name'):
        make_diagnostic_status(3, 0, '', {})


def test_diagnostic_array():
    statuses = [make_diagnostic_status('a', 0, 'ok', {}), make_diagnostic_status('b', 2, 'x', {})]
    array = make_diagnostic_array(statuses, 7.25)
    assert [s.name for s in array.status] == ['a', 'b']
    assert (array.header.stamp.sec, array.header.stamp.nanosec) == (7, 250_000_000)


def test_format_value():
    assert format_value(-math.inf) == '-inf'
    assert format_value(np.bool_(True)) == 'True'
    assert format_value(np.array([0.5, 2.0])) == '[0.5, 2]'
    assert format_value(None) == 'None'
