"""
The test-time ensemble (``foldpath_ros.model.ensemble``), the planner's and eval's use of it.

One network's predictions for several samplings of a part, combined per query.
"""
import json

from checkpoints import write_tiny_checkpoint
from foldpath_ros import cli
from foldpath_ros.data.parts import make_part
from foldpath_ros.data.surface import sample_surface
from foldpath_ros.model.checkpoint import load_checkpoint
from foldpath_ros.model.ensemble import combine_members, DEFAULT_TRIM, predict_ensemble
from foldpath_ros.planner import Planner, PlannerSettings
import numpy as np
import pytest
import torch


def _members(count=5, queries=3, steps=10, seed=0):
    """Return [K, N, T, 6] poses: one path per query, each member within 2 mm of it."""
    generator = torch.Generator().manual_seed(seed)
    base = torch.randn(1, queries, steps, 3, generator=generator)  # (1, N, T, 3)
    jitter = 0.002 * torch.randn(count, queries, steps, 3, generator=generator)
    positions = base + jitter  # (K, N, T, 3)
    noise = 0.05 * torch.randn(count, queries, steps, 3, generator=generator)
    directions = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, -1.0]) + noise, dim=-1)
    return torch.cat([positions, directions], dim=-1)


def test_agreeing_members_average_to_their_mean():
    poses = _members()
    confidences = torch.rand(5, 3, generator=torch.Generator().manual_seed(1))
    combined, confidence = combine_members(poses, confidences)
    assert combined.shape == (3, 10, 6) and confidence.shape == (3,)
    assert torch.allclose(combined[..., :3], poses[..., :3].mean(0), atol=1e-6)
    assert torch.allclose(combined[..., 3:].norm(dim=-1), torch.ones(3, 10), atol=1e-6)
    assert torch.allclose(confidence, confidences.mean(0))


def test_a_member_on_another_stroke_is_left_out_of_the_mean():
    poses = _members()
    jumped = poses.clone()
    jumped[2, 1, :, :3] += torch.tensor([0.3, 0.0, 0.0])  # query 1 of member 2: elsewhere
    combined, _ = combine_members(jumped, torch.full((5, 3), 0.9))
    others = poses[[0, 1, 3, 4], 1, :, :3].mean(0)
    assert torch.allclose(combined[1, :, :3], others, atol=1e-6)
    # the other queries keep every member
    assert torch.allclose(combined[0, :, :3], poses[:, 0, :, :3].mean(0), atol=1e-6)
    # an untrimmed mean would sit 6 cm off the stroke
    assert (poses[:, 1, :, :3].mean(0) + torch.tensor([0.06, 0, 0]) -
            jumped[:, 1, :, :3].mean(0)).abs().max() < 1e-5


def test_members_that_all_disagree_are_all_kept():
    poses = _members(count=2)
    poses[1, :, :, :3] += 1.0  # two members 1.7 apart: both beyond trim of their median
    combined, _ = combine_members(poses, torch.ones(2, 3))
    assert torch.allclose(combined[..., :3], poses[..., :3].mean(0), atol=1e-6)


@pytest.mark.parametrize('poses,confidences,trim,message', [
    (torch.zeros(3, 10, 6), torch.zeros(3), DEFAULT_TRIM, 'poses must have shape'),
    (torch.zeros(2, 3, 10, 6), torch.zeros(3), DEFAULT_TRIM, 'confidences must have shape'),
    (torch.zeros(2, 3, 10, 6), torch.zeros(2, 3), 0.0, 'trim must be positive'),
])
def test_combine_rejects_bad_shapes(poses, confidences, trim, message):
    with pytest.raises(ValueError, match=message):
        combine_members(poses, confidences, trim)


@pytest.fixture(scope='module')
def tiny(tmp_path_factory):
    """Return the loaded tiny random-weight checkpoint and its path."""
    path = write_tiny_checkpoint(tmp_path_factory.mktemp('ensemble_ckpt'))
    return load_checkpoint(path), path


