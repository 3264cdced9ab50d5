#!/usr/bin/env python3
"""
Plan unseen parts at several yaws with a checkpoint, as the node would, and measure the plans.

    python scripts/unseen_parts.py --checkpoint models/foldpath_small.safetensors

Parts: two boxes of sizes issue 12 names (0.6 x 0.4 x 0.3 m and 1.0 x 0.6 x 0.5 m, standing on
the floor, 5 painted faces) and a procedural window of a seed no training or test split uses.
Each is sampled (20,000 surface points), turned about the vertical by each yaw and planned with
the planner's defaults (confidence threshold 0.5, the node's path_smoothing). For every plan it
prints the number of paths, their confidences, the median distance of the deposition points to
the surface, and for the boxes how many paths paint each face (a path paints the face its mean
spray direction points into).
"""
import argparse
import math
import sys

import numpy as np

BOXES = {'box 0.6x0.4x0.3': (0.6, 0.4, 0.3), 'box 1.0x0.6x0.5': (1.0, 0.6, 0.5)}
WINDOW_SEED = 7_777_777
FACES = {'top': (0, 0, -1), '-y': (0, 1, 0), '+y': (0, -1, 0), '-x': (1, 0, 0), '+x': (-1, 0, 0)}


def box_mesh(size):
    """Return a trimesh box of ``size`` metres standing on z = 0, centred in x and y."""
    import trimesh

    mesh = trimesh.creation.box(extents=size)
    mesh.apply_translation([0.0, 0.0, size[2] / 2.0])
    return mesh


def faces_painted(paths, rotation):
    """Return ``{face: number of paths}``, faces named in the box's own (unturned) frame."""
    counts = dict.fromkeys(FACES, 0)
    for path in paths:
        direction = path[:, 3:].mean(axis=0) @ rotation  # back into the box's frame
        name = max(FACES, key=lambda face: float(np.dot(direction, FACES[face])))
        counts[name] += 1
    return counts


def main(argv=None):
    """Plan and print one row per part and yaw; return the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', required=True)
    parser.add_argument('--yaws', type=float, nargs='+', default=[0.0, 30.0, 90.0, 145.0, 250.0])
    parser.add_argument('--confidence-threshold', type=float, default=0.5)
    args = parser.parse_args(argv)

    from foldpath_ros.data.canonical import rotation_z
    from foldpath_ros.data.parts import make_part
    from foldpath_ros.data.surface import sample_surface
    from foldpath_ros.planner import Planner, PlannerSettings
    import trimesh

    planner = Planner.from_checkpoint(args.checkpoint, settings=PlannerSettings(
        confidence_threshold=args.confidence_threshold))
    parts = {name: box_mesh(size) for name, size in BOXES.items()}
    window = make_part('windows', WINDOW_SEED).mesh
    parts[f'window (seed {WINDOW_SEED})'] = trimesh.Trimesh(window.vertices, window.faces)
    print('| part | yaw ° | model | paths | confidences | median to surface (mm) | paths per '
          'face |')
    print('|---|---|---|---|---|---|---|')
    for name, mesh in parts.items():
        points = sample_surface(mesh.vertices, mesh.faces, 20000, np.random.default_rng(0))
        for yaw in args.yaws:
            rotation = rotation_z(math.radians(yaw))
            turned = mesh.copy()
            transform = np.eye(4)
            transform[:3, :3] = rotation
            turned.apply_transform(transform)
            plan = planner.plan(points @ rotation.T)
            if plan.num_paths:
                deposits = np.concatenate([p[::4, :3] for p in plan.paths])
                _, distance, _ = trimesh.proximity.closest_point(turned, deposits)
                median = f'{1e3 * float(np.median(distance)):.1f}'
            else:
                median = '–'
            confidences = ' '.join(f'{c:.2f}' for c in plan.confidences)
            faces = ''
            if name.startswith('box'):
                faces = ' '.join(f'{k}:{v}' for k, v in faces_painted(plan.paths, rotation)
                                 .items())
            chosen = plan.extras['model']
            if plan.extras['category_probabilities']:  # a model set: with its probability
                chosen += f" ({plan.extras['category_probabilities'].get(chosen, 0.0):.2f})"
            print(f'| {name} | {yaw:.0f} | {chosen} | {plan.num_paths} | {confidences} | '
                  f'{median} | {faces} |', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
