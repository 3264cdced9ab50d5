"""
Which ``s`` a training step samples its paths at, and how many (``T``).

``T`` follows the longest ground-truth path of the batch (:func:`waypoints_for_length`, from
the ``train.waypoint_spacing_m`` / ``t_min`` / ``t_max`` settings); the ``s`` values are drawn
as ``train.s_sampling`` says (:func:`sample_s`). Both the training step and the held-out
evaluation use them.
"""
import math

import torch

from .targets import path_length

S_SAMPLINGS = ('uniform', 'equispaced', 'noisy')


def sample_s(mode, num_waypoints, generator):
    """Return ``(T,)`` relative positions in ``[-1, 1]`` drawn as ``mode`` says, ascending."""
    if mode == 'equispaced':
        return torch.linspace(-1.0, 1.0, num_waypoints)
    if mode == 'uniform':
        return torch.sort(torch.rand(num_waypoints, generator=generator) * 2.0 - 1.0).values
    if mode == 'noisy':
        base = torch.linspace(-1.0, 1.0, num_waypoints)
        half = 1.0 / max(num_waypoints - 1, 1)
        noise = (torch.rand(num_waypoints, generator=generator) * 2.0 - 1.0) * half
        return torch.sort((base + noise).clamp(-1.0, 1.0)).values
    raise ValueError(f's_sampling must be one of {S_SAMPLINGS}, got {mode!r}')


def longest_path_m(items):
    """Return the longest GT path length of a list of items, in metres."""
    longest = 0.0
    for item in items:
        for path in item['paths']:
            longest = max(longest, path_length(torch.as_tensor(path)) * float(item['scale']))
    return longest


def waypoints_for_length(length_m, config, default):
    """Return T for a batch whose longest GT path is ``length_m`` metres."""
    if config.waypoint_spacing_m is None:
        return default
    wanted = math.ceil(length_m / config.waypoint_spacing_m) + 1
    return int(min(max(wanted, config.t_min), config.t_max))