def test_one_member_or_identical_members_give_the_single_prediction(tiny):
    model = tiny[0].model
    torch.manual_seed(3)
    cloud = torch.rand(1, 256, 3) - 0.5
    s = torch.linspace(-1, 1, 12)
    single_poses, single_confidences = model.predict(cloud, s)
    for clouds in (cloud, cloud.expand(3, -1, -1)):
        poses, confidences = predict_ensemble(model, clouds, s)
        assert torch.allclose(poses, single_poses, atol=1e-5)
        assert torch.allclose(confidences, single_confidences, atol=1e-6)


def test_the_threshold_applies_to_the_mean_confidence(tiny):
    model = tiny[0].model
    torch.manual_seed(4)
    clouds = torch.rand(3, 256, 3) - 0.5
    s = torch.linspace(-1, 1, 12)
    _, confidences = predict_ensemble(model, clouds, s)
    threshold = float(confidences[0].median())
    poses, kept_confidences = predict_ensemble(model, clouds, s, confidence_threshold=threshold)
    assert torch.equal(kept_confidences, confidences)
    kept = ~poses[0, :, 0, 0].isnan()
    assert torch.equal(kept, confidences[0] >= threshold)
    everything, _ = predict_ensemble(model, clouds, s)
    assert torch.allclose(poses[0, kept], everything[0, kept], atol=1e-5)
    with pytest.raises(ValueError, match='clouds must have shape'):
        predict_ensemble(model, clouds[0], s)


@pytest.fixture(scope='module')
def shelf_points():
    """Return 3000 points on a procedural shelf (metres)."""
    part = make_part('shelves', 2)
    return sample_surface(part.mesh.vertices, part.mesh.faces, 3000, np.random.default_rng(1))


def test_planner_samplings_differ_and_the_first_is_the_single_one(tiny, shelf_points):
    planner = Planner.from_checkpoint(tiny[1])
    _, _, single = planner.network_input(shelf_points)
    _, _, members = planner.network_input(shelf_points, members=3)
    assert single.shape == (1, 256, 3) and members.shape == (3, 256, 3)
    assert torch.equal(members[0], single[0])
    assert not torch.equal(members[1], members[0]) and not torch.equal(members[2], members[1])
    _, _, again = planner.network_input(shelf_points, members=3)
    assert torch.equal(again, members)  # seeded: the same plan for the same cloud


def test_planner_plans_with_the_ensemble_and_records_it(tiny, shelf_points):
    planner = Planner.from_checkpoint(tiny[1])
    one = planner.plan(shelf_points, PlannerSettings(confidence_threshold=0.0, ensemble_clouds=1,
                                                     retime_workers=1))
    four = planner.plan(shelf_points, PlannerSettings(confidence_threshold=0.0,
                                                      ensemble_clouds=4, retime_workers=1))
    assert four.settings.ensemble_clouds == 4 and one.settings.ensemble_clouds == 1
    assert len(four.paths) > 0
    # same queries, moved by the other samplings: the confidences differ, not wildly
    first, second = np.sort(one.confidences), np.sort(four.confidences)
    assert len(first) == len(second) and not np.allclose(first, second)
    assert np.abs(first - second).max() < 0.5
    with pytest.raises(ValueError, match='ensemble_clouds must be an integer'):
        PlannerSettings(ensemble_clouds=0)


def test_eval_ensemble_option(tmp_path, tiny):
    data = tmp_path / 'data'
    assert cli.main(['gen-data', '--category', 'cuboids', '--num', '4', '--seed', '0',
                     '--out', str(data), '--test-fraction', '0.5', '--no-progress']) == 0
    reports = {}
    for count in (1, 3):
        out = tmp_path / f'eval{count}'
        assert cli.main(['eval', '--checkpoint', str(tiny[1]), '--data', str(data),
                         '--out', str(out), '--no-progress', '--no-coverage',
                         '--no-figures', '--ensemble', str(count)]) == 0
        reports[count] = json.loads((out / 'report.json').read_text())
    assert reports[1]['settings']['ensemble'] == 1 and reports[3]['settings']['ensemble'] == 3
    one, three = (reports[count]['categories']['cuboids'] for count in (1, 3))
    assert one['samples'] == three['samples'] == 2
    assert three['predictions'] == one['predictions'] == 16
    assert cli.main(['eval', '--checkpoint', str(tiny[1]), '--data', str(data), '--out',
                     str(tmp_path / 'bad'), '--no-progress', '--ensemble', '0']) != 0
