"""
Hungarian matching between predicted paths and ground-truth paths (DETR style).

Every sample has ``N`` predicted paths (queries) and ``G_b <= N`` ground-truth paths, all
sampled at the same ``T`` relative positions ``s``. Following the paper, the ground truth is
padded to ``N`` with zero-score paths whose matching cost is zero, and the permutation that
minimises the summed 3-D point distance is found with the Hungarian algorithm
(``scipy.optimize.linear_sum_assignment``). Padding with zero-cost columns does not change
which queries the real GT paths get, so the solver runs on the rectangular ``(N, G_b)`` block
of real columns: the queries left over are the ones matched to padding (negatives).

The cost of (query ``n``, GT ``g``) is the mean over ``t`` of the Euclidean distance between
predicted and GT positions at ``s_t`` (normalised units); the mean rather than the sum keeps
its scale independent of ``T`` and gives the same assignment. The costs are computed batched
in torch; each sample's assignment is solved on the CPU.

If a sample has more GT paths than queries (``G_b > N``), every query is assigned and the
``G_b - N`` GT paths with the worst fit stay unmatched; :attr:`Match.unmatched_gt` counts them
so the training loop can report it (such a model cannot represent that part).
"""
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
import torch


class MatchingError(ValueError):
    """The matching cost cannot be solved (non-finite predictions or targets)."""


@dataclass
class Match:
    """
    Result of matching one batch.

    Attributes
    ----------
        query_index: list (len B) of int64 tensors ``(M_b,)``, matched query per pair.
        target_index: list (len B) of int64 tensors ``(M_b,)``, matched GT path per pair,
        sorted ascending by query index.
        unmatched_gt: total number of real GT paths left unmatched (only when G_b > N).

    """

    query_index: list
    target_index: list
    unmatched_gt: int = 0

    def batch_indices(self):
        """Return ``(batch_idx, query_idx, target_idx)`` int64 tensors over all pairs ``(M,)``."""
        batch_idx = torch.cat([torch.full_like(q, b) for b, q in enumerate(self.query_index)])
        return batch_idx, torch.cat(self.query_index), torch.cat(self.target_index)


def matching_cost(pred_positions, target_positions):
    """
    Return the batched point-distance cost between every query and every GT path.

    Parameters
    ----------
    pred_positions
        ``(B, N, T, 3)`` predicted positions.
    target_positions
        ``(B, G, T, 3)`` GT positions at the same ``s``.

    Returns
    -------
        ``(B, N, G)`` mean Euclidean distance over the ``T`` samples.

    """
    if pred_positions.shape[0] != target_positions.shape[0] or \
            pred_positions.shape[2:] != target_positions.shape[2:]:
        raise ValueError(f'matching_cost: shapes {tuple(pred_positions.shape)} and '
                         f'{tuple(target_positions.shape)} disagree on B, T or 3')
    batch, queries, steps, _ = pred_positions.shape
    gts = target_positions.shape[1]
    # Distances per s_t between every (query, GT) pair, one T-slice at a time through cdist:
    # (B*T, N, 3) x (B*T, G, 3) -> (B*T, N, G), memory O(B T N G) instead of O(B T N G 3).
    pred = pred_positions.permute(0, 2, 1, 3).reshape(batch * steps, queries, 3)
    target = target_positions.permute(0, 2, 1, 3).reshape(batch * steps, gts, 3)
    distance = torch.cdist(pred, target, compute_mode='donot_use_mm_for_euclid_dist')
    return distance.reshape(batch, steps, queries, gts).mean(dim=1)  # (B, N, G)


@torch.no_grad()
def hungarian_match(pred_positions, target_positions, target_mask):
    """
    Match predicted paths to GT paths per sample by minimum summed point distance.

    Parameters
    ----------
    pred_positions
        ``(B, N, T, 3)`` predicted positions at ``s``.
    target_positions
        ``(B, G, T, 3)`` GT positions at the same ``s`` (padded rows ignored).
    target_mask
        ``(B, G)`` bool, True for real GT paths.

    Returns
    -------
        :class:`Match` with per-sample (query, GT) index pairs.

    Raises
    ------
        MatchingError: a cost over real GT paths is NaN or infinite (names the sample).

    """
    if target_mask.shape != target_positions.shape[:2]:
        raise ValueError(f'hungarian_match: mask {tuple(target_mask.shape)} does not match '
                         f'targets {tuple(target_positions.shape[:2])}')
    cost = matching_cost(pred_positions.detach().float(), target_positions.float())
    cost = cost.cpu().numpy()  # (B, N, G)
    mask = target_mask.cpu().numpy()
    query_index, target_index = [], []
    unmatched = 0
    for b in range(cost.shape[0]):
        real = np.flatnonzero(mask[b])
        if real.size == 0:
            empty = torch.zeros(0, dtype=torch.int64)
            query_index.append(empty)
            target_index.append(empty.clone())
            continue
        block = cost[b][:, real]  # (N, G_b)
        if not np.isfinite(block).all():
            bad = int((~np.isfinite(block)).sum())
            raise MatchingError(
                f'hungarian_match: sample {b} has {bad} non-finite matching costs (NaN or inf '
                'in the predicted or GT positions); the model has diverged or the data is bad')
        rows, cols = linear_sum_assignment(block)
        unmatched += real.size - rows.size
        order = np.argsort(rows)
        query_index.append(torch.as_tensor(rows[order], dtype=torch.int64))
        target_index.append(torch.as_tensor(real[cols[order]], dtype=torch.int64))
    return Match(query_index=query_index, target_index=target_index, unmatched_gt=unmatched)
