"""The 3DCCN network (shapes, circularity, determinism) and its safetensors weights files."""
import dataclasses
import json
import pickle

import pytest
from safetensors.torch import save_file
import torch

from vrhcf_core.config import RegistrationConfig
from vrhcf_core.network import CylindricalConvNet, build_network, network_for
from vrhcf_core.weights import (
    FORMAT_VERSION,
    WeightsError,
    has_shipped_weights,
    load_weights,
    save_weights,
    shipped_weights_path,
)

_PAPER_CONFIG = RegistrationConfig.preset('paper')
PAPER = dict(grid=_PAPER_CONFIG.voxel_grid.grid, channels_3d=_PAPER_CONFIG.network.channels_3d,
             channels_2d=_PAPER_CONFIG.network.channels_2d,
             descriptor_dim=_PAPER_CONFIG.network.descriptor_dim)
# The `fast` preset's network (config.py): 8 x 8 x 24 grid, ~40 k parameters.
FAST = dict(grid=(8, 8, 24), channels_3d=(8, 16, 32), channels_2d=(32, 32), descriptor_dim=32)
# Small enough to keep the file-format tests fast; has a linear head like the paper net.
SMALL = dict(grid=(5, 6, 8), channels_3d=(4, 8), channels_2d=(8, 8, 8, 8), descriptor_dim=16)


def make(config, seed=0):
    torch.manual_seed(seed)
    return CylindricalConvNet(**config).eval()


def random_grids(config, batch, seed=1):
    generator = torch.Generator().manual_seed(seed)
    return torch.rand((batch, *config['grid']), generator=generator)  # (B, R, Lat, Lon)


@pytest.fixture(scope='module')
def paper_net():
    return make(PAPER)


@pytest.fixture
def small_file(tmp_path):
    model = make(SMALL)
    path = save_weights(model, tmp_path / 'small.safetensors', metadata={'epochs': 3})
    return model, path


# ---------------------------------------------------------------- network shapes and size

# The authors' SCNN(inchan=1, dim=64) (module/SphericalCNN.py in GuiyuZhao/VRHCF), layer by
# layer: (out, in, kernel...) of every convolution and the 2D dilations its stride bookkeeping
# produces. The total parameter count is not compared: their SphereNet also holds unused modules.
AUTHORS_3D = [(8, 1), (16, 8), (32, 16), (64, 32), (64, 64), (128, 64), (128, 128)]
AUTHORS_2D = [((256, 128, 3, 3), 1), ((256, 256, 3, 3), 2), ((128, 256, 3, 3), 2),
              ((128, 128, 3, 3), 4), ((64, 128, 2, 2), 4), ((64, 64, 2, 2), 8),
              ((64, 64, 2, 2), 16)]


def test_paper_net_follows_the_authors_layer_list(paper_net):
    shapes_3d = [tuple(block.conv.weight.shape) for block in paper_net.blocks_3d]
    assert shapes_3d == [(out, cin, 3, 3, 3) for out, cin in AUTHORS_3D]
    layers_2d = [(tuple(block.conv.weight.shape), block.conv.dilation[0])
                 for block in paper_net.blocks_2d]
    assert layers_2d == AUTHORS_2D
    assert [block.norm is not None for block in paper_net.blocks_2d] == [True] * 6 + [False]
    assert all(not block.norm.affine for block in paper_net.blocks_3d)
    assert paper_net.latitude_head is None  # max-pool over (Lat, Lon), as SphereNet


def test_fast_net_output_is_unit_descriptors():
    model = make(FAST)
    with torch.inference_mode():
        descriptors = model(random_grids(FAST, 5))
    assert descriptors.shape == (5, 32)
    assert torch.isfinite(descriptors).all()
    torch.testing.assert_close(descriptors.norm(dim=1), torch.ones(5))
    assert model.num_parameters() < 100_000


def test_zero_grid_gives_finite_descriptor():
    model = make(FAST)
    with torch.inference_mode():
        descriptors = model(torch.zeros(2, *FAST['grid']))
    assert torch.isfinite(descriptors).all()


