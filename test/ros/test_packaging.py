"""Packaging: package.xml (rosdep keys resolved for Jazzy's Ubuntu, declared imports), the ament
index under the venv prefix, and the installed product: a wheel and a non-symlink colcon install
carry every run-time file, register a real pair and start the node."""
import ast
import json
import os
from pathlib import Path
import re
import shutil
import signal
import site
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
import zipfile

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
import yaml

ROOT = Path(__file__).resolve().parents[2]
EXECUTABLES = ('register_node', 'make_bag', 'play_bag', 'vrhcf')

FIXTURES = ROOT / 'test' / 'fixtures'
# Verbatim excerpts of ros/rosdistro (sources and commits in their headers): the rosdep rules of
# the python3-* keys and the Jazzy distribution's repositories with the packages they release.
ROSDEP_RULES = yaml.safe_load((FIXTURES / 'rosdistro_rosdep_python.yaml').read_text())
JAZZY = yaml.safe_load((FIXTURES / 'rosdistro_jazzy_distribution.yaml').read_text())
JAZZY_ROS_PACKAGES = {package for name, repository in JAZZY['repositories'].items()
                      for package in repository['release'].get('packages', [name])}
# Keys of a platform's rule that name an installer rather than an OS release.
INSTALLER_KEYS = {'apt', 'pip', 'source', 'packages'}
# Top-level module imported -> the key that installs it (a ROS package's own name, except the
# tf2_ros Python module, which tf2_ros_py installs; tf2_ros is the C++ package).
IMPORT_KEYS = {
    **{name: name for name in JAZZY_ROS_PACKAGES},
    'numpy': 'python3-numpy', 'scipy': 'python3-scipy', 'yaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib', 'tqdm': 'python3-tqdm', 'torch': 'python3-torch',
    'open3d': 'python3-open3d-pip', 'rosbags': 'python3-rosbags-pip', 'psutil': 'python3-psutil',
    'hypothesis': 'python3-hypothesis', 'pytest': 'python3-pytest', 'tf2_ros': 'tf2_ros_py',
}
# Imported but without a rosdep key: package.xml's comment and the README give the pip step.
PIP_ONLY = {'safetensors', 'fpsample'}
# Imported only by optional features, documented as such in package.xml.
OPTIONAL = {'ray'}
OWN = {'vrhcf_core', 'msg_adapters', 'vrhcf_ros'}


def _declared(*tags):
    root = ET.parse(ROOT / 'package.xml').getroot()
    return [e.text.strip() for e in root if e.tag in tags]


def _third_party_imports(*folders):
    """{top-level module: [files]} of every import (function-local ones included), less the
    standard library, the project's packages and the test suite's own modules."""
    local = OWN | {path.stem for path in (ROOT / 'test').rglob('*.py')}
    found = {}
    for folder in folders:
        for path in sorted((ROOT / folder).rglob('*.py')):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    top = name.split('.')[0]
                    if top not in sys.stdlib_module_names and top not in local:
                        found.setdefault(top, []).append(str(path.relative_to(ROOT)))
    return found


def test_package_xml_is_format_3_ament_python_with_real_dependencies():
    root = ET.parse(ROOT / 'package.xml').getroot()
    assert root.get('format') == '3'
    assert root.findtext('name') == 'vrhcf_ros'
    assert root.find('export/build_type').text == 'ament_python'
    depends = {e.text for e in root if e.tag.endswith('depend')}
    for needed in ('rclpy', 'sensor_msgs', 'geometry_msgs', 'visualization_msgs',
                   'diagnostic_msgs', 'std_srvs', 'python3-numpy', 'python3-pytest'):
        assert needed in depends, needed
    maintainer = root.find('maintainer')
    assert '@' in maintainer.get('email') and '.' in maintainer.get('email').split('@')[1]


