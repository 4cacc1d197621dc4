"""The one gate (vrhcf_core/scoring.py): evidence that holds on partial overlap, the calibrated
confidence model, its fit, and the verdict."""
import json
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vrhcf_core.config import AcceptanceConfig, ConfigError
from vrhcf_core.eval.confidence_fit import (
    ConfidenceSample,
    fit_confidence,
    operating_table,
    predict,
    reliability_table,
    summarize_calibration,
)
from vrhcf_core.scoring import (
    CONFIDENCE_FEATURES,
    ConfidenceModel,
    Evidence,
    chance_inliers,
    confidence_model_path,
    fitness,
    inlier_mask,
    inlier_rmse,
    judge,
    mutual_fitness,
)
from vrhcf_core.transforms import apply_transform, make_transform


def _wall_room(rng, n=6000):
    """Floor and two walls of a 4 x 4 x 2.5 m room, (3n, 3)."""
    return np.concatenate([
        np.c_[rng.uniform(0, 4, n), rng.uniform(0, 4, n), np.zeros(n)],
        np.c_[np.zeros(n), rng.uniform(0, 4, n), rng.uniform(0, 2.5, n)],
        np.c_[rng.uniform(0, 4, n), np.zeros(n), rng.uniform(0, 2.5, n)],
    ])


def test_judge_reasons_in_order_and_thresholds_bite():
    acc = AcceptanceConfig(min_inliers=10, min_inlier_ratio=0.05, min_confidence=0.6)
    assert judge(num_inliers=9, num_correspondences=20, confidence=0.99,
                 acceptance=acc).reason == 'min_inliers'
    assert judge(num_inliers=10, num_correspondences=1000, confidence=0.99,
                 acceptance=acc).reason == 'min_inlier_ratio'
    low = judge(num_inliers=50, num_correspondences=100, confidence=0.59, acceptance=acc)
    assert (low.accepted, low.reason) == (False, 'min_confidence')
    assert '0.590' in low.message and '0.600' in low.message
    ok = judge(num_inliers=50, num_correspondences=100, confidence=0.59,
               acceptance=AcceptanceConfig(min_confidence=0.5))
    assert (ok.accepted, ok.reason, ok.message) == (True, '', '')


def test_acceptance_config_rejects_out_of_range():
    with pytest.raises(ConfigError, match='min_confidence'):
        AcceptanceConfig(min_confidence=1.5)
    with pytest.raises(ConfigError, match='min_inliers'):
        AcceptanceConfig(min_inliers=2)


def test_mutual_fitness_holds_on_partial_overlap_where_plain_fitness_does_not():
    rng = np.random.default_rng(0)
    room = _wall_room(rng)
    # the source sees only the x < 2 part of the room, the target x > 1.2: 0.8 m shared
    source_world = room[room[:, 0] < 2.0]
    target = room[room[:, 0] > 1.2]
    T = make_transform(np.eye(3), np.array([0.3, -0.2, 0.1]))  # T_target_source
    source = apply_transform(source_world, np.linalg.inv(T))
    tree = cKDTree(target)
    right = fitness(source, tree, T, 0.05)
    assert right < 0.5  # most of the source lies outside the target: plain fitness is low
    mutual, source_side, overlap = mutual_fitness(source, target, T, threshold_m=0.05)
    # only the band just outside the shared strip (support radius 3 x 0.05 m) counts against it
    assert mutual > 0.75 and source_side > 0.75
    assert 0.2 < overlap < 0.5  # share of the target near the aligned source
    c, s = np.cos(np.radians(25)), np.sin(np.radians(25))
    yaw = make_transform(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), np.zeros(3))
    wrong = yaw @ T  # the walls no longer meet theirs; the floor still does
    assert mutual_fitness(source, target, wrong, threshold_m=0.05)[0] < mutual - 0.15