@pytest.mark.parametrize('num_radial', [1, 2, 4, 9, 13])
def test_radial_axis_collapses_for_any_radial_count(num_radial):
    config = dict(FAST, grid=(num_radial, 6, 12))
    model = make(config)
    with torch.inference_mode():
        assert model.features(random_grids(config, 2)).shape == (2, 32, 6, 12)


def test_builds_from_a_network_config_dataclass():
    @dataclasses.dataclass(frozen=True)
    class NetworkConfig:
        grid: tuple
        channels_3d: tuple
        channels_2d: tuple
        descriptor_dim: int

    config = NetworkConfig(**FAST)
    a = CylindricalConvNet(**dataclasses.asdict(config))
    b = CylindricalConvNet.from_config(config)
    assert a.architecture_signature() == b.architecture_signature()
    assert a.architecture_signature() == {
        'type': 'CylindricalConvNet', 'grid': [8, 8, 24], 'channels_3d': [8, 16, 32],
        'channels_2d': [32, 32], 'descriptor_dim': 32}
    json.dumps(a.architecture_signature())



def test_build_network_unpacks_the_stage_config():
    config = RegistrationConfig.preset('fast')
    model = build_network(config.network, grid=config.voxel_grid.grid)
    assert model.architecture_signature() == {
        'type': 'CylindricalConvNet', 'grid': [8, 8, 24], 'channels_3d': [8, 16, 32],
        'channels_2d': [32, 32], 'descriptor_dim': 32, 'input_transform': 'sqrt',
        'pooling': 'longitude'}
    assert network_for(config).architecture_signature() == model.architecture_signature()
    paper = RegistrationConfig.preset('paper')
    assert network_for(paper).grid == (15, 20, 40)  # (R, Lat, Lon) from the voxel grid


@pytest.mark.parametrize('bad, field', [
    (dict(grid=(7, 12)), 'grid'),
    (dict(grid=(7, 0, 24)), 'grid'),
    (dict(channels_3d=()), 'channels_3d'),
    (dict(channels_2d=(32, -1)), 'channels_2d'),
    (dict(descriptor_dim=0), 'descriptor_dim'),
    (dict(grid=(30, 12, 24)), 'num_radial'),
])
def test_rejects_bad_configuration(bad, field):
    with pytest.raises(ValueError, match=field):
        CylindricalConvNet(**dict(FAST, **bad))


def test_rejects_wrong_input_shape_and_dtype():
    model = make(FAST)
    with pytest.raises(ValueError, match=r'\(B, 8, 8, 24\)'):
        model(torch.zeros(2, 8, 24, 8))
    with pytest.raises(ValueError, match='floating point'):
        model(torch.zeros(2, 8, 8, 24, dtype=torch.int64))


def test_float64_input_is_accepted():
    model = make(FAST)
    x = random_grids(FAST, 2)
    with torch.inference_mode():
        torch.testing.assert_close(model(x.double()), model(x))


def test_gradients_reach_every_parameter():
    model = make(SMALL).train()
    anchors, positives = model(random_grids(SMALL, 4)), model(random_grids(SMALL, 4, seed=2))
    loss = -(anchors * positives).sum(dim=1).mean()
    loss.backward()
    for name, parameter in model.named_parameters():
        assert parameter.grad is not None and parameter.grad.abs().sum() > 0, name


# ---------------------------------------------------------------- circularity

@pytest.mark.parametrize('config', [FAST, SMALL, dict(SMALL, pooling='longitude')],
                         ids=['fast', 'small', 'small-longitude-pooling'])