def _resolve(rule, os_name, release):
    """What rosdep installs for `rule` on `os_name` `release`, as rosdep reads rosdistro's rules:
    ('apt' | 'pip' | 'source', [packages]), or None where the rule gives nothing (no entry for
    the OS, a release that is null or missing without a '*' entry)."""
    entry = rule.get(os_name, rule.get('*'))
    if isinstance(entry, dict) and not INSTALLER_KEYS & set(entry):
        entry = entry[release] if release in entry else entry.get('*')
    if entry is None:
        return None
    if isinstance(entry, list):
        return 'apt', entry
    for installer in ('pip', 'apt', 'source'):
        if installer in entry:
            packages = entry[installer]
            return installer, packages['packages'] if isinstance(packages, dict) else packages
    return 'apt', entry['packages']


def _jazzy_ubuntu_release():
    (release,) = JAZZY['release_platforms']['ubuntu']
    return release


def test_rosdep_resolution_reads_rosdistro_rules_per_platform():
    noble = _jazzy_ubuntu_release()
    assert noble == 'noble'
    # Upstream's own rules: open3d has a Debian package from jammy on, but none on noble.
    assert _resolve(ROSDEP_RULES['python3-open3d'], 'ubuntu', 'jammy') == (
        'apt', ['python3-open3d'])
    assert _resolve(ROSDEP_RULES['python3-open3d'], 'ubuntu', noble) is None
    assert _resolve(ROSDEP_RULES['python3-open3d-pip'], 'ubuntu', noble) == ('pip', ['open3d'])
    assert _resolve(ROSDEP_RULES['python3-torch'], 'ubuntu', noble) == ('apt', ['python3-torch'])
    assert _resolve(ROSDEP_RULES['python3-torch'], 'ubuntu', 'focal') is None
    assert _resolve(ROSDEP_RULES['python3-numpy'], 'ubuntu', noble) == ('apt', ['python3-numpy'])
    assert _resolve(ROSDEP_RULES['python3-rosbags-pip'], 'fedora', noble) is None
    # Rule shapes the excerpt does not hold but rosdistro does.
    assert _resolve({'ubuntu': {'focal': ['a'], 'jammy': ['a']}}, 'ubuntu', noble) is None
    assert _resolve({'*': {'pip': {'packages': ['b']}}}, 'ubuntu', noble) == ('pip', ['b'])
    assert _resolve({'ubuntu': {'*': {'pip': ['c']}, noble: ['python3-c']}}, 'ubuntu',
                    noble) == ('apt', ['python3-c'])


def test_package_xml_keys_resolve_with_rosdep_on_jazzys_ubuntu():
    declared = _declared('depend', 'exec_depend', 'build_depend', 'build_export_depend',
                         'test_depend', 'buildtool_depend')
    assert len(declared) == len(set(declared)), 'a key is declared twice'
    release = _jazzy_ubuntu_release()
    unresolved = []
    for key in declared:
        if key in JAZZY_ROS_PACKAGES:
            continue
        if key not in ROSDEP_RULES:
            unresolved.append(f'{key}: neither a Jazzy package nor a rosdep key in '
                              f'{FIXTURES.name}/rosdistro_rosdep_python.yaml')
        elif _resolve(ROSDEP_RULES[key], 'ubuntu', release) is None:
            unresolved.append(f'{key}: no installer on ubuntu {release} '
                              f'({ROSDEP_RULES[key].get("ubuntu")})')
    assert not unresolved, 'rosdep cannot install:\n' + '\n'.join(unresolved)
    for key in ('python3-safetensors-pip', 'python3-fpsample-pip'):
        assert key not in declared  # no such keys in rosdistro


