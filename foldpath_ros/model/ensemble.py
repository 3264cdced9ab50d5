"""
Test-time ensemble over re-drawn clouds: one network, K samplings of the same part.

The network sees P points of a part; which P moves its paths by millimetres to centimetres
(issue 12: the largest cuboids' matched F swung 0.38-0.97 with the scan's seed). Its queries
keep their identity across samplings (on the card's test parts one query's path moves by a
median 5.5 mm on cuboids, 11 mm on shelves, between two clouds of a part, while the nearest
other query lies 20-35 cm away), so the K predictions of one query can be averaged pose by
pose: a trimmed mean, every member farther than ``trim`` (mean distance over the path) from
the members' per-pose median left out, so that a query that jumped to another stroke in one
member does not drag the mean between two strokes. Its confidence is the members' mean.

Every member is planned in one network frame (one centring, one canonical yaw: the
caller's), so pose ``t`` of query ``j`` means the same in all of them.
"""
import torch

#: Members farther than this from a query's per-pose median path (mean distance over the
#: path, network units: about 2 cm at the procedural scale) are left out of its mean.
DEFAULT_TRIM = 0.02


def combine_members(poses, confidences, trim=DEFAULT_TRIM):
    """
    Return ``(poses [N, T, 6], confidences [N])``: K members' predictions combined per query.

    ``poses`` [K, N, T, 6] (positions, unit directions; a query skipped in every member may be
    NaN throughout), ``confidences`` [K, N]. Positions: the mean of the members within
    ``trim`` of the per-pose median (all members where none is); directions: the same
    members' mean, normalised; confidences: the mean over all members.
    """
    if poses.dim() != 4 or poses.shape[-1] != 6:
        raise ValueError(f'poses must have shape [K, N, T, 6], got {list(poses.shape)}')
    if confidences.shape != poses.shape[:2]:
        raise ValueError(f'confidences must have shape {list(poses.shape[:2])}, '
                         f'got {list(confidences.shape)}')
    if not trim > 0:
        raise ValueError(f'trim must be positive, got {trim}')
    positions = poses[..., :3]  # (K, N, T, 3)
    median = positions.quantile(0.5, dim=0)  # (N, T, 3); even K: the middle two averaged
    distance = (positions - median).norm(dim=-1).mean(dim=-1)  # (K, N)
    weights = (distance <= trim).to(poses.dtype)  # (K, N); NaN distances are False
    weights[:, weights.sum(0) == 0] = 1.0
    weights = weights / weights.sum(0, keepdim=True)  # (K, N), columns sum to 1
    combined = torch.einsum('kn,kntc->ntc', weights, poses)  # (N, T, 6)
    directions = torch.nn.functional.normalize(combined[..., 3:], dim=-1)
    return torch.cat([combined[..., :3], directions], dim=-1), confidences.mean(dim=0)


@torch.no_grad()
def predict_ensemble(model, clouds, s, confidence_threshold=None, trim=DEFAULT_TRIM):
    """
    Return ``(poses [1, N, T, 6], confidences [1, N])`` of ``model`` on K clouds of one part.

    ``clouds`` [K, P, 3], normalised, in one network frame. Like ``FoldPath.predict``: the
    path head runs only for queries whose mean confidence is >= ``confidence_threshold``
    (every query when None), in every member; the others' poses are NaN.
    """
    if clouds.dim() != 3 or clouds.shape[0] < 1:
        raise ValueError(f'clouds must have shape [K, P, 3], got {list(clouds.shape)}')
    return decode_ensemble(model, model.prototypes(clouds), s, confidence_threshold, trim)


@torch.no_grad()
def decode_ensemble(model, prototypes, s, confidence_threshold=None, trim=DEFAULT_TRIM):
    """
    Return :func:`predict_ensemble`'s result from the members' prototypes [K, N, C].

    For a caller that samples the same paths at more than one ``s`` (``model.density``): the
    encoder and decoder then run once per member.
    """
    member_confidences = model.confidence_head(prototypes).sigmoid()  # (K, N)
    members, queries, width = prototypes.shape
    steps = s.shape[-1]
    mean_confidence = member_confidences.mean(dim=0)  # (N,)
    kept = (torch.ones_like(mean_confidence, dtype=torch.bool) if confidence_threshold is None
            else mean_confidence >= confidence_threshold)  # (N,)
    out = prototypes.new_full((queries, steps, 6), float('nan'))
    if kept.any():
        selected = prototypes[:, kept].reshape(1, -1, width)  # (1, K * n, C)
        kept_poses = model.head(selected, s)[0].reshape(members, -1, steps, 6)  # (K, n, T, 6)
        out[kept], _ = combine_members(kept_poses, member_confidences[:, kept], trim)
    return out.unsqueeze(0), mean_confidence.unsqueeze(0)


def part_decoder(model, prototypes, confidence_threshold=None, trim=DEFAULT_TRIM):
    """
    Return ``decode(s) -> (poses [1, N, T, 6], confidences [1, N])`` of one part's K clouds.

    ``prototypes`` [K, N, C] (``model.prototypes`` of the K clouds, computed once by the
    caller): K > 1 combines the members (:func:`decode_ensemble`), one cloud is the network's
    own :meth:`~foldpath_ros.model.foldpath.FoldPath.decode`. For a caller that samples the
    paths at more than one ``s`` (``model.density``).
    """
    if len(prototypes) > 1:
        return lambda s: decode_ensemble(model, prototypes, s, confidence_threshold, trim)
    return lambda s: tuple(model.decode(prototypes, s, confidence_threshold))
