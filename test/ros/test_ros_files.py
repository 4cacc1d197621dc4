"""The shipped defaults file, RViz config and launch file agree with the node's parameters."""
import ast
from pathlib import Path

import yaml

from vrhcf_ros import params as node_params

ROOT = Path(__file__).resolve().parents[2]


def flatten(tree, prefix=''):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from flatten(value, f'{prefix}{key}.')
        else:
            yield f'{prefix}{key}', value


def declared_names():
    names = {spec.name for spec in node_params.GENERAL_SPECS}
    for side in node_params.SIDES:
        names.update(f'{side}.{name}' for name in node_params.PREPROCESS_FIELDS)
    return names


def test_defaults_file_names_declared_parameters():
    document = yaml.safe_load((ROOT / 'config' / 'register_node.yaml').read_text())
    values = dict(flatten(document['/**']['ros__parameters']))
    unknown = set(values) - declared_names()
    assert not unknown, unknown
    general = {spec.name: spec for spec in node_params.GENERAL_SPECS}
    for name, value in values.items():
        spec = general.get(name)
        if spec is not None:
            assert type(value) is type(spec.default), (name, value, spec.default)
            if spec.choices:
                assert value in spec.choices
    assert node_params.validate(values) is None


def test_rviz_config_shows_clouds_markers_and_tf():
    document = yaml.safe_load((ROOT / 'rviz' / 'vrhcf.rviz').read_text())
    displays = document['Visualization Manager']['Displays']
    classes = {d['Class'] for d in displays}
    assert {'rviz_default_plugins/PointCloud2', 'rviz_default_plugins/MarkerArray',
            'rviz_default_plugins/TF'} <= classes
    topics = {d['Topic']['Value'] for d in displays if 'Topic' in d}
    assert {'/vrhcf_register/correspondences', '/vrhcf_register/aligned_points',
            '/vrhcf_register/calibration'} <= topics


def test_launch_file_parses_and_sets_declared_parameters():
    tree = ast.parse((ROOT / 'launch' / 'register.launch.py').read_text())
    functions = {node.name for node in ast.walk(tree) if isinstance(node, ast.FunctionDef)}
    assert 'generate_launch_description' in functions
    keys = {node.value for node in ast.walk(tree)
            if isinstance(node, ast.Dict) for node in node.keys
            if isinstance(node, ast.Constant)}
    assert keys - {'use_sim_time'} <= declared_names()
