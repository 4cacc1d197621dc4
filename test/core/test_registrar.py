"""End-to-end checks of the Registrar pipeline, presets and configuration (tolerances only)."""
from dataclasses import replace
import json
import math
from pathlib import Path

import numpy as np
import pytest

from vrhcf_core import InputError, Registrar, RegistrationConfig
from vrhcf_core.config import ConfigError, PreprocessConfig
from vrhcf_core.eval.metrics import rotation_error_deg, translation_error_m
from vrhcf_core.scoring import confidence_model_path
from vrhcf_core.transforms import apply_transform, random_transform
from vrhcf_core.weights import WeightsError

FIXTURES = Path(__file__).resolve().parents[1] / 'fixtures'


def kinect_office() -> np.ndarray:
    """The real office1 Kinect frame from the committed (decimated) fixture, finite points."""
    with np.load(FIXTURES / 'kinect_frames.npz') as data:
        name = next(n for n in data.files if n.startswith('office') and n.endswith('_xyz'))
        xyz = data[name].reshape(-1, 3)
    return xyz[np.all(np.isfinite(xyz), axis=1)].astype(np.float32)


def perturbed_copy(points: np.ndarray, rng: np.random.Generator, *, noise_m: float = 0.005,
                   keep: float = 0.7):
    """A rotated, re-sampled, noisy copy of `points`, and its T_target_source."""
    T = random_transform(rng, max_angle_deg=180.0, max_translation_m=1.0)
    subset = points[rng.random(len(points)) < keep]
    noisy = subset + rng.normal(0.0, noise_m, subset.shape)
    return apply_transform(noisy, T).astype(np.float32), T


def errors(result, T_gt):
    T = result.transformation
    return rotation_error_deg(T[:3, :3], T_gt[:3, :3]), translation_error_m(T[:3, 3], T_gt[:3, 3])


def test_handcrafted_registers_real_kinect_frame_against_perturbed_copy():
    rng = np.random.default_rng(7)
    source = kinect_office()
    assert len(source) > 5000
    target, T_gt = perturbed_copy(source, rng)
    source = source[rng.random(len(source)) < 0.7]  # independent re-sampling of the source too
    result = Registrar(RegistrationConfig.preset('handcrafted')).register(source, target)
    re, te = errors(result, T_gt)
    assert result.converged, result.message
    assert re < 5.0 and te < 0.1, (re, te)
    assert result.transformation.shape == (4, 4) and result.transformation.dtype == np.float64
    assert result.num_inliers >= 10
    assert result.inlier_mask.shape == (result.num_correspondences,)
    assert result.correspondences.shape == (result.num_correspondences, 2)
    assert {'total', 'descriptor', 'matching', 'filtering', 'pose'} <= set(result.timings)


def test_same_seed_gives_same_transform():
    rng = np.random.default_rng(3)
    source = kinect_office()
    target, _ = perturbed_copy(source, rng)
    config = RegistrationConfig.preset('handcrafted', seed=11)
    first = Registrar(config).register(source, target).transformation
    second = Registrar(config).register(source, target).transformation
    np.testing.assert_array_equal(first, second)


def test_unusable_input_raises_input_error_naming_the_cloud():
    registrar = Registrar(RegistrationConfig.preset('handcrafted'))
    good = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    with pytest.raises(InputError, match='source'):
        registrar.register(np.full((10, 3), np.nan), good)
    with pytest.raises(InputError, match='target'):
        registrar.register(good, np.zeros((10, 2)))


def test_register_prepares_both_sides_at_once_with_the_result_of_the_sides_in_turn():
    rng = np.random.default_rng(5)
    source = kinect_office()
    target, _ = perturbed_copy(source, rng)
    registrar = Registrar(RegistrationConfig.preset('fast'))
    together = registrar.register(source, target)  # the target prepared in the helper thread
    in_turn = registrar.register_features(registrar.describe(source, side='source'),
                                          registrar.describe(target, side='target'))
    np.testing.assert_array_equal(together.transformation, in_turn.transformation)
    np.testing.assert_array_equal(together.correspondences, in_turn.correspondences)
    assert together.confidence == in_turn.confidence


def test_when_both_clouds_are_unusable_the_source_error_is_raised():
    registrar = Registrar(RegistrationConfig.preset('handcrafted'))
    with pytest.raises(InputError, match='source'):
        registrar.register(np.full((10, 3), np.nan), np.zeros((10, 2)))
    good = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    assert registrar.register(good, good).transformation.shape == (4, 4)  # helper still works


