"""
The network's frame and the post-processing of its output: select, map back, smooth.

:class:`NetworkFrame` is the map between the cloud's frame (metres) and the network's
(DESIGN section 3): centre on the cloud's centroid, divide by the checkpoint's dataset scale,
turn about the vertical axis into the canonical yaw when the checkpoint was trained in it.
:func:`candidate_paths` turns the network's output into the planner's candidates: the
queries kept (confidence >= threshold, path head ran, at most ``max_paths``, most confident
first), each path mapped back to metres in the cloud's frame with unit spray directions, its
deposition points moved onto the scanned surface (``surface_snap``,
:mod:`foldpath_ros.execution.surface_snap`), its spray directions turned to the surface where
``surface_directions`` asks (:mod:`foldpath_ros.execution.surface_directions`, off by
default) and low-pass filtered along its arc length (``path_smoothing``).
"""
from dataclasses import dataclass

from foldpath_ros.data.canonical import canonical_yaw, from_canonical, rotation_z
from foldpath_ros.data.normalize import Normalization
from foldpath_ros.execution import smooth_path
from foldpath_ros.execution.surface_directions import needs_surface, onto_surface
from foldpath_ros.execution.surface_snap import ScannedSurface
from foldpath_ros.model.density import thin_path
import numpy as np


@dataclass(frozen=True)
class NetworkFrame:
    """The network's frame of one cloud: ``network = R_z(yaw) (cloud - centre) / scale``."""

    # Centre on the cloud's centroid (m), divide by the checkpoint's dataset scale (m/unit).
    normalization: Normalization
    # rad, the canonical yaw (0 for a checkpoint trained without it).
    yaw: float
    # (3, 3) rotation about z by ``yaw``.
    rotation: np.ndarray

    @classmethod
    def of_cloud(cls, cloud, scale, canonical):
        """Return the frame of ``cloud`` ``(M, 3)`` m; ``canonical``: turn into its yaw."""
        normalization = Normalization(cloud.mean(axis=0), scale)
        yaw = canonical_yaw(normalization.to_model(cloud)) if canonical else 0.0
        return cls(normalization, yaw, rotation_z(yaw))

    @property
    def centre(self):
        """Return the cloud's centroid ``(3,)`` m."""
        return self.normalization.centre

    @property
    def scale(self):
        """Return the checkpoint's dataset scale factor (m per normalised unit)."""
        return self.normalization.scale

    def to_network(self, cloud):
        """Return ``cloud`` ``(M, 3)`` m in the network frame, float32 ``(M, 3)``."""
        normalised = self.normalization.to_model(np.asarray(cloud, dtype=np.float64))
        return (normalised @ self.rotation.T).astype(np.float32)

    def to_cloud(self, path):
        """Return a network path ``(T, 6)`` in metres in the cloud's frame, unit directions."""
        path = from_canonical(np.asarray(path, dtype=np.float64), self.rotation)  # (T, 6)
        path = self.normalization.to_metres(path)  # (T, 6) metres
        norms = np.linalg.norm(path[:, 3:], axis=1, keepdims=True)
        path[:, 3:] /= np.maximum(norms, 1e-12)  # unit directions
        return path


def select_queries(poses, confidences, threshold, max_paths):
    """
    Return the query indices kept, most confident first, ``(K,)``.

    ``poses`` ``(N, T, 6)`` (non-finite where the path head did not run), ``confidences``
    ``(N,)``: a query is kept when its path is finite and its confidence >= ``threshold``;
    at most ``max_paths`` (ties keep the query order).
    """
    finite = np.isfinite(poses).reshape(len(poses), -1).all(axis=1)  # (N,) head ran
    keep = np.flatnonzero((confidences >= threshold) & finite)
    return keep[np.argsort(-confidences[keep], kind='stable')][:max_paths]


def candidate_paths(poses, confidences, frame, settings, cloud=None):
    """
    Return ``(keep (K,), candidates)``: the kept queries and their paths ``(T, 6)`` in metres.

    A path has more rows where the low-pass splined its coarsely sampled poses
    (``smooth_path``).

    ``settings`` (a ``PlannerSettings``) gives ``confidence_threshold``, ``max_paths``,
    ``num_waypoints`` and ``waypoint_spacing`` (each path thinned to the poses its length
    needs, :func:`~foldpath_ros.model.density.thin_path`), ``surface_snap``,
    ``surface_directions`` and ``path_smoothing``; ``frame`` the :class:`NetworkFrame` the network
    saw; ``cloud`` ``(M, 3)`` metres the scanned surface the deposition points are snapped to
    and the directions turned to (None: neither).
    """
    keep = select_queries(poses, confidences, settings.confidence_threshold,
                          settings.max_paths)
    # each path at the poses its length needs (model.density; all of them when spacing is 0)
    paths = [thin_path(frame.to_cloud(poses[query]), settings.num_waypoints,
                       settings.waypoint_spacing) for query in keep]
    if cloud is not None and paths and needs_surface(settings.surface_snap,
                                                     settings.surface_directions):
        surface = ScannedSurface(cloud)
        paths = [onto_surface(path, surface, settings.surface_snap,
                              settings.surface_directions) for path in paths]
    return keep, [smooth_path(path, settings.path_smoothing) for path in paths]