def test_chance_inliers_matches_random_pairings():
    rng = np.random.default_rng(1)
    source_kp = rng.uniform(0, 3, (400, 3))
    target_kp = rng.uniform(0, 3, (400, 3))
    T = np.eye(4)
    expected = chance_inliers(source_kp, target_kp, T, num_correspondences=5000,
                              threshold_m=0.3, rng=rng)
    pairs_s = source_kp[rng.integers(0, 400, 5000)]
    pairs_t = target_kp[rng.integers(0, 400, 5000)]
    observed = inlier_mask(pairs_s, pairs_t, T, threshold_m=0.3).sum()
    assert expected > 5
    assert abs(observed - expected) < 4 * math.sqrt(expected) + 2


def test_inlier_rmse_and_empty_cases():
    source = np.zeros((3, 3))
    target = np.array([[0.03, 0, 0], [0, 0.04, 0], [1, 0, 0]])
    mask = inlier_mask(source, target, np.eye(4), threshold_m=0.1)
    assert mask.tolist() == [True, True, False]
    assert inlier_rmse(source, target, np.eye(4), mask) == pytest.approx(math.sqrt(
        (0.03 ** 2 + 0.04 ** 2) / 2))
    assert inlier_rmse(source, target, np.eye(4), np.zeros(3, bool)) == math.inf
    assert inlier_mask(np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4), threshold_m=0.1).size == 0


def _evidence(n, chance, mutual, second, rmse=0.05):
    return Evidence(num_inliers=n, num_correspondences=1000, chance_inliers=chance,
                    fitness=mutual * 0.6, mutual_fitness=mutual, overlap=0.3,
                    inlier_rmse_m=rmse, second_inliers=second, threshold_m=0.1)


def test_evidence_features_orient_right_results_higher():
    right = _evidence(120, 5.0, 0.8, 10).features()
    wrong = _evidence(14, 5.0, 0.3, 12).features()
    assert set(right) == set(CONFIDENCE_FEATURES)
    for name in ('log_inliers', 'inlier_excess', 'mutual_fitness', 'margin'):
        assert right[name] > wrong[name], name
    assert _evidence(0, 0.0, 0.0, 0, rmse=math.inf).features()['rmse_ratio'] == 1.0


def _synthetic_samples(rng, count):
    """Right results have more inliers above chance and higher mutual fitness, with overlap
    between the classes, so a calibrated model must predict intermediate probabilities."""
    samples = []
    for i in range(count):
        success = bool(rng.random() < 0.5)
        n = int(rng.normal(60 if success else 25, 15))
        ev = _evidence(max(n, 0), 8.0, float(np.clip(rng.normal(0.7 if success else 0.45, 0.12),
                                                     0, 1)), int(rng.integers(5, 20)))
        samples.append(ConfidenceSample(f'p{i}', 'synthetic', ev.features(), success, 0.0))
    return samples


def test_fit_confidence_is_calibrated_on_held_out_samples():
    rng = np.random.default_rng(7)
    model = fit_confidence(_synthetic_samples(rng, 600), provenance={'data': 'synthetic'})
    held_out = _synthetic_samples(rng, 1500)
    predicted = predict(model, held_out)
    success = np.array([s.success for s in held_out])
    stats = summarize_calibration(predicted, success)
    assert stats['ece'] < 0.06
    assert stats['brier'] < 0.2  # a constant 0.5 scores 0.25
    rows = reliability_table(predicted, success)
    big = [r for r in rows if r['count'] >= 80]
    assert big and all(abs(r['predicted'] - r['observed']) < 0.12 for r in big)
    table = {r['min_confidence']: r for r in operating_table(predicted, success)}
    assert table[0.9]['wrong_accepted_rate'] < table[0.5]['wrong_accepted_rate']
    assert table[0.9]['correct_accepted_share'] < table[0.5]['correct_accepted_share']


def test_fit_confidence_refuses_one_class_or_tiny_data():
    rng = np.random.default_rng(3)
    samples = [s for s in _synthetic_samples(rng, 100) if s.success]
    with pytest.raises(ValueError, match='both right and wrong'):
        fit_confidence(samples)
    with pytest.raises(ValueError, match='at least 10'):
        fit_confidence(samples[:5])


