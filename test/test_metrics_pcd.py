"""PCD against a direct O(KM) computation and hand-computed cases."""
from foldpath_ros.metrics import pcd
import numpy as np
import pytest


def direct_pcd(pred, gt, weight=0.25):
    """Compute the chamfer from every pairwise squared distance, the slow obvious way."""
    scale = np.array([1, 1, 1, weight, weight, weight])
    squared = (((pred[:, None, :] - gt[None, :, :]) * scale) ** 2).sum(axis=2)  # (M, K)
    return 1e4 * (squared.min(axis=1).mean() + squared.min(axis=0).mean())


def random_poses(rng, count):
    poses = rng.normal(size=(count, 6))
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    return poses


@pytest.mark.parametrize('sizes', [(1, 1), (17, 40), (300, 123)])
def test_matches_direct_computation(sizes):
    rng = np.random.default_rng(sizes[0])
    pred, gt = random_poses(rng, sizes[0]), random_poses(rng, sizes[1])
    assert pcd.pose_chamfer(pred, gt) == pytest.approx(direct_pcd(pred, gt), rel=1e-10)


def test_paths_form_one_set_and_value_is_symmetric():
    rng = np.random.default_rng(7)
    paths = [random_poses(rng, 20) for _ in range(3)]
    gt = [random_poses(rng, 15) for _ in range(2)]
    stacked = np.concatenate(paths)
    assert pcd.pose_chamfer(paths, gt) == pytest.approx(pcd.pose_chamfer(stacked, np.vstack(gt)))
    assert pcd.pose_chamfer(paths, gt) == pytest.approx(pcd.pose_chamfer(gt, paths))
    batched = np.stack(paths)  # (N, T, 6)
    assert pcd.pose_chamfer(batched, gt) == pytest.approx(pcd.pose_chamfer(paths, gt))


def test_hand_computed_values():
    gt = np.array([[0, 0, 0, 0, 0, 1.0]])
    assert pcd.pose_chamfer(gt, gt) == 0.0
    shifted = gt + [0.01, 0, 0, 0, 0, 0]
    # one point each way, squared distance 1e-4 both ways: 1e4 * (1e-4 + 1e-4) = 2
    assert pcd.pose_chamfer(shifted, gt) == pytest.approx(2.0)
    flipped = np.array([[0, 0, 0, 0, 0, -1.0]])
    # direction difference 2, weighted 0.5, squared 0.25 each way: 1e4 * 0.5
    assert pcd.pose_chamfer(flipped, gt) == pytest.approx(5000.0)


def test_bad_inputs():
    with pytest.raises(ValueError, match='predicted poses'):
        pcd.pose_chamfer(np.zeros((4, 3)), np.zeros((4, 6)))
    with pytest.raises(ValueError, match='GT poses'):
        pcd.pose_chamfer(np.zeros((4, 6)), [])
    with pytest.raises(ValueError, match='non-finite'):
        pcd.pose_chamfer(np.full((2, 6), np.nan), np.zeros((4, 6)))
