#!/usr/bin/env python3
"""
How often a model set's selector names a part's category, on clouds as a scanner gives them.

    python scripts/selector_check.py --model-set models/foldpath_small.set.json \
        --data data/procedural --max-samples 25

For the first test parts of each category it builds the planner's input
(:meth:`foldpath_ros.planner.Planner.network_input`: centring, canonical yaw, farthest-point
sampling) from four clouds of the part, and asks the set's selector (planner defaults:
``category`` auto, ``category_min_probability``):

- ``clean``: 20,000 points sampled uniformly on the surface (the demo cell's scan);
- ``noisy``: the same with 2 mm Gaussian noise on every coordinate;
- ``one view``: only the points on faces turned towards one camera (above, in front and to
  one side of the part; no occlusion), a partial scan;
- ``turned``: the clean cloud turned about the vertical by a random yaw.

It prints, per category and cloud, how often the category's own model planned, how often the
general model did (the selector unsure) and the mean probability the selector gave the true
category, then every cloud handed to another category's model. No plan is retimed, so it
takes a minute or two.
"""
import argparse
import math
import sys

import numpy as np

CLOUDS = ('clean', 'noisy', 'one view', 'turned')
SCAN_POINTS = 20000
NOISE_M = 0.002
VIEW = np.array([0.6, -0.5, 0.62])  # towards the camera: in front, to one side, above


def clouds_of(mesh, rng):
    """Return ``{name: (M, 3) cloud}`` for one part's trimesh ``mesh`` (see the docstring)."""
    import trimesh

    from foldpath_ros.data.canonical import rotation_z

    points, faces = trimesh.sample.sample_surface(mesh, SCAN_POINTS, seed=int(rng.integers(1e9)))
    facing = mesh.face_normals[faces] @ (VIEW / np.linalg.norm(VIEW)) > 0.0
    yaw = rotation_z(rng.uniform(0.0, 2.0 * math.pi))
    return {'clean': points, 'noisy': points + rng.normal(scale=NOISE_M, size=points.shape),
            'one view': points[facing], 'turned': points @ yaw.T}


def main(argv=None):
    """Print the selector's hit rates; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--model-set', required=True, help='X.set.json')
    parser.add_argument('--data', required=True, help='PaintNet-format data set (test split)')
    parser.add_argument('--max-samples', type=int, default=25)
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)

    import torch

    from foldpath_ros.data.paintnet import read_sample, read_split
    from foldpath_ros.planner import Planner

    torch.set_num_threads(1)
    planner = Planner.from_checkpoint(args.model_set)
    if planner.model_set is None:
        raise SystemExit(f'{args.model_set}: not a model set')
    settings = planner.resolved()
    rng = np.random.default_rng(args.seed)
    print(f'category_min_probability {settings.category_min_probability}; per cloud: own '
          'model / general model / mean probability of the true category')
    print('| category | parts | ' + ' | '.join(CLOUDS) + ' |')
    print('|---|---|' + '---|' * len(CLOUDS))
    totals = {name: [0, 0] for name in CLOUDS}
    wrong = []
    for category in planner.model_set.selector.categories:
        names = read_split(args.data, category, 'test')[:args.max_samples]
        counts = {name: [0, 0, 0.0] for name in CLOUDS}
        for part in names:
            sample = read_sample(f'{args.data}/{category}/{part}')
            for name, cloud in clouds_of(sample.mesh, rng).items():
                _, _, sampled = planner.network_input(cloud, settings)
                choice = planner.choose_model(sampled, settings)
                counts[name][0] += choice.name == category
                counts[name][1] += choice.name == 'general'
                counts[name][2] += choice.probabilities[category]
                if choice.name not in (category, 'general'):
                    wrong.append(f'{category}/{part} ({name}): {choice.reason}')
        cells = []
        for name in CLOUDS:
            own, general, probability = counts[name]
            totals[name][0] += own
            totals[name][1] += len(names)
            cells.append(f'{own}/{len(names)} / {general} / {probability / len(names):.2f}')
        print(f'| {category} | {len(names)} | ' + ' | '.join(cells) + ' |', flush=True)
    rates = [f'{100.0 * own / count:.1f} % own' for own, count in totals.values()]
    print('| all | | ' + ' | '.join(rates) + ' |')
    print('another category chosen: ' + ('; '.join(wrong) or 'never'))
    return 0


if __name__ == '__main__':
    sys.exit(main())
