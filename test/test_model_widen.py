"""Widening a trained FoldPath (foldpath_ros/model/widen.py, ``foldpath widen``)."""
import json

from checkpoints import TINY_MODEL, write_tiny_checkpoint
from foldpath_ros.cli import main
from foldpath_ros.model.checkpoint import load_checkpoint
from foldpath_ros.model.config import model_config_from_dict
from foldpath_ros.model.foldpath import build_model
from foldpath_ros.model.widen import widen_model, WidenError
import pytest
import torch

# Heads of every kind, the path head's conditioning both ways, an FP level in the encoder.
SOURCE = dict(TINY_MODEL, encoder=dict(TINY_MODEL['encoder'], propagation=[[32, 16]]))
HEADS = [
    {'kind': 'implicit', 'activation': 'finer', 'conditioning': 'modulation', 'num_layers': 3},
    {'kind': 'implicit', 'activation': 'relu', 'conditioning': 'modulation'},
    {'kind': 'implicit', 'activation': 'siren', 'conditioning': 'concat'},
    {'kind': 'pathwise', 'pathwise_waypoints': 5},
]
# Each widening doubles some widths: all of them, only the transformer, only the head.
WIDENINGS = {
    'all': {'width': 64, 'decoder': {'ffn_dim': 64}, 'head': {'hidden_dim': 64},
            'propagation': [[32, 32]]},
    'transformer': {'width': 64, 'decoder': {'ffn_dim': 64}},
    'head': {'head': {'hidden_dim': 64}},
}


def config(head, widening=None):
    """Return the FoldPathConfig of SOURCE with ``head`` and a ``widening`` of WIDENINGS."""
    document = json.loads(json.dumps(dict(SOURCE, head={**SOURCE['head'], **head})))
    for key, value in (widening or {}).items():
        if key == 'propagation':
            document['encoder']['propagation'] = value
        elif isinstance(value, dict):
            document[key].update(value)
        else:
            document[key] = value
    return model_config_from_dict(document)


def trained_like(head, seed=0):
    """
    Return a float64 source model whose weights are not the initial ones (biases non-zero).

    Float64, so that what is compared is the widening, not float32 rounding amplified by a
    sine head's w0 (about 5e-5 on these random weights).
    """
    torch.manual_seed(seed)
    model = build_model(config(head))
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.add_(0.05 * torch.randn_like(parameter))
    return model.double().eval()


def cloud(seed=0):
    """Return a random float64 cloud [2, 256, 3] in [-0.5, 0.5]^3."""
    return torch.rand(2, 256, 3, generator=torch.Generator().manual_seed(seed),
                      dtype=torch.float64) - 0.5


@pytest.mark.parametrize('head', HEADS, ids=lambda h: '-'.join(map(str, h.values())))
@pytest.mark.parametrize('widening', sorted(WIDENINGS))
def test_widened_network_computes_the_same_poses_and_confidences(head, widening):
    source = trained_like(head)
    target_config = config(head, WIDENINGS[widening])
    wide = widen_model(source, target_config, seed=3)
    assert wide.config == target_config
    s = torch.linspace(-1, 1, 16)
    with torch.no_grad():
        poses, confidences = source(cloud(), s)
        wide_poses, wide_confidences = wide(cloud(), s)
        prototypes = wide.prototypes(cloud())
    torch.testing.assert_close(wide_poses, poses, atol=1e-10, rtol=1e-9)
    torch.testing.assert_close(wide_confidences, confidences, atol=1e-10, rtol=1e-9)
    assert sum(p.numel() for p in wide.parameters()) > sum(p.numel() for p in source.parameters())
    if target_config.width > source.config.width:  # prototypes: each old channel twice
        torch.testing.assert_close(prototypes[..., 0::2], prototypes[..., 1::2])
        with torch.no_grad():
            torch.testing.assert_close(prototypes[..., 0::2], source.prototypes(cloud()),
                                       atol=1e-10, rtol=1e-9)