def test_too_few_points_is_a_non_converged_result_not_an_exception():
    registrar = Registrar(RegistrationConfig.preset('handcrafted'))
    rng = np.random.default_rng(0)
    result = registrar.register(rng.uniform(-1, 1, (5, 3)), rng.uniform(-1, 1, (500, 3)))
    assert not result.converged
    assert 'too few points' in result.message and result.reason == 'too_few_points'
    np.testing.assert_array_equal(result.transformation, np.eye(4))


def test_unrelated_clouds_do_not_converge_with_strict_acceptance():
    rng = np.random.default_rng(5)
    config = RegistrationConfig.preset('handcrafted')
    config = replace(config, acceptance=replace(config.acceptance, min_inliers=40))
    source = rng.uniform(-2, 2, (6000, 3))  # structureless noise, no true correspondences
    target = rng.uniform(-2, 2, (6000, 3))
    result = Registrar(config).register(source, target)
    assert not result.converged
    assert 'correspondences' in result.message
    assert result.reason in ('min_inliers', 'pose_failed')  # too few survive, or no pose
    assert result.confidence < 0.5  # nothing to trust in noise, whatever the gate


def test_network_preset_without_shipped_weights_refuses_clearly(tmp_path, monkeypatch):
    import vrhcf_core.weights as weights

    monkeypatch.setattr(weights, 'shipped_weights_path',
                        lambda preset: tmp_path / f'{preset}.safetensors')
    with pytest.raises(WeightsError, match='vrhcf train'):
        Registrar(RegistrationConfig.preset('paper'), device='cpu')


def test_network_preset_runs_with_explicit_weights(tmp_path):
    import torch

    from vrhcf_core.network import network_for
    from vrhcf_core.weights import save_weights

    config = RegistrationConfig.preset('fast')
    torch.manual_seed(0)
    model = network_for(config)
    path = tmp_path / 'random.safetensors'
    save_weights(model, path, metadata={'note': 'random init for a shape test'})
    registrar = Registrar(config, device='cpu', weights=path)
    for name, value in model.state_dict().items():  # the given file, not the shipped weights
        torch.testing.assert_close(registrar.extractor.model.state_dict()[name], value)
    source = kinect_office()
    result = registrar.register(source, source)
    assert result.source_keypoints.shape[1] == 3
    assert np.all(np.isfinite(result.transformation))
    # The verdict's confidence is the shipped logistic model of the result's own evidence,
    # computed here from the JSON by hand (not by ConfidenceModel.predict).
    model = json.loads(confidence_model_path('fast').read_text(encoding='utf-8'))
    features = result.evidence.features()
    z = model['intercept'] + sum(
        c * (features[name] - m) / s
        for name, m, s, c in zip(model['features'], model['mean'], model['scale'], model['coef']))
    assert result.confidence == pytest.approx(1.0 / (1.0 + math.exp(-z)), rel=1e-9, abs=1e-12)


def test_each_preset_judges_with_its_own_confidence_model_or_refuses(tmp_path, caplog):
    """fast, lite, outdoor (scaled from fast, fitted on street-scale evidence) and handcrafted
    read their own shipped model, not their weights' (outdoor's is not fast's); paper has none
    shipped: it refuses to judge (every result rejected, the reason named) rather than borrow
    fast's, calibrated on other evidence."""
    import torch

    from vrhcf_core.network import network_for
    from vrhcf_core.scoring import load_confidence_model
    from vrhcf_core.weights import save_weights

    for name, own in (('fast', 'fast'), ('lite', 'lite'), ('outdoor', 'outdoor'),
                      ('handcrafted', 'handcrafted')):
        model = Registrar(RegistrationConfig.preset(name)).confidence_model
        shipped = load_confidence_model(confidence_model_path(own))
        assert model is not None and model.coef == shipped.coef, name
    assert (load_confidence_model(confidence_model_path('outdoor')).coef
            != load_confidence_model(confidence_model_path('fast')).coef)
    paper = RegistrationConfig.preset('paper')
    assert not confidence_model_path('paper').exists()
    torch.manual_seed(0)
    path = tmp_path / 'paper.safetensors'
    save_weights(network_for(paper), path, metadata={'note': 'random init'})
    with caplog.at_level('WARNING', logger='vrhcf_core.registrar'):
        registrar = Registrar(paper, device='cpu', weights=path)
    assert registrar.confidence_model is None
    assert "no confidence model for preset 'paper'" in caplog.text
    given = Registrar(paper.with_stage(acceptance={
        'confidence_model': str(confidence_model_path('fast'))}), device='cpu', weights=path)
    assert given.confidence_model is not None


