"""tf done right, without ROS: stating the result in the robot's frames, never a second parent.

The fake buffer holds a URDF-like tree: robot_state_publisher's base_link -> lidar_link and a
camera driver's camera_link -> camera_depth_frame -> camera_depth_optical_frame, with
camera_link not yet attached (the extrinsic to calibrate is lidar_link -> camera_link).
"""
import numpy as np
import pytest
from ros_support import FakeTfTree, RecordingTfSink, make_T

from vrhcf_ros.tf_tree import (
    Frames,
    TfError,
    TfOutput,
    check_edge,
    lookup_measured,
    measured_from_stated,
    parents_from_yaml,
    state_in_frames,
)

T_BASE_LIDAR = make_T([0.0, 0.0, 0.1], [0.3, 0.0, 0.5])
T_CAMLINK_DEPTH = make_T([0.0, 0.0, 0.0], [0.0, 0.02, 0.0])
T_DEPTH_OPTICAL = make_T([-1.2091996, 1.2091996, -1.2091996], [0.0, 0.0, 0.0])  # z forward
T_LIDAR_CAMLINK = make_T([0.02, -0.05, 0.3], [0.15, -0.05, 0.1])  # the truth to calibrate
LIDAR, OPTICAL = 'lidar_link', 'camera_depth_optical_frame'


def robot_tree():
    return FakeTfTree({
        'lidar_link': ('base_link', T_BASE_LIDAR),
        'camera_depth_frame': ('camera_link', T_CAMLINK_DEPTH),
        OPTICAL: ('camera_depth_frame', T_DEPTH_OPTICAL),
    })


def measured():
    """What the registration sees: T_lidar_optical."""
    return T_LIDAR_CAMLINK @ T_CAMLINK_DEPTH @ T_DEPTH_OPTICAL


def test_parents_from_tf2_yaml():
    text = ('lidar_link: {parent: base_link, broadcaster: default_authority, rate: 10000.0}\n'
            'camera_link: {parent: base_link, broadcaster: default_authority}\n')
    assert parents_from_yaml(text) == {'lidar_link': 'base_link', 'camera_link': 'base_link'}
    assert parents_from_yaml('[]') == {} and parents_from_yaml('') == {}


def test_state_in_frames_composes_the_fixed_chains():
    tree = robot_tree()
    frames = Frames.resolve(LIDAR, OPTICAL, parent_frame='lidar_link', child_frame='camera_link')
    T = state_in_frames(measured(), tree, frames)
    assert np.allclose(T, T_LIDAR_CAMLINK, atol=1e-12)
    assert np.allclose(measured_from_stated(T, tree, frames), measured(), atol=1e-12)
    # Stated in base_link: the LiDAR's mounting is composed on the parent side.
    frames = Frames.resolve(LIDAR, OPTICAL, parent_frame='base_link', child_frame='camera_link')
    assert np.allclose(state_in_frames(measured(), tree, frames),
                       T_BASE_LIDAR @ T_LIDAR_CAMLINK, atol=1e-12)
    # Defaults: the clouds' own frames, no lookup at all (works without a tf buffer).
    frames = Frames.resolve(LIDAR, OPTICAL, parent_frame='', child_frame='')
    assert (frames.parent, frames.child) == (LIDAR, OPTICAL)
    assert np.allclose(state_in_frames(measured(), None, frames), measured())


def test_state_in_frames_needs_the_chains():
    frames = Frames.resolve(LIDAR, OPTICAL, parent_frame='lidar_link', child_frame='camera_link')
    with pytest.raises(TfError, match='no tf buffer'):
        state_in_frames(measured(), None, frames)
    tree = robot_tree()
    frames = Frames.resolve(LIDAR, OPTICAL, parent_frame='odom', child_frame='camera_link')
    with pytest.raises(TfError, match='not connected'):
        state_in_frames(measured(), tree, frames)
    # A chain through our own edge would compute the result from itself.
    tree.set_edge('lidar_link', 'camera_link', T_LIDAR_CAMLINK)
    frames = Frames.resolve(LIDAR, OPTICAL, parent_frame='lidar_link', child_frame='base_link')
    with pytest.raises(TfError):
        state_in_frames(measured(), tree, frames, owned=[('lidar_link', 'camera_link')])


def test_check_edge_never_allows_a_second_parent_or_a_loop():
    parents = robot_tree().parents()
    check_edge(parents, 'lidar_link', 'camera_link')  # camera_link has no parent: fine
    with pytest.raises(TfError, match='second parent') as caught:
        check_edge(parents, 'lidar_link', OPTICAL)  # the old behaviour
    assert 'camera_depth_frame' in str(caught.value) and '_vrhcf' in str(caught.value)
    with pytest.raises(TfError, match='second parent'):
        check_edge(parents, 'lidar_link', 'camera_depth_frame')
    with pytest.raises(TfError, match='loop'):
        check_edge(parents, OPTICAL, 'camera_link')  # camera_link is above the optical frame
    with pytest.raises(TfError, match='both'):
        check_edge(parents, 'a', 'a')
    # Our own edge may be re-sent; the same edge from someone else may not.
    parents['camera_link'] = 'lidar_link'
    check_edge(parents, 'lidar_link', 'camera_link', owned=[('lidar_link', 'camera_link')])
    with pytest.raises(TfError, match='second parent'):
        check_edge(parents, 'lidar_link', 'camera_link')


def test_tf_output_refuses_and_records_without_a_second_parent():
    tree = robot_tree()
    sink = RecordingTfSink(tree)
    output = TfOutput(tree, sink)
    assert output.available == ''
    with pytest.raises(TfError, match='second parent'):
        output.send(measured(), LIDAR, OPTICAL, 1, static=True)
    assert not sink.sent
    for stamp in (1, 2):
        output.send(T_LIDAR_CAMLINK, LIDAR, 'camera_link', stamp, static=True)
    assert [s[:2] for s in sink.sent] == [(LIDAR, 'camera_link')] * 2
    assert output.owned == [(LIDAR, 'camera_link')] and not output.conflicts()
    tree.set_edge('base_link', 'camera_link', np.eye(4))  # someone else takes the frame
    assert 'camera_link now has the parent base_link' in output.conflicts()[0]
    with pytest.raises(TfError):
        output.send(T_LIDAR_CAMLINK, LIDAR, 'camera_link', 3, static=True)
    assert not sink.violations


def test_tf_output_unavailable_without_tree_or_sink():
    assert 'tf2_msgs' in TfOutput(robot_tree(), None).available
    output = TfOutput(None, RecordingTfSink(FakeTfTree()))
    assert 'tf2_ros' in output.available
    with pytest.raises(TfError, match='tf2_ros'):
        output.send(np.eye(4), 'a', 'b', 1, static=True)


def test_lookup_measured_is_the_nominal_prior():
    tree = robot_tree()
    assert lookup_measured(tree, LIDAR, OPTICAL) is None  # the camera is not attached yet
    tree.set_edge('base_link', 'camera_link', np.linalg.inv(T_BASE_LIDAR) @ np.eye(4))
    nominal = lookup_measured(tree, LIDAR, OPTICAL)
    assert nominal is not None
    assert np.allclose(nominal, np.linalg.inv(T_BASE_LIDAR) @ np.linalg.inv(T_BASE_LIDAR)
                       @ T_CAMLINK_DEPTH @ T_DEPTH_OPTICAL)
    # An edge of our own never counts as a prior.
    assert lookup_measured(tree, LIDAR, OPTICAL, owned=[('base_link', 'camera_link')]) is None
