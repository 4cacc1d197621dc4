"""`vrhcf register`: contracted JSON fields, plots, exit codes and one-line errors."""
import json
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from vrhcf_core.cli import main
from vrhcf_core.io import CloudFileError, read_point_cloud, write_matrix
from vrhcf_core.transforms import apply_transform, random_transform

FIXTURES = Path(__file__).resolve().parents[1] / 'fixtures'


@pytest.fixture(scope='module')
def pair_files(tmp_path_factory):
    tmp = tmp_path_factory.mktemp('pair')
    with np.load(FIXTURES / 'kinect_frames.npz') as data:
        xyz = data['office1_xyz'].reshape(-1, 3)
    source = xyz[np.all(np.isfinite(xyz), axis=1)]
    rng = np.random.default_rng(1)
    T = random_transform(rng, max_angle_deg=90.0, max_translation_m=0.5)
    target = apply_transform(source + rng.normal(0, 0.003, source.shape), T)
    np.save(tmp / 'source.npy', source)
    np.savetxt(tmp / 'target.xyz', target, fmt='%.6f')
    write_matrix(tmp / 'T.txt', T)
    return tmp


def test_register_writes_contracted_json_and_plot(pair_files, capsys):
    out, plot = pair_files / 'result.json', pair_files / 'result.png'
    code = main(['register', str(pair_files / 'source.npy'), str(pair_files / 'target.xyz'),
                 '--preset', 'handcrafted', '--output', str(out), '--plot', str(plot),
                 '--gt', str(pair_files / 'T.txt')])
    assert code == 0
    report = json.loads(out.read_text())
    for key in ('transformation', 'converged', 'fitness', 'num_correspondences', 'num_inliers',
                'timings', 'rre_deg', 'rte_m', 'success'):
        assert key in report, key
    assert np.asarray(report['transformation']).shape == (4, 4)
    assert report['success'] and report['rre_deg'] < 5.0 and report['rte_m'] < 0.1
    assert json.loads(capsys.readouterr().out) == report  # the same JSON goes to stdout
    assert plot.stat().st_size > 20_000 and plot.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'


def test_register_says_when_street_scale_clouds_meet_a_room_sized_preset(pair_files, tmp_path,
                                                                         capsys):
    """Both clouds street-scale (the Kinect pair made 12x larger: over a tenth of the
    points beyond 8 m of the median) under a room-sized preset: one line on stderr names
    `--preset outdoor`; the room pair itself, and the street pair under `outdoor`'s patch
    radius, get none."""
    from vrhcf_core.preprocess import is_street_scale

    source = np.load(pair_files / 'source.npy')[::40]
    target = np.loadtxt(pair_files / 'target.xyz')[::40]
    assert not is_street_scale(source) and not is_street_scale(target)
    np.save(tmp_path / 'big_source.npy', 12.0 * source)
    np.save(tmp_path / 'big_target.npy', 12.0 * target)
    assert is_street_scale(12.0 * source) and is_street_scale(12.0 * target)
    assert not is_street_scale(np.zeros((0, 3)))
    big = [str(tmp_path / 'big_source.npy'), str(tmp_path / 'big_target.npy')]
    room = [str(tmp_path / 'room_source.npy'), str(tmp_path / 'room_target.npy')]
    np.save(room[0], source)
    np.save(room[1], target)
    for files, extra, hinted in ((big, [], True), (room, [], False),
                                 (big, ['--set', 'patches.radius_m=1.75'], False)):
        code = main(['register', *files, '--preset', 'handcrafted', *extra])
        assert code == 0
        err = capsys.readouterr().err
        assert ('preset outdoor is made for them (--preset outdoor)' in err) == hinted, (
            files, extra, err)
        if hinted:
            assert "preset 'handcrafted' describes 0.35 m patches" in err