def test_verdict_is_the_configured_acceptance_and_set_acceptance_swaps_it():
    rng = np.random.default_rng(7)
    source = kinect_office()
    target, T_gt = perturbed_copy(source, rng)
    config = RegistrationConfig.preset('handcrafted')
    registrar = Registrar(config.with_stage(acceptance={'min_confidence': 0.0}))
    lenient = registrar.register(source, target)
    assert lenient.converged and lenient.reason == '', lenient.message
    registrar.set_acceptance(replace(registrar.acceptance, min_confidence=1.0))
    strict = registrar.register(source, target)
    np.testing.assert_array_equal(strict.transformation, lenient.transformation)
    assert strict.confidence == pytest.approx(lenient.confidence)
    assert (strict.converged, strict.reason) == (False, 'min_confidence')
    assert 'min_confidence 1.000' in strict.message
    registrar.set_acceptance(replace(registrar.acceptance, min_confidence=0.0, min_inliers=10**6))
    assert registrar.register(source, target).reason == 'min_inliers'
    with pytest.raises(TypeError, match='AcceptanceConfig'):
        registrar.set_acceptance({'min_confidence': 0.5})
    summary = lenient.summary()
    assert summary['reason'] == '' and summary['confidence'] == pytest.approx(lenient.confidence)
    assert summary['evidence']['num_inliers'] == lenient.num_inliers
    re, te = errors(lenient, T_gt)
    assert re < 5.0 and te < 0.1
    assert lenient.transformation_before_refine.shape == (4, 4)


def test_presets_exist_and_paper_uses_authors_sizes():
    assert set(RegistrationConfig.preset_names()) >= {'paper', 'fast', 'handcrafted'}
    paper = RegistrationConfig.preset('paper')
    assert paper.voxel_grid.grid == (15, 20, 40)
    assert paper.keypoints.num_keypoints == 5000
    assert paper.patches.radius_m == pytest.approx(0.3)
    assert paper.patches.num_points == 2048
    assert paper.network.channels_3d == (8, 16, 32, 64, 64, 128, 128)
    with pytest.raises(ConfigError, match='unknown'):
        RegistrationConfig.preset('nope')


@pytest.mark.parametrize('kwargs, field', [
    ({'voxel_size_m': -1.0}, 'voxel_size_m'),
    ({'min_range_m': 2.0, 'max_range_m': 1.0}, 'max_range_m'),
    ({'crop_min': (0, 0, 0), 'crop_max': (1, -1, 1)}, 'crop_max'),
    ({'max_points': -5}, 'max_points'),
])
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        PreprocessConfig(**kwargs)


def test_scaled_multiplies_every_length_and_nothing_else():
    from vrhcf_core.config import scaled

    fast = RegistrationConfig.preset('fast')
    big = scaled(fast, 5.0, name='big')
    assert (big.name, big.weights_preset) == ('big', 'fast')  # the same weights
    for get in (lambda c: c.source_preprocess.voxel_size_m,
                lambda c: c.target_preprocess.voxel_size_m, lambda c: c.keypoints.spacing_m,
                lambda c: c.patches.radius_m, lambda c: c.filtering.sigma_d_m,
                lambda c: c.filtering.inlier_threshold_m, lambda c: c.filtering.nms_radius_m,
                lambda c: c.pose.inlier_threshold_m,
                lambda c: c.pose.icp_max_correspondence_distance_m,
                lambda c: c.acceptance.overlap_threshold_m):
        assert get(big) == pytest.approx(5.0 * get(fast))
    for stage in ('voxel_grid', 'network', 'descriptor', 'matching'):
        assert getattr(big, stage) == getattr(fast, stage)
    assert big.keypoints.num_keypoints == fast.keypoints.num_keypoints
    outdoor = RegistrationConfig.preset('outdoor')
    assert replace(outdoor, keypoints=big.keypoints, patches=big.patches,
                   matching=big.matching, pose=big.pose) == scaled(fast, 5.0, name='outdoor')
    assert outdoor.pose == replace(big.pose, structure_refine=True)  # its last pose stage
    assert outdoor.matching == replace(fast.matching, temperature=0.02)  # sharper on streets
    assert outdoor.patches == replace(big.patches, scales=(1.0, 3.0))  # r and 3 r
    assert outdoor.keypoints.num_keypoints == 2000 and outdoor.keypoints.ground_band_m == 0.3
    assert fast.keypoints.ground_band_m == 0.0  # indoors the largest plane may be a wall
    # the ground band is a length too; outdoor x 0.6 is fast x 3 with outdoor's settings
    assert scaled(outdoor, 0.6, name='x').keypoints.ground_band_m == pytest.approx(0.18)
    with pytest.raises(ConfigError, match='factor'):
        scaled(fast, 0.0, name='x')


