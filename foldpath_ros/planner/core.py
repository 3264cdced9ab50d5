"""
The planner core: a point cloud in metres in, ordered and retimed spray paths out.

``Planner`` wraps a FoldPath checkpoint. :meth:`Planner.plan` takes the part's cloud
``(M, 3)`` in metres in the sensor's (or any) frame and runs the whole pipeline of DESIGN §1:

1. validate: an ``(M, 3)`` numeric array; non-finite rows dropped; at least ``input_points``
   finite points; a cloud that spans less than ``min_cloud_extent`` (all points identical)
   is refused. Clouds above ``max_fps_input`` points are first thinned to that many with a
   seeded uniform random subset (bounded FPS cost; deterministic for a given cloud).
2. normalise: centre on the cloud's centroid, divide by the checkpoint's dataset scale factor
   (DESIGN §3: ``normalised = (x - centre) / scale``; directions unchanged).
3. farthest-point-sample ``input_points`` points (the model package's FPS).
4. run the network at ``num_waypoints`` values of ``s`` equispaced in [-1, 1], skipping the
   path head for queries under ``confidence_threshold``; where a kept path is longer than
   ``waypoint_spacing`` allows at that count, run it again at the count its length needs
   (:mod:`foldpath_ros.model.density`; each path is thinned to its own count in step 6).
   A model set (``X.set.json``, :mod:`foldpath_ros.model.model_set`) first chooses which
   of its models runs: the specialist of the category its selector reads from the cloud,
   or the general model when the selector is unsure (``category``,
   ``category_min_probability``).
5. keep paths with confidence >= threshold, at most ``max_paths``, highest confidence first.
6. map them back to metres in the cloud's frame, move each deposition point along its spray
   direction onto the cloud's surface (``surface_snap`` m at most), turn the spray directions
   to the surface's local planes where ``surface_directions`` asks (off by default), and
   low-pass filter each
   path along its arc length (``path_smoothing`` m; steps 5-6 in :mod:`.postprocess`): the
   network's millimetre zigzag would otherwise pin the speed.
7. order them for execution, reversing paths where that is shorter, and retime each one
   (constant spray speed, jerk-limited) in ``retime_workers`` processes
   (:mod:`foldpath_ros.execution`).

Step 1 is :meth:`Planner.prepare_points`, which returns a :class:`PreparedCloud`; a caller that
validated a cloud already (the node, on arrival) passes that to :meth:`Planner.plan`, which
takes it as it is, so each cloud is prepared once.
Nothing here imports ROS; the node in ``foldpath_ros.ros.node`` is a thin adapter.
Bad input raises :class:`PlanInputError` (a ``ValueError``) saying what is wrong.
"""
from dataclasses import dataclass
import math
import time
import uuid

from foldpath_ros.checks import check, Rule
from foldpath_ros.model.checkpoint import input_conventions
from foldpath_ros.planner.model_files import check_model_files
from foldpath_ros.planner.plan import Plan
from foldpath_ros.planner.postprocess import candidate_paths, NetworkFrame
from foldpath_ros.planner.settings import PlannerSettings
import numpy as np

#: Coordinates beyond this (m) are refused: no part in metres lies there.
MAX_COORDINATE = 1e7
#: The dataset scale factor of a checkpoint (m per normalised unit).
SCALE = Rule('Dataset scale factor of the checkpoint (m)', 'double', positive=True)


@dataclass(frozen=True)
class PreparedCloud:
    """A cloud :meth:`Planner.prepare_points` validated: :meth:`Planner.plan` takes it as is."""

    # (M, 3) float64 metres: the finite rows, within the cloud limits.
    points: np.ndarray
    # Rows of the cloud as the caller gave it (finite or not).
    num_input: int
    # m, the largest distance of ``points`` from their centroid (:func:`cloud_extent`).
    extent: float


class PlanInputError(ValueError):
    """A cloud the planner refuses to plan (too few points, degenerate, wrong shape)."""


class PlanCancelled(RuntimeError):
    """The caller cancelled a plan while it ran (``Planner.plan``'s ``cancelled``)."""


def cloud_extent(points):
    """Return the largest distance (m) of ``points`` ``(M, 3)`` from their centroid."""
    centroid = points.mean(axis=0)
    return float(np.sqrt(((points - centroid) ** 2).sum(axis=1).max()))


class _Clock:
    """Accumulates named stage timings in milliseconds."""

    def __init__(self):
        self.timings = {}
        self._start = self._last = time.perf_counter()

    def lap(self, name):
        now = time.perf_counter()
        self.timings[name] = self.timings.get(name, 0.0) + (now - self._last) * 1e3
        self._last = now

    def total(self):
        return (time.perf_counter() - self._start) * 1e3


