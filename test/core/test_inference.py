"""The inference twin of the 3DCCN (vrhcf_core/inference.py) against the training network."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from vrhcf_core import RegistrationConfig, inference
from vrhcf_core.config import ConfigError, DescriptorConfig
from vrhcf_core.descriptors import DescriptorExtractor
from vrhcf_core.inference import (
    FusedInferenceNet,
    QuantizedInferenceNet,
    bf16_supported,
    fuse_for_inference,
    resolve_precision,
)
from vrhcf_core.network import CylindricalConvNet, network_for


def _trained_like(net: CylindricalConvNet, seed: int = 0) -> CylindricalConvNet:
    """Non-trivial BatchNorm statistics, as a trained network has (fresh ones are 0 / 1)."""
    generator = torch.Generator().manual_seed(seed)
    for module in net.modules():
        if isinstance(module, (torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            count = module.running_mean.numel()
            module.running_mean.copy_(torch.rand(count, generator=generator) - 0.5)
            module.running_var.copy_(0.5 + 1.5 * torch.rand(count, generator=generator))
    return net.eval()


def _grids(net: CylindricalConvNet, count: int, seed: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(count, *net.grid, generator=generator) ** 3  # sparse-ish, like real grids


NETWORKS = {
    'fast': lambda: network_for(RegistrationConfig.preset('fast')),
    'paper': lambda: network_for(RegistrationConfig.preset('paper')),
    'lat_lon_none': lambda: CylindricalConvNet(grid=(7, 10, 20), channels_3d=(4, 8),
                                               channels_2d=(16, 16, 16, 16), descriptor_dim=16),
}


@pytest.mark.parametrize('name', sorted(NETWORKS))
def test_fp32_twin_equals_training_network(name):
    torch.manual_seed(0)
    net = _trained_like(NETWORKS[name]())
    x = _grids(net, 6 if name == 'paper' else 64)
    fused = fuse_for_inference(net, 'fp32')
    with torch.inference_mode():
        expected = net(x)
        got = fused(x)
    assert got.shape == expected.shape == (len(x), net.descriptor_dim)
    torch.testing.assert_close(got, expected, atol=2e-5, rtol=1e-4)



def test_fp32_twin_equals_training_network_on_empty_voxels():
    """Real grids are mostly exact zeros (empty voxels): the twin's 'sqrt' floor (module doc)
    must not show, nor may the clamp of a negative entry differ from the training network's."""
    net = _trained_like(NETWORKS['fast']())
    x = _grids(net, 64)
    x[x < 0.6] = 0.0  # about 85 % empty, as on the held-out real scans
    x[0, 0, 0, :4] = -0.5  # out of the grid's range: both clamp it
    fused = fuse_for_inference(net, 'fp32')
    with torch.inference_mode():
        expected = net(x)
        got = fused(x)
    torch.testing.assert_close(got, expected, atol=2e-5, rtol=1e-4)

def test_twin_keeps_longitude_roll_invariance():
    torch.manual_seed(2)
    net = _trained_like(NETWORKS['fast']())
    fused = fuse_for_inference(net, 'fp32')
    x = _grids(net, 16)
    with torch.inference_mode():
        torch.testing.assert_close(fused(torch.roll(x, 5, dims=3)), fused(x), atol=2e-5,
                                   rtol=1e-4)


@pytest.mark.skipif(not bf16_supported(), reason='this CPU has no native bf16 convolutions')
def test_bf16_twin_is_within_cosine_of_float32():
    torch.manual_seed(3)
    net = _trained_like(NETWORKS['fast']())
    x = _grids(net, 128)
    fused = fuse_for_inference(net, 'bf16')
    assert fused.dtype == torch.bfloat16
    with torch.inference_mode():
        cosine = F.cosine_similarity(fused(x), net(x))
    assert cosine.min().item() > 0.999


def test_training_network_is_not_changed_and_must_be_in_eval_mode():
    net = _trained_like(NETWORKS['fast']())
    before = {k: v.clone() for k, v in net.state_dict().items()}
    fused = fuse_for_inference(net, 'fp32')
    for parameter in fused.parameters():
        parameter.data.add_(1.0)  # the twin owns copies
    for key, value in net.state_dict().items():
        torch.testing.assert_close(value, before[key])
    with pytest.raises(ValueError, match='eval mode'):
        FusedInferenceNet(net.train())