def test_register_takes_outdoor_for_street_scale_clouds_unless_a_preset_is_named(
        pair_files, tmp_path, capsys):
    """No --preset: two street-scale clouds are registered with `outdoor` (said on stderr, and
    in result.json's config); a room pair keeps the machine's default; a named preset wins."""
    from vrhcf_core.registrar import default_preset

    source = np.load(pair_files / 'source.npy')[::40]
    target = np.loadtxt(pair_files / 'target.xyz')[::40]
    files = {}
    for name, scale in (('big', 12.0), ('room', 1.0)):
        files[name] = [str(tmp_path / f'{name}_{side}.npy') for side in ('source', 'target')]
        np.save(files[name][0], scale * source)
        np.save(files[name][1], scale * target)
    for name, extra, preset in (('big', [], 'outdoor'), ('room', [], default_preset()),
                                ('big', ['--preset', 'lite'], 'lite')):
        out = tmp_path / f'{name}_{preset}.json'
        assert main(['register', *files[name], *extra, '--output', str(out)]) == 0
        err = capsys.readouterr().err
        assert json.loads(out.read_text())['config']['name'] == preset, (name, extra)
        assert (': preset outdoor (name --preset' in err) == (name == 'big' and not extra), err


@pytest.mark.parametrize('content, message', [
    (None, 'no such file'),
    ('', 'empty'),
    ('1 2\n3 4\n', 'N x >=3'),
    ('nan nan nan\nnan nan nan\n', 'finite'),
    ('a b c\n', 'cannot read'),
])
def test_bad_input_exits_nonzero_with_one_clear_line(tmp_path, pair_files, content, message):
    bad = tmp_path / 'bad.xyz'
    if content is not None:
        bad.write_text(content)
    proc = subprocess.run([sys.executable, '-m', 'vrhcf_core.cli', 'register', str(bad),
                           str(pair_files / 'target.xyz'), '--preset', 'handcrafted'],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith('vrhcf: error:') and str(bad) in lines[0]
    assert message in lines[0].lower() or message in lines[0]
    assert proc.stdout == ''


def test_unknown_suffix_and_bad_matrix_are_named(tmp_path):
    weird = tmp_path / 'cloud.bin'
    weird.write_bytes(b'\x00' * 12)
    with pytest.raises(CloudFileError, match='unsupported'):
        read_point_cloud(weird)
    from vrhcf_core.io import read_matrix

    bad = tmp_path / 'T.txt'
    bad.write_text('1 0 0\n0 1 0\n')
    with pytest.raises(CloudFileError, match='16 numbers'):
        read_matrix(bad)


def test_network_preset_without_weights_is_a_clear_error(pair_files, capsys, monkeypatch,
                                                         tmp_path):
    import vrhcf_core.weights as weights

    monkeypatch.setattr(weights, 'shipped_weights_path',
                        lambda preset: tmp_path / f'{preset}.safetensors')
    code = main(['register', str(pair_files / 'source.npy'), str(pair_files / 'target.xyz'),
                 '--preset', 'paper'])
    assert code == 2
    assert 'vrhcf train' in capsys.readouterr().err


def test_simulate_overlap_option_writes_partial_pairs(tmp_path, capsys):
    code = main(['simulate', '--scenario', 'kinect-sfm', '--pairs', '1', '--seed', '2',
                 '--overlap', '0.1', '0.6', '--output', str(tmp_path)])
    assert code == 0
    folder = Path(capsys.readouterr().out.split()[-1])
    meta = json.loads((folder / 'meta.json').read_text())
    assert 0.1 <= meta['overlap'] <= 0.6 and meta['overlap_range'] == [0.1, 0.6]


def test_simulate_rejects_a_bad_overlap_range(tmp_path, capsys):
    code = main(['simulate', '--pairs', '1', '--overlap', '0.7', '0.2', '--output',
                 str(tmp_path)])
    assert code != 0
    assert '--overlap' in capsys.readouterr().err


def test_info_names_the_cpu_the_kernels_and_times_them(tmp_path, capsys):
    from vrhcf_core import kernels

    code = main(['info', '--seconds', '1', '--json', str(tmp_path / 'info.json')])
    assert code == 0
    out = capsys.readouterr().out
    info = kernels.cpu_info()
    assert f"CPU        {info['model']}" in out and info['torch'] in out
    for line in ('kernels    ', 'sc2/n512: ', 'network/', 'SC2 n=1000 fp32 ', 'register   '):
        assert line in out, line
    report = json.loads((tmp_path / 'info.json').read_text())
    assert report['cpu']['model'] == info['model']
    chosen = {c['kernel']: c['path'] for c in report['kernels']}
    assert chosen['sc2'] in ('int8', 'fp32') and chosen['network'] in ('bf16', 'fp32')
    assert report['registration']['pairs'] >= 1 and report['registration']['median_total_s'] > 0
    # the registrar's network: its int8 twin where that probe took it (bf16 not taken), else
    # the precision the bf16 probe chose
    expected = 'int8' if chosen.get('network_int8') == 'int8' else chosen['network']
    assert report['network']['chosen_precision'] == expected
    from vrhcf_core.registrar import default_preset

    assert report['preset'] == default_preset()
    assert f"preset     {report['preset']} (this machine's default" in out


def test_register_takes_config_file_and_set_overrides_and_records_them(pair_files, tmp_path,
                                                                       capsys):
    config = tmp_path / 'overrides.yaml'
    config.write_text('keypoints:\n  num_keypoints: 400\npose:\n  icp_refine: true\n')
    out = tmp_path / 'result.json'
    code = main(['register', str(pair_files / 'source.npy'), str(pair_files / 'target.xyz'),
                 '--preset', 'handcrafted', '--config', str(config),
                 '--set', 'pose.icp_refine=false', '--set', 'filtering.max_candidates=300',
                 '--seed', '5', '--output', str(out), '--gt', str(pair_files / 'T.txt')])
    assert code == 0
    report = json.loads(out.read_text())
    used = report['config']
    assert used['name'] == 'handcrafted' and used['seed'] == 5
    assert used['keypoints']['num_keypoints'] == 400  # from the file
    assert used['pose']['icp_refine'] is False  # --set comes after the file
    assert used['filtering']['max_candidates'] == 300
    assert report['success'] and 'CPU ' in report['machine']


@pytest.mark.parametrize('args, message', [
    (['--set', 'pose.icp_refin=false'], 'pose.icp_refin: unknown field of pose'),
    (['--set', 'keypoint.num_keypoints=10'], "unknown section 'keypoint'"),
    (['--set', 'keypoints.num_keypoints=2'], 'num_keypoints: must be >= 3'),
    (['--set', 'novalue'], 'expected STAGE.FIELD=VALUE'),
])
def test_bad_overrides_exit_nonzero_naming_the_key(pair_files, capsys, args, message):
    code = main(['register', str(pair_files / 'source.npy'), str(pair_files / 'target.xyz'),
                 '--preset', 'handcrafted', *args])
    assert code == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def _tiny_calibration_roots(root: Path, count: int = 10) -> list[Path]:
    """``count`` small pairs in the 3DCSR layout: a room corner and a rotated, noisy copy, every
    third one a wrong partner (another room), so the fit sees both outcomes."""
    from vrhcf_core.registrar import synthetic_room_pair
    from vrhcf_core.sim.pairs import Pair, write_pair

    folders = []
    for index in range(count):
        rng = np.random.default_rng(index)
        source, _, _ = synthetic_room_pair(seed=index)
        source = source[rng.random(len(source)) < 0.1]
        T = random_transform(rng, max_angle_deg=180.0, max_translation_m=0.5)
        other = synthetic_room_pair(seed=100 + index)[0] if index % 3 == 2 else source
        target = apply_transform(other + rng.normal(0.0, 0.005, other.shape), T)
        pair = Pair(f'{index:04d}', source.astype(np.float32), target.astype(np.float32), T,
                    meta={'scenario': 'kinect-sfm'})
        folders.append(write_pair(pair, root / 'easy' / pair.name))
    return [root]


def test_fit_confidence_records_the_command_that_reproduces_its_file(tmp_path, monkeypatch):
    import shlex

    (root,) = _tiny_calibration_roots(tmp_path / 'calib')
    monkeypatch.delenv('VRHCF_KERNELS', raising=False)
    first = tmp_path / 'first.json'
    assert main(['fit-confidence', '--preset', 'handcrafted', '--set', 'pose.icp_refine=false',
                 '--sim-root', str(root), '--l2', '0.5', '--output', str(first), '--report',
                 str(tmp_path / 'report1')]) == 0
    provenance = json.loads(first.read_text())['provenance']
    command = provenance['command']
    assert command.startswith('vrhcf fit-confidence --preset handcrafted '
                              '--set pose.icp_refine=false --sim-root calib ')
    assert '--l2 0.5' in command and '--kernels ' in command
    assert 'calibration_rooms' not in provenance  # no simulated rooms were used
    assert provenance['pairs'] == 10 and 0.0 < provenance['success_rate'] < 1.0
    # the recorded command, with the folder it names, writes the same file byte for byte
    argv = shlex.split(command)[1:]
    argv[argv.index('--sim-root') + 1] = str(root)
    second = tmp_path / 'second.json'
    monkeypatch.delenv('VRHCF_KERNELS', raising=False)
    assert main([*argv, '--output', str(second), '--report', str(tmp_path / 'report2')]) == 0
    assert second.read_bytes() == first.read_bytes()
    # --set reaches the registrations: without it the evidence, and so the model, differ
    argv.remove('--set')
    argv.remove('pose.icp_refine=false')
    third = tmp_path / 'third.json'
    assert main([*argv, '--output', str(third), '--report', str(tmp_path / 'report3')]) == 0
    assert json.loads(third.read_text())['mean'] != json.loads(first.read_text())['mean']


def test_fit_confidence_real_pairs_keep_the_scale_and_variants_asked_for(tmp_path):
    """`--real-scale street` (the `outdoor` preset's model) keeps only street-scale scans,
    `room` only the others; `--real-variants` picks the pair kinds; the command records both."""
    import argparse

    from vrhcf_core.cli.fit_confidence import _command, _real_pairs, add_arguments
    from vrhcf_core.eval.scans import STREET_SCALE, length_scale
    from vrhcf_core.registrar import synthetic_room_pair

    room = synthetic_room_pair(seed=0)[0].astype(np.float32)
    np.save(tmp_path / 'room.npy', room)
    np.save(tmp_path / 'street.npy', room * 8.0)  # a 30 m scene
    assert length_scale(room) == 1.0 and length_scale(room * 8.0) == STREET_SCALE

    def names(scale, variants='density,rig'):
        return sorted(p.name for p in _real_pairs(str(tmp_path), split='train', pairs_per_scan=1,
                                                  seed=0, overlap=(0.1, 0.6),
                                                  variants=variants, scale=scale))

    assert names('street') == ['street/density/0', 'street/rig/0']
    assert names('room') == ['room/density/0', 'room/rig/0']
    assert names('all', 'sfm') == ['room/sfm/0', 'street/sfm/0']
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(['--preset', 'outdoor', '--sim-pairs', '0', '--real', str(tmp_path),
                              '--real-variants', 'density,rig', '--real-scale', 'street',
                              '--heldout-real', '2'])
    assert ('--real SCANS --real-seeds 3 --real-variants density,rig --real-scale street '
            '--heldout-real 2') in _command(args)
    args = parser.parse_args(['--real', str(tmp_path)])  # defaults: recorded as before
    assert '--real-variants' not in _command(args) and '--real-scale' not in _command(args)