class Planner:
    """
    A loaded FoldPath checkpoint plus :class:`PlannerSettings`; see the module docstring.

    ``plan`` is safe to call from one thread at a time (the node runs it on a worker thread).
    """

    def __init__(self, model, config, normalization_scale, *, device='cpu', categories=(),
                 metadata=None, settings=None, source=None, model_set=None):
        """
        Wrap an eval-mode ``FoldPath`` ``model`` with its ``config`` and scale (m).

        ``model_set`` (a loaded :class:`~foldpath_ros.model.model_set.ModelSet` whose general
        model is ``model``) makes each plan choose among its models.
        """
        check('normalization_scale', normalization_scale, SCALE)
        self.model = model
        self.model_set = model_set
        self.config = config
        self.normalization_scale = float(normalization_scale)
        self.device = device
        self.categories = tuple(categories)
        self.metadata = dict(metadata or {})
        self.source = source
        self.settings = settings if settings is not None else PlannerSettings()
        # A checkpoint trained in the canonical yaw (foldpath_ros.data.canonical) sees every
        # cloud turned into it, and its paths are turned back.
        self.canonical_pose = input_conventions(self.metadata)[0]

    @classmethod
    def from_checkpoint(cls, path, device='cpu', settings=None):
        """
        Load ``path`` (``X.safetensors`` with ``X.json`` beside it) onto ``device``.

        ``path`` may instead be a model set, ``X.set.json``. ``device`` is ``'cpu'``,
        ``'cuda'`` (or ``'cuda:N'``) or ``'auto'`` (CUDA when available). Raises
        ``checkpoint.CheckpointError`` / ``FileNotFoundError`` naming the path, ``ValueError``
        for an unknown or unavailable device.
        """
        import torch

        from foldpath_ros.model.checkpoint import load_checkpoint
        from foldpath_ros.model.model_set import is_model_set, load_model_set

        if device == 'auto':
            device = 'cuda' if torch.cuda.is_available() else 'cpu'
        if not isinstance(device, str) or not (device == 'cpu' or device.startswith('cuda')):
            raise ValueError(f"device must be 'cpu', 'cuda' or 'auto', got {device!r}")
        if device.startswith('cuda') and not torch.cuda.is_available():
            raise ValueError(f'device {device!r} requested but CUDA is not available')
        if is_model_set(path):
            model_set = load_model_set(path, device=device)
            loaded = model_set.general
        else:
            check_model_files(path)
            model_set, loaded = None, load_checkpoint(path, device=device)
        return cls(loaded.model, loaded.config, loaded.normalization_scale, device=device,
                   categories=loaded.categories, metadata=loaded.metadata, settings=settings,
                   source=str(path), model_set=model_set)

    def choose_model(self, sampled, settings):
        """
        Return the :class:`~foldpath_ros.model.model_set.Choice` for network-frame ``sampled``.

        ``sampled`` is the ``[1, P, 3]`` input; a single checkpoint is always the choice.
        """
        from foldpath_ros.model.model_set import Choice, GENERAL

        if self.model_set is None:
            return Choice(GENERAL, self.model, None, 'single checkpoint')
        return self.model_set.choose(sampled, settings.category,
                                     settings.category_min_probability)

    def check_settings(self, settings):
        """
        Raise ValueError where ``settings`` ask this planner's model for what it lacks.

        A ``category`` that a model set has no model for is refused here, so that the node
        refuses the parameter instead of failing its next plan; a single checkpoint plans
        every part whatever the category.
        """
        if self.model_set is not None:
            self.model_set.check_category(settings.category)

    def resolved(self, settings=None):
        """Return ``settings`` (default: this planner's) with None sizes set from the model."""
        settings = settings if settings is not None else self.settings
        changes = {}
        if settings.num_waypoints is None:
            changes['num_waypoints'] = int(self.config.test_waypoints)
        if settings.input_points is None:
            changes['input_points'] = int(self.config.num_points)
        return settings.replace(**changes) if changes else settings

    def warm_up(self, settings=None):
        """Plan a synthetic sphere of the training scale once (loads kernels and imports)."""
        settings = self.resolved(settings)
        rng = np.random.default_rng(0)
        sphere = rng.normal(size=(2 * settings.input_points, 3))  # (2P, 3)
        sphere *= self.normalization_scale / np.linalg.norm(sphere, axis=1, keepdims=True)
        from foldpath_ros.execution.parallel import warm_up

        warm_up(settings.workers())
        return self.plan(sphere, settings.replace(max_paths=1))

    def prepare_points(self, points, settings=None):
        """
        Return a :class:`PreparedCloud`: the finite rows of ``points`` ``(M, 3)``, validated.

        Raises :class:`PlanInputError` for a wrong shape, non-numeric data, fewer finite
        points than ``input_points`` or a cloud narrower than ``min_cloud_extent``.
        """
        settings = self.resolved(settings)
        try:
            points = np.asarray(points, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise PlanInputError(f'points are not a numeric array: {error}') from None
        if points.ndim != 2 or points.shape[1] != 3:
            raise PlanInputError(f'points must have shape (M, 3), got {points.shape}')
        total = len(points)
        finite = np.isfinite(points).all(axis=1)
        if not finite.all():
            points = points[finite]
        needed = settings.input_points
        if len(points) < needed:
            raise PlanInputError(
                f'cloud has {len(points)} finite points of {total}; the model needs at least '
                f'{needed} (input_points)')
        largest = max(float(points.max()), -float(points.min()))
        if largest > MAX_COORDINATE:
            raise PlanInputError(
                f'cloud has a coordinate of {largest:.3g} m (beyond {MAX_COORDINATE:g} m): not '
                'a part in metres')
        extent = cloud_extent(points)
        if extent < settings.min_cloud_extent:
            raise PlanInputError(
                f'cloud is degenerate: all {len(points)} points lie within {extent:.3g} m of '
                f'their centroid (min_cloud_extent {settings.min_cloud_extent} m)')
        if extent > settings.max_cloud_extent:
            raise PlanInputError(
                f'cloud spans {extent:.3g} m from its centroid (more than max_cloud_extent '
                f'{settings.max_cloud_extent:g} m): not a part in metres')
        return PreparedCloud(points, total, extent)

    def size_warning(self, cloud, settings=None):
        """
        Return a units warning when the cloud's size is far from the training scale, or None.

        ``cloud`` is a :class:`PreparedCloud` (its extent is reused). The model saw parts whose
        points lie about ``normalization_scale`` from their centroid; ``size_warning_factor``
        times larger or smaller is outside what it was trained on (a part in millimetres reads
        1000x larger).
        """
        settings = self.resolved(settings)
        extent = cloud.extent
        ratio = extent / self.normalization_scale
        factor = settings.size_warning_factor
        if 1.0 / factor <= ratio <= factor:
            return None
        hint = (' (is the cloud in millimetres? PointCloud2 coordinates are metres)'
                if ratio > factor else ' (is the cloud in a larger unit than metres?)')
        return (f'part size {extent:.3g} m (largest distance from its centroid) is {ratio:.3g}x '
                f"the model's training scale {self.normalization_scale:.3g} m{hint}")

    def network_input(self, cloud, settings=None, clock=None, members=1):
        """
        Return ``(cloud, frame, sampled)``: the network's input for finite ``cloud`` (M, 3) m.

        ``cloud`` comes back thinned to ``max_fps_input`` points when it had more; ``frame`` is
        its :class:`NetworkFrame`; ``sampled`` the ``[members, P, 3]`` tensor, on the
        planner's device, of ``input_points`` farthest points in that frame: of the whole
        cloud (row 0), then of seeded random halves of it (the ensemble's other samplings,
        :mod:`foldpath_ros.model.ensemble`; a cloud under twice ``input_points`` gives
        ``input_points`` at random). ``clock`` (the plan's stage clock) gets its
        ``normalise`` and ``fps`` laps.
        """
        import torch

        from foldpath_ros.model.pointnet2 import farthest_point_sample

        settings = self.resolved(settings)
        if len(cloud) > settings.max_fps_input:
            generator = np.random.default_rng(len(cloud))
            keep = np.sort(generator.choice(len(cloud), settings.max_fps_input, replace=False))
            cloud = cloud[keep]
        frame = NetworkFrame.of_cloud(cloud, self.normalization_scale, self.canonical_pose)
        normalised = frame.to_network(cloud)  # (M, 3) network frame
        if clock is not None:
            clock.lap('normalise')
        with torch.inference_mode():
            cloud_t = torch.from_numpy(normalised).unsqueeze(0)  # (1, M, 3)
            picked = farthest_point_sample(cloud_t, settings.input_points)  # (1, P)
            rows = [cloud_t[0, picked[0]]]  # [(P, 3)]
            half = max(settings.input_points, len(normalised) // 2)
            for member in range(1, members):
                generator = np.random.default_rng([len(normalised), member])
                subset = cloud_t[:, np.sort(generator.choice(len(normalised), half,
                                                             replace=False))]  # (1, H, 3)
                rows.append(subset[0, farthest_point_sample(subset, settings.input_points)[0]])
            sampled = torch.stack(rows).to(self.device)  # (members, P, 3)
        if clock is not None:
            clock.lap('fps')
        return cloud, frame, sampled

    def plan(self, points, settings=None, decode_ms=0.0, plan_id=None, cancelled=None):
        """
        Plan spray paths for ``points`` ``(M, 3)`` metres; return a :class:`Plan`.

        ``settings`` overrides this planner's settings for this call. ``points`` may be a
        :class:`PreparedCloud` from :meth:`prepare_points` (with the same ``input_points``):
        it is not validated again.
        ``decode_ms`` (time the caller spent decoding and preparing the cloud) is added to
        the ``decode`` and ``total`` timings. ``cancelled()`` returning True stops the
        retiming early (the node's shutdown): :class:`PlanCancelled` is raised.
        """
        import torch

        from foldpath_ros.execution import estimate_cell_time, order_and_retime
        from foldpath_ros.execution import spare_duplicates, suppress_duplicates
        from foldpath_ros.model.density import predict_by_length
        from foldpath_ros.model.ensemble import part_decoder

        settings = self.resolved(settings)
        workers = settings.workers()
        clock = _Clock()
        if not isinstance(points, PreparedCloud):
            points = self.prepare_points(points, settings)
        num_input, cloud = points.num_input, points.points
        num_finite = len(cloud)
        size_warning = self.size_warning(points, settings)
        clock.lap('decode')

        cloud, frame, sampled = self.network_input(cloud, settings, clock,
                                                   settings.ensemble_clouds)
        with torch.inference_mode():
            choice = self.choose_model(sampled[:1], settings)
            # the encoder once (K, N, C); the path head at every s asked
            predict = part_decoder(choice.model, choice.model.prototypes(sampled),
                                   settings.confidence_threshold)
            # (1, N, T, 6): T = num_waypoints, or more where a kept path's length needs it
            poses, confidences = predict_by_length(
                predict, settings.num_waypoints, settings.waypoint_spacing / frame.scale,
                settings.max_waypoints, self.device)
            poses = poses[0].float().cpu().numpy()  # (N, T, 6)
            confidences = confidences[0].float().cpu().numpy()  # (N,)
        clock.lap('network')

        keep, candidates = candidate_paths(poses, confidences, frame, settings, cloud)
        clock.lap('smooth')

        # Duplicates out, then order and retime in bounded time (execution.plan_retime).
        live, duplicates = suppress_duplicates(candidates, settings.duplicate_distance,
                                               settings.duplicate_overlap)
        result = order_and_retime(candidates, live, settings, workers, cancelled,
                                  spare_duplicates(duplicates))
        if cancelled is not None and cancelled():
            raise PlanCancelled('plan cancelled')
        dropped = [{'query': int(keep[index]),
                    'reason': f'duplicate of query {int(keep[of])} ({why})'}
                   for index, of, why in duplicates if index not in result.promoted]
        dropped += [{'query': int(keep[index]), 'reason': reason}
                    for index, reason in result.dropped]
        # A piece of a split path stands for its parent's query (same confidence).
        indices, flags, transit = result.origins, result.flipped, result.transit
        ordered, trajectories = result.paths, result.trajectories
        clock.lap('retime')
        order_ms = result.order_ms
        clock.timings['retime'] -= order_ms
        clock.timings['order'] = order_ms
        cell_time = estimate_cell_time([trajectory.duration for trajectory in trajectories],
                                       transit, settings.travel_speed)
        clock.lap('order')

        timings = dict(clock.timings)
        timings['decode'] += float(decode_ms)
        timings['total'] = clock.total() + float(decode_ms)
        return Plan(
            plan_id=plan_id or uuid.uuid4().hex[:12],
            paths=ordered,
            confidences=confidences[keep][indices].astype(np.float64),
            trajectories=trajectories,
            query_indices=keep[indices],
            was_reversed=flags,
            timings=timings,
            transit_distance=transit,
            cell_time=cell_time,
            settings=settings,
            num_input_points=num_input,
            num_finite_points=num_finite,
            centre=frame.centre,
            scale=frame.scale,
            extras=dict({'unretimed_paths': [f"query {d['query']}: {d['reason']}"
                                             for d in dropped]} if dropped else {},
                        dropped_paths=sorted(dropped, key=lambda d: d['query']),
                        relaxed_paths=[{'query': int(keep[index]), 'relaxed': note}
                                       for index, note in result.relaxed],
                        split_paths=[{'query': int(keep[index]), 'pieces': pieces}
                                     for index, pieces in result.split],
                        size_warning=size_warning,
                        canonical_yaw_deg=math.degrees(frame.yaw),
                        model=choice.name, model_choice=choice.reason,
                        category_probabilities=choice.probabilities),
        )