def test_every_imported_module_is_declared_or_documented():
    runtime = set(_declared('depend', 'exec_depend'))
    tests = runtime | set(_declared('test_depend'))
    comment = ' '.join(c for c in re.findall(r'<!--(.*?)-->', (ROOT / 'package.xml').read_text(),
                                                re.S))
    readme = (ROOT / 'README.md').read_text()
    for folders, keys in ((('vrhcf_core', 'msg_adapters', 'vrhcf_ros', 'launch'), runtime),
                          (('test',), tests)):
        for module, files in sorted(_third_party_imports(*folders).items()):
            if module in PIP_ONLY:
                assert re.search(rf'pip install [^\n]*\b{module}\b', comment), module
                assert re.search(rf'pip install [^\n]*\b{module}\b', readme), module
            elif module in OPTIONAL:
                assert module in comment, f'{module}: say in package.xml that it is optional'
            else:
                assert module in IMPORT_KEYS, f'{module} (imported by {files[:3]}) has no key'
                assert IMPORT_KEYS[module] in keys, (
                    f'{module} (imported by {files[:3]}) needs {IMPORT_KEYS[module]} declared')


def test_layout_from_the_product_card():
    for path in ('vrhcf_ros', 'vrhcf_core', 'msg_adapters', 'test', 'package.xml', 'setup.py',
                 'setup.cfg', 'resource/vrhcf_ros', 'config', 'launch', 'rviz'):
        assert (ROOT / path).exists(), path


def test_ament_index_finds_the_package_and_its_executables():
    from ament_index_python.packages import get_package_prefix

    prefix = Path(get_package_prefix('vrhcf_ros'))
    for name in EXECUTABLES:
        exe = prefix / 'lib' / 'vrhcf_ros' / name
        assert exe.is_file() and os.access(exe, os.X_OK), exe
    assert (prefix / 'share' / 'vrhcf_ros' / 'package.xml').is_file()