def test_copies_of_a_channel_learn_apart_from_the_first_step():
    head = HEADS[0]
    wide = widen_model(trained_like(head), config(head, WIDENINGS['all']), seed=0).train()
    poses, confidences = wide(cloud(), torch.linspace(-1, 1, 16))
    (poses.square().mean() + confidences.mean()).backward()
    for name in ('decoder.layers.layers.0.linear1.weight', 'head.layers.1.weight',
                 'confidence_head.mlp.0.weight', 'encoder.output_proj.weight'):
        weight = dict(wide.named_parameters())[name]
        # the two copies of every old output channel hold the same weights...
        torch.testing.assert_close(weight.detach()[0::2].sum(1), weight.detach()[1::2].sum(1))
        # ...and get different gradients (a split with equal halves would not), except a
        # unit that no input activates (a ReLU at zero: no gradient for either copy)
        gap = (weight.grad[0::2] - weight.grad[1::2]).abs().amax(dim=1)
        live = weight.grad[0::2].abs().amax(dim=1) + weight.grad[1::2].abs().amax(dim=1) > 0
        assert int(live.sum()) >= len(live) // 2, name
        assert bool((gap[live] > 1e-9).all()), name


def test_the_split_is_seeded():
    head = HEADS[0]
    source = trained_like(head)
    first = widen_model(source, config(head, WIDENINGS['all']), seed=1).state_dict()
    again = widen_model(source, config(head, WIDENINGS['all']), seed=1).state_dict()
    other = widen_model(source, config(head, WIDENINGS['all']), seed=2).state_dict()
    name = 'head.output.weight'
    assert torch.equal(first[name], again[name]) and not torch.equal(first[name], other[name])


@pytest.mark.parametrize('change, message', [
    ({'width': 96}, 'only widths that stay or double'),
    ({'decoder': {'num_layers': 2}}, 'decoder.num_layers'),
    ({'decoder': {'num_heads': 4}}, 'decoder.num_heads'),
    ({'head': {'omega0': 10.0}}, 'head.omega0'),
    ({'num_queries': 16}, 'num_queries'),
])
def test_anything_but_a_doubling_of_widths_is_refused(change, message):
    head = HEADS[0]
    with pytest.raises(WidenError, match=message):
        widen_model(trained_like(head), config(head, change))


def test_cli_writes_a_loadable_checkpoint_that_keeps_the_input_conventions(tmp_path):
    conventions = {'canonical_pose': True, 'centre': 'surface'}
    small = write_tiny_checkpoint(tmp_path, 'small', train_config=conventions)
    wide_yaml = tmp_path / 'wide.yaml'
    wide_yaml.write_text(json.dumps({'model': dict(
        TINY_MODEL, width=64, decoder=dict(TINY_MODEL['decoder'], ffn_dim=64))}))
    out = tmp_path / 'wide.safetensors'
    assert main(['widen', '--checkpoint', str(small), '--config', str(wide_yaml),
                 '--out', str(out)]) == 0
    source, wide = load_checkpoint(small), load_checkpoint(out)
    assert wide.config.width == 64 and wide.canonical_pose and wide.centre == 'surface'
    assert wide.normalization_scale == source.normalization_scale
    assert wide.metadata['widened_from']['max_output_change'] < 1e-4
    points, s = torch.rand(1, 256, 3) - 0.5, torch.linspace(-1, 1, 8)
    with torch.no_grad():
        torch.testing.assert_close(wide.model(points, s)[0], source.model(points, s)[0],
                                   atol=2e-5, rtol=1e-4)


def test_cli_refuses_a_model_set_and_a_narrower_config(tmp_path, capsys):
    small = write_tiny_checkpoint(tmp_path, 'small')
    narrow = tmp_path / 'narrow.yaml'
    narrow.write_text(json.dumps({'model': dict(TINY_MODEL, width=16)}))
    assert main(['widen', '--checkpoint', str(small), '--config', str(narrow),
                 '--out', str(tmp_path / 'x.safetensors')]) != 0
    assert 'stay or double' in capsys.readouterr().err
    assert not (tmp_path / 'x.safetensors').exists()
    assert main(['widen', '--checkpoint', str(tmp_path / 'a.set.json'), '--config', str(narrow),
                 '--out', str(tmp_path / 'y.safetensors')]) != 0
    assert 'model set' in capsys.readouterr().err