def test_confidence_model_json_roundtrip_and_validation():
    model = ConfidenceModel(features=('log_inliers', 'margin'), mean=(3.0, 0.5),
                            scale=(1.0, 0.2), coef=(2.0, 1.0), intercept=-0.5,
                            provenance={'command': 'vrhcf fit-confidence'})
    again = ConfidenceModel.from_json(model.to_json())
    assert again == model
    x = {'log_inliers': 4.0, 'margin': 0.7}
    assert again.predict(x) == pytest.approx(1 / (1 + math.exp(-(-0.5 + 2.0 + 1.0))))
    with pytest.raises(ValueError, match='unknown features'):
        ConfidenceModel(features=('nope',), mean=(0,), scale=(1,), coef=(1,), intercept=0,
                        provenance={})
    with pytest.raises(ValueError, match='same length'):
        ConfidenceModel(features=('margin',), mean=(0, 1), scale=(1,), coef=(1,), intercept=0,
                        provenance={})
    with pytest.raises(ValueError, match='missing or malformed'):
        ConfidenceModel.from_json(json.dumps({'features': ['margin']}))


@pytest.mark.parametrize('preset, weights', [('fast', 'fast'), ('lite', 'lite'),
                                             ('handcrafted', 'handcrafted'),
                                             ('outdoor', 'fast')])
def test_shipped_confidence_models_structure_and_provenance(preset, weights):
    """vrhcf_core/weights/<preset>_confidence.json: every feature the registrar computes with a
    usable standardization, provenance fields that agree with each other (the command that
    writes the file, the weights it judged), a fit better than the constant base-rate predictor,
    held-out calibration figures, and the figures MODEL_CARD.md quotes from it."""
    path = confidence_model_path(preset)
    assert path.name == f'{preset}_confidence.json' and path.parent.name == 'weights'
    text = path.read_text(encoding='utf-8')
    data = json.loads(text)
    model = ConfidenceModel.from_json(text)
    assert model.features == CONFIDENCE_FEATURES
    assert all(math.isfinite(v) for v in (*model.mean, *model.coef, model.intercept))
    assert all(math.isfinite(s) and s > 0.0 for s in model.scale)
    provenance, fit = data['provenance'], data['provenance']['fit']
    assert provenance['command'].startswith(f'vrhcf fit-confidence --preset {preset} ')
    assert ' --kernels ' in provenance['command']  # the paths that reproduce the file
    assert provenance['weights'] == f'shipped {weights}'
    assert isinstance(provenance['pairs'], int) and provenance['pairs'] == fit['pairs'] >= 100
    rate = provenance['success_rate']
    assert rate == fit['success_rate'] and 0.0 < rate < 1.0
    categories = provenance['categories']
    assert categories == sorted(set(categories)) and len(categories) >= 2
    # Better than predicting the base rate for every pair (in-sample, as recorded).
    assert 0.0 <= fit['brier'] < rate * (1.0 - rate)
    entropy = -(rate * math.log(rate) + (1.0 - rate) * math.log(1.0 - rate))
    assert 0.0 < fit['log_loss'] < entropy
    assert 0.0 <= fit['ece'] < 0.1
    held = [provenance[k] for k in ('heldout', 'heldout_real') if k in provenance]
    assert held, 'no held-out calibration recorded'
    for figures in held:
        assert figures['pairs'] >= 20 and 0.0 <= figures['brier'] < 0.25
        assert [o['min_confidence'] for o in figures['operating']] == [0.3, 0.4, 0.5, 0.6, 0.7,
                                                                       0.8, 0.9]
    if preset not in ('fast', 'outdoor'):
        return
    card = (path.parent / 'MODEL_CARD.md').read_text(encoding='utf-8')
    assert f'{provenance["pairs"]} registrations' in card
    assert (f'success rate {100 * rate:.1f} %, Brier {fit["brier"]:.3f}, '
            f'ECE {fit["ece"]:.3f}') in card