def test_launcher_in_lib_runs_the_console_script():
    from ament_index_python.packages import get_package_prefix

    exe = Path(get_package_prefix('vrhcf_ros')) / 'lib' / 'vrhcf_ros' / 'vrhcf'
    proc = subprocess.run([str(exe), '--help'], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and 'register' in proc.stdout


# The installed product is the tested product: a wheel and a non-symlink colcon install, built
# from a copy of this tree, carry every file the code reads, and register a real pair.
PACKAGES = ('vrhcf_core', 'msg_adapters', 'vrhcf_ros')
SHARE_FOLDERS = ('config', 'launch', 'rviz')
NODE_READY_LIMIT_S = 90.0
NOT_SOURCE = shutil.ignore_patterns('.venv', '.git', 'build', 'install', 'log', '__pycache__',
                                    '*.pyc', '*.egg-info', 'demo', 'bench')
# Run with the installed copy only: python -S leaves out the venv's .pth files (among them the
# editable install's finder, which maps the packages to this repository), PYTHONPATH lists the
# install tree first and then the dependencies. The pair is the real one test_ros_real_pair.py
# uses (PCL's office1 Kinect frame, degraded into two variants, partial overlap, known T).
REGISTER_REAL_PAIR = """
import json, sys
import numpy as np
import msg_adapters, vrhcf_core, vrhcf_ros
from vrhcf_core import Registrar, RegistrationConfig
from vrhcf_core.eval.scans import make_scan_pair
from vrhcf_core.preprocess import voxel_downsample

with np.load(sys.argv[1]) as data:
    name = next(n for n in data.files if n.startswith('office') and n.endswith('_xyz'))
    xyz = data[name].reshape(-1, 3)
scan = voxel_downsample(xyz[np.all(np.isfinite(xyz), axis=1)].astype(np.float64), 0.01)
pair = make_scan_pair(scan, name='office1', variant='density', index=0, seed=3,
                      overlap=(0.3, 0.7))
result = Registrar(RegistrationConfig.preset('fast'), device='cpu').register(pair.source,
                                                                              pair.target)
print(json.dumps({
    'files': [m.__file__ for m in (vrhcf_core, msg_adapters, vrhcf_ros)], 'sys_path': sys.path,
    'converged': bool(result.converged), 'T': result.transformation.tolist(),
    'T_gt': pair.T_target_source.tolist()}))
"""


def _office_pair():
    """The REGISTER_REAL_PAIR pair in this process: (source, target, T_target_source)."""
    from vrhcf_core.eval.scans import make_scan_pair
    from vrhcf_core.preprocess import voxel_downsample

    with np.load(ROOT / 'test' / 'fixtures' / 'kinect_frames.npz') as data:
        name = next(n for n in data.files if n.startswith('office') and n.endswith('_xyz'))
        xyz = data[name].reshape(-1, 3)
    scan = voxel_downsample(xyz[np.all(np.isfinite(xyz), axis=1)].astype(np.float64), 0.01)
    pair = make_scan_pair(scan, name='office1', variant='density', index=0, seed=3,
                          overlap=(0.3, 0.7))
    return pair.source, pair.target, pair.T_target_source


def _colcon():
    colcon = shutil.which('colcon', path=str(Path(sys.executable).parent))
    assert colcon, 'colcon-common-extensions comes with the test extra'
    return colcon


def _run(command, **kwargs):
    proc = subprocess.run(command, capture_output=True, text=True, timeout=300, **kwargs)
    assert proc.returncode == 0, f'{command}:\n{proc.stdout}\n{proc.stderr}'
    return proc


def site_packages():
    """The interpreter's own site-packages (the dependencies: numpy, torch, open3d, rclpy)."""
    return [path for path in site.getsitepackages() if Path(path).is_dir()]


@pytest.fixture(scope='module')
def installs(tmp_path_factory):
    """{'wheel': ..., 'colcon': ...}: the source copy, the installed files (relative paths) and
    the install's site-packages of each, built as a user builds them (no symlinks, offline)."""
    base = tmp_path_factory.mktemp('installs')
    shutil.copytree(ROOT, base / 'src' / 'vrhcf_ros', ignore=NOT_SOURCE)
    _run([_colcon(), 'build', '--base-paths', 'src', '--build-base', 'build',
          '--install-base', 'install'], cwd=base)
    prefix = base / 'install' / 'vrhcf_ros'
    (site_dir,) = prefix.glob('lib/python*/site-packages')
    # The wheel from a second copy: pip builds in the source tree.
    shutil.copytree(ROOT, base / 'wheel_src', ignore=NOT_SOURCE)
    _run([sys.executable, '-m', 'pip', 'wheel', '--no-deps', '--no-build-isolation',
          '--no-index', '--disable-pip-version-check', '-q', '-w', str(base / 'dist'),
          str(base / 'wheel_src')])
    (wheel,) = (base / 'dist').glob('vrhcf_ros-*.whl')
    _run([sys.executable, '-m', 'pip', 'install', '--no-deps', '--no-index',
          '--disable-pip-version-check', '-q', '--target', str(base / 'wheel_site'),
          str(wheel)])
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
    record = next(name for name in names if name.endswith('.dist-info/RECORD'))
    data = record.replace('.dist-info/RECORD', '.data/data/')  # data_files, prefix-relative
    return {
        'colcon': {'source': base / 'src' / 'vrhcf_ros', 'site': site_dir, 'prefix': prefix,
                   'package_files': {p.relative_to(site_dir).as_posix()
                                     for p in site_dir.rglob('*') if p.is_file()},
                   'prefix_files': {p.relative_to(prefix).as_posix()
                                    for p in prefix.rglob('*') if p.is_file()}},
        'wheel': {'source': base / 'wheel_src', 'site': base / 'wheel_site',
                  'package_files': set(names),
                  'prefix_files': {n[len(data):] for n in names if n.startswith(data)}},
    }


def _runtime_files(source):
    """(files under site-packages, files under the prefix) that an install of `source` needs:
    every file of the three packages (code, weights, confidence models, model card), the share/
    files (package.xml, ament index marker, config, launch, rviz) and the lib/ executables."""
    package_files = {p.relative_to(source).as_posix() for package in PACKAGES
                     for p in (source / package).rglob('*') if p.is_file()}
    prefix_files = {'share/ament_index/resource_index/packages/vrhcf_ros',
                    'share/vrhcf_ros/package.xml',
                    *(f'lib/vrhcf_ros/{name}' for name in EXECUTABLES),
                    *(f'share/vrhcf_ros/{folder}/{p.name}' for folder in SHARE_FOLDERS
                      for p in (source / folder).iterdir() if p.is_file())}
    return package_files, prefix_files


def test_runtime_files_cover_what_the_code_reads():
    """The files the code opens relative to its own package (the shipped weights and confidence
    model of each preset, as the registrar looks them up) are among the package files."""
    import vrhcf_core
    from vrhcf_core import RegistrationConfig
    from vrhcf_core.scoring import confidence_model_path
    from vrhcf_core.weights import shipped_weights_path

    packages_parent = Path(vrhcf_core.__file__).resolve().parents[1]
    package_files, _ = _runtime_files(ROOT)
    read = set()
    for name in RegistrationConfig.preset_names():
        config = RegistrationConfig.preset(name)
        preset = config.weights_preset or name
        candidates = [confidence_model_path(name), confidence_model_path(preset)]
        if config.descriptor.kind == 'network':
            candidates.append(shipped_weights_path(preset))
        read |= {p.resolve().relative_to(packages_parent).as_posix()
                 for p in candidates if p.is_file()}
    assert {'vrhcf_core/weights/fast.safetensors', 'vrhcf_core/weights/fast_confidence.json',
            'vrhcf_core/weights/outdoor_confidence.json'} <= read
    assert read <= package_files


@pytest.mark.parametrize('kind', ['wheel', 'colcon'])
def test_install_carries_every_runtime_file(installs, kind):
    install = installs[kind]
    package_files, prefix_files = _runtime_files(install['source'])
    missing = sorted(package_files - install['package_files'])
    missing += sorted(prefix_files - install['prefix_files'])
    assert not missing, f'the {kind} install lacks: {missing}'


def test_colcon_builds_an_ament_python_package(installs):
    listed = _run([_colcon(), 'list', '--base-paths', str(ROOT)])
    assert '(ros.ament_python)' in listed.stdout, listed.stdout + listed.stderr
    prefix = installs['colcon']['prefix']
    for name in EXECUTABLES:
        exe = prefix / 'lib' / 'vrhcf_ros' / name
        assert exe.is_file() and os.access(exe, os.X_OK), name
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'vrhcf_ros'
            ).is_file()