def test_lite_preset_is_fast_with_a_smaller_network_and_sparser_keypoints():
    """`lite` differs from `fast` in the network's widths and the keypoint spacing only (the
    spacing chosen on the validation split, vrhcf_core/config.py); every other stage, the
    grid included (its weights were distilled on `fast`'s grids), is `fast`'s."""
    fast, lite = RegistrationConfig.preset('fast'), RegistrationConfig.preset('lite')
    assert (lite.network.channels_3d, lite.network.channels_2d) == ((4, 8, 16), (16, 16))
    assert lite.keypoints.spacing_m == 0.14 > fast.keypoints.spacing_m
    assert replace(lite, name='fast', network=fast.network, keypoints=fast.keypoints) == fast
    assert fast.patches.scales == (1.0,)  # one patch radius (two: `outdoor`)


def test_outdoor_preset_registers_a_street_sized_scene_with_the_fast_weights():
    """The warm-up room made 5x larger (20 x 20 x 12.5 m): `outdoor` is `fast` with every
    length x5, and the same network registers it as `fast` registers the room."""
    from vrhcf_core.registrar import synthetic_room_pair

    source, _, _ = synthetic_room_pair(seed=4)
    rng = np.random.default_rng(4)
    source = 5.0 * source + rng.normal(0.0, 0.02, source.shape).astype(np.float32)
    target, T_gt = perturbed_copy(source, rng, noise_m=0.02, keep=0.7)
    result = Registrar(RegistrationConfig.preset('outdoor')).register(source, target)
    re_deg, te_m = errors(result, T_gt)
    assert result.converged, result.message
    assert re_deg < 2.0 and te_m < 0.25  # 0.5 m inlier threshold: 5x the room's tolerances
    assert result.preset == 'outdoor'


def test_with_stage_changes_only_that_stage():
    base = RegistrationConfig.preset('fast')
    changed = base.with_stage(matching={'method': 'mnn'})
    assert changed.matching.method == 'mnn'
    assert changed.filtering == base.filtering and base.matching.method == 'scg'
    assert RegistrationConfig.from_dict(changed.to_dict()) == changed


