"""CPU fast paths chosen by measurement (vrhcf_core/kernels.py): the rule, the cache, the
overrides, and the three kernels that use it (SC2's int8 product, the network's bf16 and its
fused conv + ReLU)."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from vrhcf_core import filtering, inference, kernels
from vrhcf_core.config import RegistrationConfig
from vrhcf_core.network import network_for


@pytest.fixture(autouse=True)
def fresh_choices(monkeypatch):
    """Each test starts with no choice made and no override, and leaves none behind."""
    monkeypatch.delenv('VRHCF_KERNELS', raising=False)
    monkeypatch.setenv('VRHCF_KERNEL_CACHE', 'off')
    kernels.reset()
    yield
    kernels.reset()


def _probe(fast_ms, safe_ms, problem='', calls=None):
    def probe():
        if calls is not None:
            calls.append(1)
        return fast_ms, safe_ms, problem
    return probe


def test_the_fast_path_only_when_it_agrees_and_is_clearly_faster():
    assert kernels.choose('k', 'k/a', 'int8', _probe(1.0, 10.0)).path == 'int8'
    # 33x slower, as torch._int_mm on an AVX2-only CPU
    assert kernels.choose('k', 'k/b', 'int8', _probe(1104.0, 33.0)).path == 'fp32'
    # faster, but not by MIN_SPEEDUP: within timing noise, so the safe path
    slight = kernels.choose('k', 'k/c', 'int8', _probe(9.0, 10.0))
    assert slight.path == 'fp32' and slight.reason == 'not faster'
    wrong = kernels.choose('k', 'k/d', 'int8', _probe(1.0, 10.0, 'disagrees with float32'))
    assert wrong.path == 'fp32' and wrong.reason == 'disagrees with float32'
    missing = kernels.choose('k', 'k/e', 'int8', _probe(None, None))
    assert missing.path == 'fp32'

    def broken():
        raise RuntimeError('no kernel for this shape')
    failed = kernels.choose('k', 'k/f', 'int8', broken)
    assert failed.path == 'fp32' and 'no kernel for this shape' in failed.reason
    # an exact fusion may ask for less than MIN_SPEEDUP, and names its own safe path
    fused = kernels.choose('f', 'f/a', 'fused', _probe(9.0, 10.0), safe_path='separate',
                           min_speedup=1.0)
    assert fused.path == 'fused'
    assert kernels.choose('f', 'f/b', 'fused', _probe(11.0, 10.0), safe_path='separate',
                          min_speedup=1.0).path == 'separate'


def test_a_choice_is_measured_once_per_process_and_listed():
    calls = []
    first = kernels.choose('k', 'k/a', 'int8', _probe(1.0, 10.0, calls=calls))
    again = kernels.choose('k', 'k/a', 'int8', _probe(10.0, 1.0, calls=calls))
    assert again is first and len(calls) == 1
    assert [c.key for c in kernels.choices()] == ['k/a']
    assert 'k/a=int8' in kernels.machine_summary()
    kernels.reset()
    assert kernels.choose('k', 'k/a', 'int8', _probe(10.0, 1.0, calls=calls)).path == 'fp32'
    assert len(calls) == 2


def test_overrides_force_a_path_without_measuring(monkeypatch):
    calls = []
    monkeypatch.setenv('VRHCF_KERNELS', 'fp32')
    safe = kernels.choose('k', 'k/a', 'int8', _probe(1.0, 10.0, calls=calls))
    fused = kernels.choose('f', 'f/a', 'fused', _probe(1.0, 10.0, calls=calls),
                           safe_path='separate')
    assert (safe.path, fused.path, calls) == ('fp32', 'separate', [])
    assert safe.source == 'VRHCF_KERNELS'
    kernels.reset()
    monkeypatch.setenv('VRHCF_KERNELS', 'sc2=int8, network=fp32')
    assert kernels.choose('sc2', 'sc2/a', 'int8', _probe(10.0, 1.0, calls=calls)).path == 'int8'
    assert kernels.choose('network', 'n/a', 'bf16',
                          _probe(1.0, 10.0, calls=calls)).path == 'fp32'
    assert calls == []
    # a kernel the variable does not name is measured; a path a kernel lacks is ignored
    assert kernels.choose('other', 'o/a', 'int8', _probe(1.0, 10.0, calls=calls)).path == 'int8'
    monkeypatch.setenv('VRHCF_KERNELS', 'sc2=fp16')
    assert kernels.choose('sc2', 'sc2/b', 'int8', _probe(1.0, 10.0, calls=calls)).path == 'int8'
    assert len(calls) == 2


def test_the_disk_cache_is_keyed_by_machine_and_survives_the_process(monkeypatch, tmp_path):
    cache = tmp_path / 'kernels.json'
    monkeypatch.setenv('VRHCF_KERNEL_CACHE', str(cache))
    calls = []
    kernels.choose('k', 'k/a', 'int8', _probe(1.0, 10.0, calls=calls))
    data = json.loads(cache.read_text())
    assert list(data) == [kernels._machine_key()]
    assert data[kernels._machine_key()]['k/a']['path'] == 'int8'
    kernels.reset()  # as a new process
    cached = kernels.choose('k', 'k/a', 'int8', _probe(10.0, 1.0, calls=calls))
    assert (cached.path, cached.source, len(calls)) == ('int8', 'disk cache', 1)
    # another machine (or torch build) does not reuse it
    kernels.reset()
    monkeypatch.setattr(kernels, '_machine_key', lambda: 'another-machine')
    assert kernels.choose('k', 'k/a', 'int8', _probe(10.0, 1.0, calls=calls)).path == 'fp32'
    assert len(calls) == 2
    # an unreadable cache is no reason to fail
    kernels.reset()
    cache.write_text('{not json')
    assert kernels.choose('k', 'k/b', 'int8', _probe(1.0, 10.0)).path == 'int8'
    monkeypatch.setenv('VRHCF_KERNEL_CACHE', str(tmp_path / 'file' / 'in' / 'a' / 'dir'))
    (tmp_path / 'file').write_text('a file where a directory should be')
    assert kernels.choose('k', 'k/c', 'int8', _probe(1.0, 10.0)).path == 'int8'


def test_a_failed_probe_falls_back_for_this_process_and_is_not_cached(monkeypatch, tmp_path):
    cache = tmp_path / 'kernels.json'
    monkeypatch.setenv('VRHCF_KERNEL_CACHE', str(cache))

    def broken():
        raise RuntimeError('a bug in the probe')

    choice = kernels.choose('k', 'k/broken', 'int8', broken)
    assert choice.path == 'fp32' and choice.reason.startswith('probe failed')
    saved = json.loads(cache.read_text()) if cache.exists() else {}
    assert 'k/broken' not in saved.get(kernels._machine_key(), {})
    kernels.reset()  # a later process measures again
    calls = []
    assert kernels.choose('k', 'k/broken', 'int8', _probe(1.0, 10.0, calls=calls)).path == 'int8'
    assert len(calls) == 1


def test_the_default_preset_is_measured_on_the_eval_network(monkeypatch):
    """Unforced, the default follows fast's own precision probe, and that probe runs (it needs
    the network in eval mode; a failed one would silently mean float32 and 'lite')."""
    from vrhcf_core.registrar import default_preset

    monkeypatch.setenv('VRHCF_KERNEL_CACHE', 'off')
    monkeypatch.delenv('VRHCF_KERNELS', raising=False)
    kernels.reset()
    try:
        name = default_preset('cpu')
        precision = inference.network_precision(
            network_for(RegistrationConfig.preset('fast')).eval())
        assert name == ('fast' if precision == 'bf16' else 'lite')
        assert not [c for c in kernels.choices() if c.reason.startswith('probe failed')]
        with pytest.raises(ValueError, match='eval mode'):
            inference.network_precision(network_for(RegistrationConfig.preset('fast')))
    finally:
        kernels.reset()


def test_cpu_info_names_the_machine():
    info = kernels.cpu_info()
    assert info['model'] and info['torch'] == torch.__version__
    assert set(info['isa']) <= set(kernels.ISA_FLAGS)
    assert info['usable_cpus'] >= 1
    summary = kernels.machine_summary()
    assert info['model'] in summary and torch.__version__ in summary


@pytest.mark.skipif(not hasattr(torch, '_int_mm'), reason='this torch has no _int_mm')
def test_sc2_is_the_same_on_either_path(monkeypatch):
    generator = torch.Generator().manual_seed(3)
    hard = (torch.rand(300, 300, generator=generator) < 0.3).to(torch.int8)
    results = {}
    for path in ('int8', 'fp32'):
        kernels.reset()
        monkeypatch.setenv('VRHCF_KERNELS', f'sc2={path}')
        results[path] = filtering._second_order(hard)
        assert kernels.choices()[0].path == path
    assert torch.equal(results['int8'], results['fp32'])
    reference = hard.double()
    assert torch.equal(results['fp32'].double(), (reference @ reference) * reference)


def test_sc2_probe_measures_and_refuses_a_wrong_kernel(monkeypatch):
    choice = kernels.choose('sc2', 'sc2/real', 'int8', filtering._probe_sc2)
    if choice.path == 'int8':  # on this CPU: it must have been measured faster
        assert choice.fast_ms * kernels.MIN_SPEEDUP <= choice.fp32_ms
    else:
        assert choice.reason in ('not faster',) or choice.reason.startswith('unsupported')
    kernels.reset()
    monkeypatch.setattr(torch, '_int_mm', lambda a, b: torch.zeros(a.shape[0], b.shape[1],
                                                                   dtype=torch.int32),
                        raising=False)
    wrong = kernels.choose('sc2', 'sc2/wrong', 'int8', filtering._probe_sc2)
    assert (wrong.path, wrong.reason) == ('fp32', 'disagrees with float32')
    kernels.reset()
    monkeypatch.delattr(torch, '_int_mm')
    missing = kernels.choose('sc2', 'sc2/missing', 'int8', filtering._probe_sc2)
    assert missing.path == 'fp32' and missing.reason.startswith('unsupported')


def _fast_net():
    torch.manual_seed(0)
    return network_for(RegistrationConfig.preset('fast')).eval()


def test_network_precision_auto_is_measured(monkeypatch):
    net = _fast_net()
    twin = inference.fuse_for_inference(net, 'auto')
    [choice] = [c for c in kernels.choices() if c.kernel == 'network']
    assert twin.precision == choice.path
    if choice.path == 'bf16':
        assert choice.fast_ms * kernels.MIN_SPEEDUP <= choice.fp32_ms
    # where oneDNN has no bf16 (an AVX2-only CPU) float32, without timing anything
    kernels.reset()
    monkeypatch.setattr(inference, 'bf16_supported', lambda: False)
    twin = inference.fuse_for_inference(net, 'auto')
    [choice] = [c for c in kernels.choices() if c.kernel == 'network']
    assert twin.precision == 'fp32' and choice.reason.startswith('unsupported')
    assert choice.fast_ms is None
    # an explicit precision is never second-guessed
    kernels.reset()
    assert inference.fuse_for_inference(net, 'fp32').precision == 'fp32'
    assert not [c for c in kernels.choices() if c.kernel == 'network']


def test_bf16_that_disagrees_is_not_taken(monkeypatch):
    net = _fast_net()
    monkeypatch.setattr(inference, 'bf16_supported', lambda: True)
    monkeypatch.setattr(inference, 'PROBE_MIN_COSINE', 1.01)  # no cosine reaches it
    assert inference.fuse_for_inference(net, 'auto').precision == 'fp32'
    [choice] = [c for c in kernels.choices() if c.kernel == 'network']
    assert choice.reason.startswith('disagrees')


def test_fused_relu_follows_its_probe_and_matches_the_separate_ops(monkeypatch):
    net = _fast_net()
    grids = inference._probe_grids(net.grid, 16)
    separate = inference.FusedInferenceNet(net, precision='fp32')
    with torch.inference_mode():
        reference = separate(grids)
    for forced, expected in (('fused', True), ('separate', False)):
        kernels.reset()
        monkeypatch.setenv('VRHCF_KERNELS', f'network_fused_relu={forced}')
        twin = inference.FusedInferenceNet(net, precision='fp32')
        on = twin.fuse_relu()
        assert on == (expected and inference._pointwise_conv() is not None)
        with torch.inference_mode():
            np.testing.assert_allclose(twin(grids).numpy(), reference.numpy(), atol=1e-5)


def test_source_commit_names_this_checkout_or_says_unknown(tmp_path, monkeypatch):
    import subprocess

    from vrhcf_core import kernels

    commit = kernels.source_commit()
    root = Path(kernels.__file__).resolve().parents[1]
    if (root / '.git').exists():
        head = subprocess.run(['git', '-C', str(root), 'rev-parse', 'HEAD'],
                              capture_output=True, text=True, check=True).stdout.strip()
        assert commit.split('+')[0] == head and commit in (head, head + '+dirty')
    else:
        assert commit == 'unknown'
    # an installed copy (no .git beside the package) does not borrow an enclosing checkout's
    fake = tmp_path / 'site-packages' / 'vrhcf_core' / 'kernels.py'
    fake.parent.mkdir(parents=True)
    fake.write_text('')
    monkeypatch.setattr(kernels, '__file__', str(fake))
    assert kernels.source_commit() == 'unknown'


def _lite_registrar(**stages):
    from vrhcf_core import Registrar

    config = RegistrationConfig.preset('lite')
    return Registrar(config.with_stage(**stages) if stages else config)


def test_int8_is_measured_only_where_bf16_is_not_taken_and_a_registrar_calibrates(monkeypatch):
    monkeypatch.setattr(inference, 'bf16_supported', lambda: False)  # as on an AVX2-only CPU
    registrar = _lite_registrar()
    runner = registrar.extractor.runner
    [choice] = [c for c in kernels.choices() if c.kernel == 'network_int8']
    assert runner.precision == choice.path and choice.source == 'probe'
    if choice.path == 'int8':
        assert isinstance(runner, inference.QuantizedInferenceNet)
        assert choice.fast_ms * kernels.MIN_SPEEDUP <= choice.fp32_ms
    else:
        assert isinstance(runner, inference.FusedInferenceNet)
    # descriptors that disagree with float32 are not taken, however fast
    kernels.reset()
    monkeypatch.setattr(inference, 'INT8_MIN_COSINE', 1.01)
    assert _lite_registrar().extractor.runner.precision == 'fp32'
    [choice] = [c for c in kernels.choices() if c.kernel == 'network_int8']
    assert choice.reason.startswith('disagrees') and choice.fast_ms is None
    # a torch without the quantized engine: float32, nothing timed
    kernels.reset()
    monkeypatch.setattr(inference, 'int8_engine', lambda: None)
    assert _lite_registrar().extractor.runner.precision == 'fp32'
    [choice] = [c for c in kernels.choices() if c.kernel == 'network_int8']
    assert choice.reason.startswith('unsupported')
    # without calibration grids (a bare network) int8 is never considered
    kernels.reset()
    assert inference.fuse_for_inference(_fast_net(), 'auto').precision == 'fp32'
    assert not [c for c in kernels.choices() if c.kernel == 'network_int8']


def test_int8_is_not_probed_where_bf16_is_taken(monkeypatch):
    monkeypatch.setattr(inference, '_choose_bf16', lambda net: 'bf16')
    assert _lite_registrar().extractor.runner.precision == 'bf16'
    assert not [c for c in kernels.choices() if c.kernel == 'network_int8']


def test_int8_forced_by_the_environment(monkeypatch):
    monkeypatch.setenv('VRHCF_KERNELS', 'network=fp32,network_int8=int8')
    runner = _lite_registrar().extractor.runner
    assert isinstance(runner, inference.QuantizedInferenceNet)
    monkeypatch.setenv('VRHCF_KERNELS', 'fp32')  # every kernel on its safe path
    kernels.reset()
    assert _lite_registrar().extractor.runner.precision == 'fp32'