def test_precision_choices():
    assert resolve_precision('fp32') == 'fp32'
    assert resolve_precision('bf16') == 'bf16'
    assert resolve_precision('auto', 'cuda') == 'fp32'
    assert resolve_precision('auto') == ('bf16' if bf16_supported() else 'fp32')
    with pytest.raises(ValueError, match='precision'):
        resolve_precision('fp16')
    assert resolve_precision('int8') == 'int8'
    with pytest.raises(ConfigError, match='descriptor.precision'):
        DescriptorConfig(precision='int4')


def test_extractor_describes_with_the_twin():
    net = _trained_like(NETWORKS['fast']())
    grids = _grids(net, 40).numpy()
    extractor = DescriptorExtractor(net, batch_size=16, precision='fp32')
    out = extractor(grids)
    assert isinstance(extractor.runner, FusedInferenceNet)
    with torch.inference_mode():
        expected = net(torch.from_numpy(grids)).numpy()
    np.testing.assert_allclose(out, expected, atol=2e-5)
    assert extractor(grids[:0]).shape == (0, net.descriptor_dim)
    with pytest.raises(ValueError, match='shape'):
        extractor(grids[:, :, :, :-1])


@pytest.mark.parametrize('precision', ['fp32', 'bf16'])
def test_fused_relu_matches_separate_ops(precision, monkeypatch):
    if precision == 'bf16' and not bf16_supported():
        pytest.skip('this CPU has no bf16 units (oneDNN)')
    torch.manual_seed(4)
    net = _trained_like(NETWORKS['lat_lon_none']())  # odd and even kernels, dilations
    x = _grids(net, 32)
    twin = fuse_for_inference(net, precision)
    # on unless the build lacks the oneDNN op or this CPU measured it slower (tests/test_kernels)
    on = twin.fuse_relu(measure=False)
    assert on == (twin._pointwise is not None)
    with torch.inference_mode():
        fused = twin(x)
        twin.fused_relu = False
        separate = twin(x)
    torch.testing.assert_close(fused, separate, atol=2e-5 if precision == 'fp32' else 2e-2,
                               rtol=1e-4 if precision == 'fp32' else 2e-2)
    # Without the op the twin keeps the separate convolution and ReLU.
    monkeypatch.setattr('vrhcf_core.inference._pointwise_conv', lambda: None)
    assert not twin.fuse_relu()
    with torch.inference_mode():
        torch.testing.assert_close(twin(x), separate)


def _lite_registrar(precision='fp32'):
    from vrhcf_core import Registrar

    return Registrar(RegistrationConfig.preset('lite').with_stage(
        descriptor={'precision': precision}))


def test_int8_twin_agrees_with_float32_where_it_was_not_calibrated():
    registrar = _lite_registrar()
    grids = registrar.calibration_grids()  # the synthetic room through lite's geometry
    assert grids.ndim == 4 and len(grids) > 500
    assert np.array_equal(grids, registrar.calibration_grids())  # the same every time
    scales, check = inference._split_calibration(grids)
    fp32 = FusedInferenceNet(registrar.extractor.model, precision='fp32')
    int8 = QuantizedInferenceNet(fp32, scales)
    with torch.inference_mode():
        reference, quantized = fp32(check), int8(check)
        # the longitude wrap is kept: a roll of the input by whole cells changes nothing
        rolled = int8(torch.roll(check[:64], shifts=5, dims=-1))
    cosine = F.cosine_similarity(quantized, reference, dim=1)
    assert cosine.min() >= inference.INT8_MIN_COSINE and cosine.median() > 0.999
    torch.testing.assert_close(rolled, quantized[:64], atol=2e-2, rtol=0)
    assert torch.allclose(quantized.norm(dim=1), torch.ones(len(check)), atol=1e-5)
    with pytest.raises(ValueError, match='shape'):
        int8(check[:, :, :, :-1])
    with pytest.raises(ValueError, match='float32 twin'):
        QuantizedInferenceNet(FusedInferenceNet(registrar.extractor.model, precision='bf16'),
                              scales)


def test_int8_needs_calibration_and_registers_with_it():
    net = _trained_like(NETWORKS['fast']())
    with pytest.raises(ValueError, match='calibration'):
        fuse_for_inference(net, 'int8')
    registrar = _lite_registrar('int8')
    assert isinstance(registrar.extractor.runner, QuantizedInferenceNet)
    source, target, T_true = registrar_pair()
    result = registrar.register(source, target)
    error = np.linalg.inv(T_true) @ result.transformation
    angle = np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1)))
    assert angle < 2.0 and np.linalg.norm(error[:3, 3]) < 0.05


def registrar_pair():
    from vrhcf_core.registrar import synthetic_room_pair

    return synthetic_room_pair(seed=3)  # not the calibration room (seed 0)
