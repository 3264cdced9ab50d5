"""
A picture of a sample: its mesh in light grey and every path with spray-direction arrows.

Uses matplotlib's 3-D axes with the non-interactive Agg backend; metres on the axes.
"""
import numpy as np


def frame_axes(ax, lo, hi, elevation, azimuth):
    """Frame 3-D axes on a cube around the box ``lo``..``hi`` (metres), labelled, with a view."""
    centre = (np.asarray(lo) + np.asarray(hi)) / 2.0
    half = max(float(np.max(np.asarray(hi) - np.asarray(lo))), 1e-3) / 2.0
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_zlabel('z [m]')
    ax.view_init(elev=elevation, azim=azimuth)


def render_sample(vertices, faces, paths, out_path, title='', arrows_per_path=6,
                  arrow_length=None, elevation=25.0, azimuth=-60.0):
    """
    Write a PNG of a mesh and its paths to ``out_path``.

    ``vertices`` (V, 3) and ``faces`` (F, 3) in metres; ``paths`` a list of (K_i, 6) poses
    (deposition point + unit spray direction). Each path gets its own colour, a dot at its
    first pose, and ``arrows_per_path`` spray-direction arrows (gun -> surface) ending on the
    deposition point, ``arrow_length`` metres long (default 6 % of the part's extent).
    """
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib import pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    for p in paths:
        lo = np.minimum(lo, p[:, :3].min(axis=0))
        hi = np.maximum(hi, p[:, :3].max(axis=0))
    extent = float(np.max(hi - lo))
    if arrow_length is None:
        arrow_length = 0.06 * extent
    fig = plt.figure(figsize=(8, 8), dpi=110)
    ax = fig.add_subplot(projection='3d')
    ax.add_collection3d(Poly3DCollection(vertices[faces], facecolor=(0.85, 0.85, 0.85, 0.35),
                                         edgecolor=(0.6, 0.6, 0.6, 0.25), linewidth=0.3))
    colours = plt.get_cmap('tab20')
    for i, p in enumerate(paths):
        colour = colours(i % 20)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colour, linewidth=1.2)
        ax.scatter(*p[0, :3], color=colour, s=18)
        idx = np.linspace(0, len(p) - 1, arrows_per_path + 2).round().astype(int)[1:-1]
        tails = p[idx, :3] - arrow_length * p[idx, 3:]  # (A, 3) gun side
        ax.quiver(tails[:, 0], tails[:, 1], tails[:, 2], p[idx, 3], p[idx, 4], p[idx, 5],
                  length=arrow_length, color=colour, linewidth=0.8, arrow_length_ratio=0.3)
    frame_axes(ax, lo, hi, elevation, azimuth)
    ax.set_title(title or f'{len(paths)} paths')
    fig.tight_layout()
    fig.savefig(out_path)
    plt.close(fig)
