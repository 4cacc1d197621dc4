"""Packaging: package.xml, the ament index under the venv prefix, and a real colcon build."""
import os
from pathlib import Path
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

ROOT = Path(__file__).resolve().parents[2]
EXECUTABLES = ('register_node', 'make_bag', 'play_bag', 'vrhcf')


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


def test_colcon_builds_an_ament_python_package(tmp_path):
    colcon = shutil.which('colcon', path=str(Path(sys.executable).parent))
    assert colcon, 'colcon-common-extensions comes with the test extra'
    listed = subprocess.run([colcon, 'list', '--base-paths', str(ROOT)], capture_output=True,
                            text=True, timeout=120)
    assert '(ros.ament_python)' in listed.stdout, listed.stdout + listed.stderr
    src = tmp_path / 'src' / 'vrhcf_ros'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns('.venv', '.git', 'build', 'install',
                                                              'log', '__pycache__', '*.egg-info',
                                                              'demo', 'bench'))
    proc = subprocess.run([colcon, 'build', '--base-paths', 'src', '--build-base', 'build',
                           '--install-base', 'install'], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    install = tmp_path / 'install' / 'vrhcf_ros'
    for name in EXECUTABLES:
        assert (install / 'lib' / 'vrhcf_ros' / name).is_file(), name
    index = install / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'vrhcf_ros'
    assert index.is_file()