@pytest.mark.parametrize('shift', [1, 3, -5])
def test_rolling_longitude_rolls_the_feature_map(config, shift):
    model = make(config)
    x = random_grids(config, 3)
    rolled = torch.roll(x, shifts=shift, dims=3)
    with torch.inference_mode():
        features, features_rolled = model.features(x), model.features(rolled)
        descriptor, descriptor_rolled = model(x), model(rolled)
    torch.testing.assert_close(features_rolled, torch.roll(features, shifts=shift, dims=3),
                               rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(descriptor_rolled, descriptor, rtol=1e-4, atol=1e-5)


def test_paper_net_is_circular_in_longitude(paper_net):
    x = random_grids(PAPER, 1)
    with torch.inference_mode():
        features = paper_net.features(x)
        rolled = paper_net.features(torch.roll(x, shifts=7, dims=3))
    torch.testing.assert_close(rolled, torch.roll(features, shifts=7, dims=3),
                               rtol=1e-4, atol=1e-4)


def test_latitude_flip_is_not_an_invariance():
    model = make(FAST)
    x = random_grids(FAST, 4)
    with torch.inference_mode():
        descriptor = model(x)
        flipped = model(torch.flip(x, dims=[2]))
    assert (descriptor - flipped).abs().max() > 1e-3


def test_longitude_pooling_keeps_latitude_in_the_descriptor(monkeypatch):
    """Max over the whole map forgets where a feature sits in latitude; 'longitude' pooling
    keeps it: one feature map and its latitude-reversed copy give one descriptor with 'lat_lon'
    pooling and two different ones with 'longitude' pooling."""
    plain, latitude = make(SMALL).eval(), make(dict(SMALL, pooling='longitude')).eval()
    num_latitude = SMALL['grid'][1]
    feature_map = torch.rand(1, SMALL['descriptor_dim'], num_latitude, SMALL['grid'][2],
                             generator=torch.Generator().manual_seed(0))
    maps = {'up': feature_map, 'down': feature_map.flip(2)}
    with torch.inference_mode():
        out = {}
        for name, model in (('plain', plain), ('latitude', latitude)):
            for which, fmap in maps.items():
                monkeypatch.setattr(model, 'features', lambda x, fmap=fmap: fmap)
                out[name, which] = model(torch.zeros(1, *SMALL['grid']))
    torch.testing.assert_close(out['plain', 'up'], out['plain', 'down'])
    assert (out['latitude', 'up'] - out['latitude', 'down']).abs().max() > 1e-3
    assert latitude.architecture_signature()['pooling'] == 'longitude'
    assert 'pooling' not in plain.architecture_signature()
    with pytest.raises(ValueError, match='pooling'):
        make(dict(SMALL, pooling='mean'))


def test_latitude_is_not_circular():
    model = make(FAST)
    x = random_grids(FAST, 2)
    with torch.inference_mode():
        features = model.features(x)
        rolled = model.features(torch.roll(x, shifts=1, dims=2))
    assert (rolled - torch.roll(features, shifts=1, dims=2)).abs().max() > 1e-3


# ---------------------------------------------------------------- determinism

def test_same_seed_same_network_and_output():
    x = random_grids(FAST, 4)
    with torch.inference_mode():
        first, second = make(FAST, seed=7)(x), make(FAST, seed=7)(x)
        other = make(FAST, seed=8)(x)
    assert torch.equal(first, second)
    assert not torch.equal(first, other)


# ---------------------------------------------------------------- weights files

def test_round_trip_gives_identical_outputs(tmp_path):
    source = make(SMALL, seed=3)
    source.train()
    with torch.no_grad():  # move the BatchNorm running statistics away from their init
        source(random_grids(SMALL, 8, seed=5))
    source.eval()
    path = save_weights(source, tmp_path / 'sub' / 'w.safetensors',
                        metadata={'preset': 'small', 'epochs': 12, 'recall': 0.5})
    target = make(SMALL, seed=4)
    metadata = load_weights(target, path)
    x = random_grids(SMALL, 6)
    with torch.inference_mode():
        assert torch.equal(source(x), target(x))
    for name, tensor in source.state_dict().items():
        assert torch.equal(tensor, target.state_dict()[name]), name
    assert metadata['preset'] == 'small'
    assert metadata['epochs'] == '12'
    assert metadata['recall'] == '0.5'
    assert metadata['vrhcf_format_version'] == str(FORMAT_VERSION)
    assert json.loads(metadata['vrhcf_architecture']) == source.architecture_signature()
    assert list(tmp_path.joinpath('sub').iterdir()) == [path]  # no temporary files left


def test_missing_file(tmp_path):
    path = tmp_path / 'nope.safetensors'
    with pytest.raises(WeightsError, match='not found') as info:
        load_weights(make(SMALL), path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize('keep', [0, 5, 40, 0.5, -1], ids=['empty', 'len', 'header', 'half',
                                                          'last-byte'])
def test_truncated_file(small_file, keep):
    model, path = small_file
    data = path.read_bytes()
    cut = int(len(data) * keep) if isinstance(keep, float) else (keep if keep >= 0
                                                                else len(data) + keep)
    path.write_bytes(data[:cut])
    with pytest.raises(WeightsError, match='truncated') as info:
        load_weights(make(SMALL), path)
    assert str(path) in str(info.value)


def test_garbage_file(tmp_path):
    path = tmp_path / 'noise.safetensors'
    path.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(WeightsError, match='not a valid safetensors') as info:
        load_weights(make(SMALL), path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize('writer', ['pickle', 'torch.save'])
def test_pickle_is_refused_and_never_unpickled(tmp_path, monkeypatch, writer):
    model = make(SMALL)
    path = tmp_path / 'checkpoint.pth'
    if writer == 'pickle':
        path.write_bytes(pickle.dumps({k: v.numpy() for k, v in model.state_dict().items()}))
    else:
        torch.save(model.state_dict(), path)

    def forbidden(*args, **kwargs):
        raise AssertionError('a pickle was loaded')

    monkeypatch.setattr(torch, 'load', forbidden)
    monkeypatch.setattr(pickle, 'load', forbidden)
    monkeypatch.setattr(pickle, 'loads', forbidden)
    with pytest.raises(WeightsError, match='pickle') as info:
        load_weights(make(SMALL), path)
    assert str(path) in str(info.value)


def test_architecture_mismatch_names_the_fields(small_file):
    _, path = small_file
    other = make(dict(SMALL, channels_2d=(8, 8, 8, 16), descriptor_dim=8))
    with pytest.raises(WeightsError) as info:
        load_weights(other, path)
    message = str(info.value)
    assert str(path) in message
    assert 'channels_2d' in message and 'descriptor_dim' in message
    assert 'grid' not in message


def test_tensor_shape_mismatch_names_the_tensor(tmp_path):
    model = make(SMALL)
    tensors = {k: v.clone() for k, v in model.state_dict().items()}
    tensors['blocks_2d.0.conv.weight'] = torch.zeros(8, 8, 2, 2)
    path = tmp_path / 'bad_shape.safetensors'
    save_file(tensors, str(path))  # no architecture metadata: only the tensor check can tell
    with pytest.raises(WeightsError, match='shape mismatch') as info:
        load_weights(make(SMALL), path)
    assert 'blocks_2d.0.conv.weight' in str(info.value)
    assert str(path) in str(info.value)


def test_missing_and_unexpected_tensors_are_named(tmp_path):
    tensors = {k: v.clone() for k, v in make(SMALL).state_dict().items()}
    del tensors['blocks_3d.1.conv.bias']
    tensors['extra.weight'] = torch.zeros(3)
    path = tmp_path / 'bad_keys.safetensors'
    save_file(tensors, str(path))
    with pytest.raises(WeightsError) as info:
        load_weights(make(SMALL), path)
    message = str(info.value)
    assert 'missing tensors blocks_3d.1.conv.bias' in message
    assert 'unexpected tensors extra.weight' in message


def test_newer_format_version_is_refused(tmp_path):
    model = make(SMALL)
    path = save_weights(model, tmp_path / 'w.safetensors', metadata={})
    tensors = {k: v.clone() for k, v in model.state_dict().items()}
    save_file(tensors, str(path), metadata={'vrhcf_format_version': '99'})
    with pytest.raises(WeightsError, match='format version 99'):
        load_weights(model, path)


def test_shipped_weights_paths():
    path = shipped_weights_path('fast')
    assert path.name == 'fast.safetensors'
    assert path.parent.name == 'weights' and path.parent.parent.name == 'vrhcf_core'
    assert has_shipped_weights('no-such-preset') is False
    for bad in ('../fast', 'a/b', '', None):
        with pytest.raises(ValueError, match='preset'):
            shipped_weights_path(bad)