def test_method_names_are_defined_once_in_config_without_torch():
    import subprocess
    import sys

    from vrhcf_core import (
        config,
        descriptors,
        filtering,
        keypoints,
        matching,
        network,
        pose,
        voxelization,
    )

    assert keypoints.KEYPOINT_METHODS is config.KEYPOINT_METHODS
    assert voxelization.NORMALIZATION_METHODS is config.NORMALIZATION_METHODS
    assert network.INPUT_TRANSFORMS is config.INPUT_TRANSFORMS
    assert network.POOLINGS is config.POOLINGS
    assert matching.MATCHING_METHODS is config.MATCHING_METHODS
    assert filtering.FILTER_METHODS is config.FILTER_METHODS
    assert pose.POSE_METHODS is config.POSE_METHODS
    assert descriptors.DESCRIPTOR_KINDS is config.DESCRIPTOR_KINDS
    # The configs accept exactly those names.
    for method in config.FILTER_METHODS:
        assert config.FilterConfig(method=method).method == method
    with pytest.raises(ConfigError, match='descriptor.kind'):
        config.DescriptorConfig(kind='spin')
    # config.py (and the numpy-only stages) stay free of torch: the CLI parses configs cheaply.
    code = ('import sys, vrhcf_core.config, vrhcf_core.keypoints, vrhcf_core.voxelization; '
            'print("torch" in sys.modules)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == 'False'


def test_with_threads_sets_torch_threads_for_the_calling_thread_only():
    """`register` runs each side on half the caller's torch threads, the target's in a helper
    thread: the setting holds inside the call, in that thread only, and is restored."""
    import threading

    import torch

    from vrhcf_core.concurrency import with_threads

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        seen = {}

        def probe(name):
            seen[name] = torch.get_num_threads()
            return name

        helper = threading.Thread(target=lambda: seen.setdefault(
            'helper_after', (with_threads(1, probe, 'helper'), torch.get_num_threads())[1]))
        helper.start()
        helper.join()
        assert seen['helper'] == 1 and seen['helper_after'] == 2
        assert torch.get_num_threads() == 2  # the helper's setting left this thread alone
        assert with_threads(1, probe, 'caller') == 'caller'
        assert seen['caller'] == 1 and torch.get_num_threads() == 2
        with pytest.raises(ZeroDivisionError):
            with_threads(1, lambda: 1 / 0)
        assert torch.get_num_threads() == 2  # restored after an error too
    finally:
        torch.set_num_threads(before)


class _SlowExtractor:
    """`DescriptorExtractor`'s batch interface over a toy network (row sums), slow enough
    per batch that the two sides' threads overlap."""

    model = object()  # a network extractor

    def __init__(self, fail_on=None):
        import threading

        self.fail_on = fail_on
        self.threads = set()
        self._lock = threading.Lock()

    def batches(self, count):
        return [slice(start, min(count, start + 4)) for start in range(0, count, 4)]

    def describe_batch(self, grids, rows):
        import threading
        import time

        with self._lock:
            self.threads.add(threading.current_thread().name)
        time.sleep(0.01)  # stands for a batch: long enough for the two threads to overlap
        if self.fail_on is not None and grids[rows.start, 0] == self.fail_on:
            raise RuntimeError('batch failed')
        return grids[rows].sum(axis=1, keepdims=True)

    def join(self, outputs):
        return np.concatenate(outputs)


class _GridsRegistrar:
    """Stands in for `Registrar._describe_side`: the points are the grids."""

    def __init__(self, geometry_s):
        self.geometry_s = geometry_s

    def _describe_side(self, points, side, network):
        import time

        time.sleep(self.geometry_s[side])  # stands for the side's geometric stages
        if isinstance(points, Exception):
            raise points
        return network(points)


def _run_sides(shared, registrar, source, target):
    """Both sides at once as `register` runs them: (source result, target result), each the
    side's return value or its exception; daemon threads, so a hang fails instead of blocking."""
    import threading

    results = {}

    def run(side, points):
        try:
            results[side] = shared.side(registrar._describe_side, points, side)
        except Exception as exc:  # noqa: BLE001 - the test inspects it
            results[side] = exc

    threads = [threading.Thread(target=run, args=(side, points), name=side, daemon=True)
               for side, points in (('target', target), ('source', source))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=10)
        assert not thread.is_alive(), f'the {thread.name} side hangs'
    return results['source'], results['target']


def test_shared_batches_run_both_sides_batches_on_both_threads():
    from vrhcf_core.concurrency import SharedBatches

    extractor = _SlowExtractor()
    source = np.arange(40 * 3, dtype=np.float32).reshape(40, 3)
    target = -np.arange(8 * 3, dtype=np.float32).reshape(8, 3)
    # the target's geometry is quick, its thread then runs most of the source's 10 batches
    registrar = _GridsRegistrar({'source': 0.05, 'target': 0.0})
    got_source, got_target = _run_sides(SharedBatches(extractor, sides=2), registrar, source,
                                        target)
    np.testing.assert_array_equal(got_source, source.sum(axis=1, keepdims=True))
    np.testing.assert_array_equal(got_target, target.sum(axis=1, keepdims=True))
    assert len(extractor.threads) == 2


def test_shared_batches_raise_in_the_owning_side_and_never_hang():
    from vrhcf_core.concurrency import SharedBatches

    source = np.arange(40 * 3, dtype=np.float32).reshape(40, 3)
    target = -np.arange(8 * 3, dtype=np.float32).reshape(8, 3)
    registrar = _GridsRegistrar({'source': 0.02, 'target': 0.0})
    # a failing batch of the source, wherever it runs, is the source's error
    got_source, got_target = _run_sides(SharedBatches(_SlowExtractor(fail_on=source[8, 0]),
                                                       sides=2), registrar, source, target)
    assert isinstance(got_source, RuntimeError)
    np.testing.assert_array_equal(got_target, target.sum(axis=1, keepdims=True))
    # a side that fails before it queues anything lets the other finish alone
    got_source, got_target = _run_sides(SharedBatches(_SlowExtractor(), sides=2), registrar,
                                        ValueError('no points'), target)
    assert isinstance(got_source, ValueError)
    np.testing.assert_array_equal(got_target, target.sum(axis=1, keepdims=True))
    got_source, got_target = _run_sides(SharedBatches(_SlowExtractor(), sides=2), registrar,
                                        source, ValueError('no points'))
    np.testing.assert_array_equal(got_source, source.sum(axis=1, keepdims=True))
    assert isinstance(got_target, ValueError)


def test_refine_from_an_initial_guess_is_judged_by_the_same_verdict():
    rng = np.random.default_rng(21)
    source = kinect_office()
    target, T_gt = perturbed_copy(source, rng, noise_m=0.005, keep=0.6)
    registrar = Registrar(RegistrationConfig.preset('handcrafted'))
    # a failed result to start from: the right correspondences, a wrong pose
    result = registrar.register(source, target)
    failed = replace(result, transformation=random_transform(rng) @ T_gt, converged=False,
                     reason='min_confidence')
    near = T_gt @ random_transform(rng, max_angle_deg=1.0, max_translation_m=0.02)
    refined = registrar.refine_from(source, target, failed, near)
    assert refined.converged, refined.message
    re_deg, te_m = errors(refined, T_gt)
    assert re_deg < 1.0 and te_m < 0.02
    assert np.allclose(refined.transformation_before_refine, near)
    assert refined.confidence == pytest.approx(
        registrar.confidence_model.predict(refined.evidence.features()))
    # an initial guess far from the truth finds no support among the correspondences
    far = T_gt @ random_transform(rng, max_angle_deg=90.0, max_translation_m=1.0)
    assert not registrar.refine_from(source, target, failed, far).converged
    # too few points after preprocessing: nothing to refine
    assert registrar.refine_from(source[:5], target[:5], failed, near) is None


def test_multi_scale_descriptors_stack_one_unit_descriptor_per_patch_radius(monkeypatch):
    """patches.scales (1, 3): the scale-1 half is the single-scale descriptor / sqrt(2), the
    other half comes from a 3x larger patch on the cloud coarsened to 3x the side's voxel, and
    the stacked descriptor is a unit vector."""
    from vrhcf_core.preprocess import voxel_downsample
    import vrhcf_core.registrar as registrar_module

    source = kinect_office()
    base = RegistrationConfig.preset('handcrafted', seed=5)
    multi = base.with_stage(patches={'scales': [1, 3]})
    assert multi.patches.scales == (1.0, 3.0)
    calls = []
    original = registrar_module.grids_from_config

    def recording(points, centers, patches, voxel_grid, *, rng=None, lrf_points=None):
        assert lrf_points is None  # patches.lrf_scale 1: the frames from the patch itself
        calls.append((np.array(points), patches.radius_m))
        return original(points, centers, patches, voxel_grid, rng=rng, lrf_points=lrf_points)

    monkeypatch.setattr(registrar_module, 'grids_from_config', recording)
    one = Registrar(base).describe(source, side='source')
    calls.clear()
    both = Registrar(multi).describe(source, side='source')
    dim = one.descriptors.shape[1]
    assert both.descriptors.shape == (len(one.keypoints), 2 * dim)
    np.testing.assert_array_equal(both.keypoints, one.keypoints)
    np.testing.assert_allclose(np.linalg.norm(both.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(both.descriptors[:, :dim] * math.sqrt(2.0), one.descriptors,
                               atol=1e-6)
    assert [radius for _, radius in calls] == pytest.approx([base.patches.radius_m,
                                                             3.0 * base.patches.radius_m])
    np.testing.assert_array_equal(calls[0][0], both.points)
    coarse = voxel_downsample(both.points, 3.0 * base.source_preprocess.voxel_size_m)
    np.testing.assert_allclose(calls[1][0], coarse, atol=1e-6)
    assert not np.allclose(both.descriptors[:, dim:], both.descriptors[:, :dim])


@pytest.mark.parametrize('scales', [(), (0.0, 1.0), (1.0, 1.0), ('x',), (math.inf,)])
def test_patch_scales_are_validated_by_name(scales):
    from vrhcf_core.config import PatchConfig

    with pytest.raises(ConfigError, match='patches.scales'):
        PatchConfig(scales=scales)


def test_fast_registers_a_real_kinect_frame_with_multi_scale_descriptors():
    rng = np.random.default_rng(9)
    source = kinect_office()
    target, T_gt = perturbed_copy(source, rng)
    source = source[rng.random(len(source)) < 0.7]
    config = RegistrationConfig.preset('fast').with_stage(patches={'scales': (1.0, 3.0)})
    result = Registrar(config).register(source, target)
    re, te = errors(result, T_gt)
    assert result.converged, result.message
    assert re < 3.0 and te < 0.08, (re, te)