@pytest.mark.slow
@pytest.mark.parametrize('kind', ['wheel', 'colcon'])
def test_installed_copy_registers_a_real_pair(installs, kind, tmp_path):
    site_dir = installs[kind]['site']
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site_dir), *site_packages()]))
    proc = _run([sys.executable, '-S', '-c', REGISTER_REAL_PAIR,
                 str(FIXTURES / 'kinect_frames.npz')], cwd=tmp_path, env=env)
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    for module_file in report['files']:
        assert Path(module_file).is_relative_to(site_dir), (module_file, site_dir)
    assert str(ROOT) not in {str(Path(entry or tmp_path).resolve())
                             for entry in report['sys_path']}
    assert report['converged'], proc.stderr  # e.g. "no confidence model for preset 'fast'"
    T, T_gt = np.array(report['T']), np.array(report['T_gt'])
    rotation = Rotation.from_matrix(T[:3, :3].T @ T_gt[:3, :3]).magnitude()
    assert np.degrees(rotation) < 5.0 and np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) < 0.1


@pytest.mark.ros
def _colcon_env(colcon) -> dict:
    """What install/setup.bash would set: the package's site-packages and prefix first."""
    prefix = colcon['prefix']
    return dict(os.environ, PYTHONPATH=os.pathsep.join(
                    [str(colcon['site']), os.environ.get('PYTHONPATH', '')]).rstrip(os.pathsep),
                AMENT_PREFIX_PATH=os.pathsep.join(
                    [str(prefix), os.environ.get('AMENT_PREFIX_PATH', '')]).rstrip(os.pathsep),
                ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')


def test_colcon_installed_register_node_starts(installs, tmp_path):
    colcon = installs['colcon']
    prefix = colcon['prefix']
    env = _colcon_env(colcon)
    probe = _run([sys.executable, '-c', 'import vrhcf_ros.register_node as m; print(m.__file__)'],
                 cwd=tmp_path, env=env)
    assert Path(probe.stdout.strip()).is_relative_to(colcon['site']), probe.stdout
    defaults = prefix / 'share' / 'vrhcf_ros' / 'config' / 'register_node.yaml'
    node = subprocess.Popen(
        [str(prefix / 'lib' / 'vrhcf_ros' / 'register_node'), '--ros-args', '--params-file',
         str(defaults), '-p', 'mode:=on_demand', '-p', 'warmup:=false'],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []

    def read():
        for line in node.stdout:
            lines.append(line)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + NODE_READY_LIMIT_S
        while not any('ready:' in line for line in lines) and node.poll() is None:
            assert time.monotonic() < deadline, ''.join(lines)
            time.sleep(0.1)  # polling for the ready line, with a deadline
        node.send_signal(signal.SIGINT)
        status = node.wait(30)
        reader.join(5)
    finally:
        if node.poll() is None:
            node.kill()
            node.wait()
    output = ''.join(lines)
    assert 'ready: preset=' in output, output
    assert status == 0 and 'Traceback' not in output, output


@pytest.mark.skipif(not (ROOT / 'vrhcf_core' / 'weights' / 'fast.safetensors').is_file(),
                    reason='needs the shipped fast weights')
def test_colcon_installed_node_publishes_a_correct_transform_on_a_real_pair(installs, tmp_path):
    """The installed node (its own copy of the weights and the confidence model) accepts the
    real office1 pair an outside client publishes, and its transform is right."""
    from geometry_msgs.msg import TransformStamped
    from ros_support import LATCHED, SOURCE_FRAME, TARGET_FRAME, Peer, cloud_msg, stamp_now
    from sensor_msgs.msg import PointCloud2

    from msg_adapters import transform_to_matrix

    source, target, T_gt = _office_pair()
    colcon = installs['colcon']
    prefix = colcon['prefix']
    defaults = prefix / 'share' / 'vrhcf_ros' / 'config' / 'register_node.yaml'
    node = subprocess.Popen(
        [str(prefix / 'lib' / 'vrhcf_ros' / 'register_node'), '--ros-args', '--params-file',
         str(defaults), '-p', 'warmup:=false'],
        cwd=tmp_path, env=_colcon_env(colcon), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(node.stdout), daemon=True)
    reader.start()
    peer = Peer()
    try:
        transforms = peer.collect(TransformStamped, '/vrhcf_register/transform', LATCHED)
        source_pub = peer.publisher(PointCloud2, 'source/points')
        target_pub = peer.publisher(PointCloud2, 'target/points')
        assert peer.wait_for(lambda: any('ready:' in line for line in lines)
                             or node.poll() is not None, NODE_READY_LIMIT_S), ''.join(lines)
        assert node.poll() is None, ''.join(lines)
        assert peer.wait_for_subscribers(source_pub) and peer.wait_for_subscribers(target_pub)
        # best effort: a pair sent before the node's readers matched may be lost; send again
        # (each send is a new stamp) until a transform comes back
        deadline = time.monotonic() + 120.0
        while not transforms and time.monotonic() < deadline and node.poll() is None:
            stamp = stamp_now(peer.node)
            source_pub.publish(cloud_msg(source, SOURCE_FRAME, stamp))
            target_pub.publish(cloud_msg(target, TARGET_FRAME, stamp))
            peer.wait_for(lambda: bool(transforms), 20.0)
        assert transforms, ''.join(lines)
        msg = transforms[-1]
        assert (msg.header.frame_id, msg.child_frame_id) == (TARGET_FRAME, SOURCE_FRAME)
        T = transform_to_matrix(msg)
        rotation = Rotation.from_matrix(T[:3, :3] @ T_gt[:3, :3].T).magnitude()
        assert np.degrees(rotation) < 5.0 and np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) < 0.1
    finally:
        peer.close()
        node.send_signal(signal.SIGINT)
        try:
            node.wait(30)
        except subprocess.TimeoutExpired:
            node.kill()
            node.wait()
