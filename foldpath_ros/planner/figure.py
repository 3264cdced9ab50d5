"""
A picture of a plan: the part (mesh or cloud) with its paths numbered in execution order.

Used by ``foldpath plan --png`` and the demo cell. matplotlib with the Agg backend; metres.
"""
import numpy as np


def render_plan(out_path, paths, confidences=None, points=None, vertices=None, faces=None,
                title='', arrows_per_path=5, elevation=25.0, azimuth=-60.0):
    """
    Write a PNG of a part and its paths to ``out_path``.

    ``paths``: list of ``(K_i, 6)`` poses (deposition point + unit spray direction, metres)
    or ``(K_i, 3)`` positions, in execution order; ``confidences`` one value per path (shown
    in the legend). The part is drawn as a mesh (``vertices`` (V, 3), ``faces`` (F, 3)) when
    given, else as a point cloud (``points`` (M, 3), at most 4000 drawn).
    """
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    from foldpath_ros.data.render import frame_axes

    paths = [np.asarray(path, dtype=np.float64) for path in paths]
    clouds = [path[:, :3] for path in paths if len(path)]
    if vertices is not None:
        clouds.append(np.asarray(vertices, dtype=np.float64))
    if points is not None:
        points = np.asarray(points, dtype=np.float64)
        if len(points) > 4000:
            points = points[np.random.default_rng(0).choice(len(points), 4000, replace=False)]
        clouds.append(points)
    if not clouds:
        raise ValueError('render_plan: nothing to draw (no paths, mesh or points)')
    everything = np.concatenate(clouds)
    lo, hi = everything.min(axis=0), everything.max(axis=0)
    extent = max(float(np.max(hi - lo)), 1e-3)
    arrow_length = 0.06 * extent

    fig = plt.figure(figsize=(8, 8), dpi=110)
    ax = fig.add_subplot(projection='3d')
    if vertices is not None and faces is not None:
        triangles = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (F, 3, 3)
        ax.add_collection3d(Poly3DCollection(triangles, facecolor=(0.85, 0.85, 0.85, 0.35),
                                             edgecolor=(0.6, 0.6, 0.6, 0.2), linewidth=0.3))
    elif points is not None:
        ax.scatter(points[:, 0], points[:, 1], points[:, 2], s=1, color=(0.5, 0.5, 0.5, 0.4))
    colours = plt.get_cmap('tab20')
    for k, path in enumerate(paths):
        if not len(path):
            continue
        colour = colours(k % 20)
        label = f'{k}' if confidences is None else f'{k}: {float(confidences[k]):.2f}'
        ax.plot(path[:, 0], path[:, 1], path[:, 2], color=colour, linewidth=1.4, label=label)
        ax.scatter(*path[0, :3], color=colour, s=22)
        ax.text(*path[0, :3], str(k), color=colour, fontsize=8)
        if path.shape[1] >= 6:
            rows = np.linspace(0, len(path) - 1, arrows_per_path + 2).round().astype(int)[1:-1]
            tails = path[rows, :3] - arrow_length * path[rows, 3:6]  # (A, 3) gun side
            ax.quiver(tails[:, 0], tails[:, 1], tails[:, 2], path[rows, 3], path[rows, 4],
                      path[rows, 5], length=arrow_length, color=colour, linewidth=0.8,
                      arrow_length_ratio=0.3)
    frame_axes(ax, lo, hi, elevation, azimuth)
    ax.set_title(title or f'{len(paths)} paths (execution order: confidence)')
    if paths and len(paths) <= 20:
        ax.legend(loc='upper left', fontsize=7, title='path: confidence'
                  if confidences is not None else 'path')
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)
