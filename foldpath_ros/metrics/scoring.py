"""
Scoring a predictions folder against a PaintNet-format data set: the one path every planner takes.

For each category of the data set, for the samples of a split (``test`` by default):

- Surface snap (``surface_snap``, default the planner's 3 cm; 0: off): first, every
  prediction's deposition points move along their spray directions onto a scan of the part
  (20,000 points sampled on its mesh, seeded by the sample's index), as the planner moves
  them onto the cloud it plans (:mod:`foldpath_ros.execution.surface_snap`); then, with
  ``surface_directions`` > 0 (off by default, as in the planner), their spray directions
  turn to that scan's local planes (:mod:`foldpath_ros.execution.surface_directions`).
  Everything below scores the predictions so moved; both 0 scores them as written (the
  paper's protocol).

- Normalisation: the category's per-dataset factor from its *training* split
  (:func:`foldpath_ros.data.paintnet.dataset_scale_factor`, PaintNet's convention: each
  category is its own data set), centred on each sample's mesh-vertex mean; ``delta`` is in
  those normalised units. Predictions (metres, the part's frame) are normalised the same way.
- AP_DTW, AP_DTW^50, AP_DTW^easy (:mod:`.ap_dtw`): all predictions of all samples of the
  category, ranked by confidence; GT at its recorded resolution, densified to <= 1 cm gaps.
- PCD (:mod:`.pcd`): per sample, the poses of the predictions with confidence >= the threshold
  (the single most confident one if none reaches it) that the planner would publish (less the
  duplicates of more confident ones, as for coverage below) against the GT paths resampled by arc
  length at the predictions' own number of poses per path (the "analogous sampling" the paper
  describes); averaged over samples. A sample without any prediction has no PCD; the count of
  such samples is reported.
- Coverage (:mod:`.coverage`): per sample, the expert paths and the paths the planner would
  publish: the predictions above the threshold, low-pass filtered (``path_smoothing``), less
  the duplicates of more confident ones (``duplicate_distance``, ``duplicate_overlap``: the
  planner's test, :func:`foldpath_ros.execution.suppress_duplicates`; two predictions of one
  stroke paint it once, so a duplicate adds no coverage), each retimed with the same limits,
  ``RetimeLimits()`` (the planner's limits, sampled at 4 ms rather than its 10 ms) unless
  ``retime_limits`` says otherwise, the predictions smoothed by the retimer at least as the
  planner smooths them (``position_smoothing``, the passes' millimetre wobble; the expert's
  exact rasters as they are). The predictions are executed as the planner executes them
  (:func:`foldpath_ros.execution.order_and_retime`, no time budget): ordered from the
  planner's ``home`` and each run in the direction the order gives it; a refused one retried
  as ``relax_retime`` retries it (smoothed by
  :func:`foldpath_ros.execution.parallel.relax_smoothing`, a twice, then four times looser
  deviation bound), then turned round, split where its spray direction turns, and finally
  replaced by its most confident duplicate; strokes that still cannot be retimed paint
  nothing and are counted as ``retime_skipped``. The expert's paths are retimed as they
  run, once with a 2 cm bound (:func:`foldpath_ros.execution.retime_all`). Both films are
  simulated on the part's mesh; coverage % and thickness CV averaged over samples.
"""
from dataclasses import dataclass, field, replace
from pathlib import Path

from foldpath_ros.checks import setting, validate
from foldpath_ros.execution import (order_and_retime, retime_all, RetimeLimits, smooth_path,
                                    spare_duplicates, suppress_duplicates)
from foldpath_ros.execution.limits import NETWORK_POSITION_SMOOTHING
from foldpath_ros.execution.path_filter import DEFAULT_SIGMA
from foldpath_ros.execution.plan_retime import (DEFAULT_DUPLICATE_DISTANCE,
                                                DEFAULT_DUPLICATE_OVERLAP)
from foldpath_ros.execution.surface_directions import needs_surface, onto_surface
from foldpath_ros.execution.surface_snap import DEFAULT_MAX_OFFSET, ScannedSurface
from foldpath_ros.metrics import ap_dtw
from foldpath_ros.metrics import coverage as paint
from foldpath_ros.metrics.pcd import pose_chamfer
from foldpath_ros.metrics.predictions import read_prediction, SamplePrediction
from foldpath_ros.planner.settings import PlannerSettings
import numpy as np


#: Points of the scan that predictions are snapped onto (the unseen-part checks' 20,000).
SCAN_POINTS = 20_000


@dataclass
class ScoreOptions:
    """Settings of :func:`score_predictions`; defaults are the paper's and the issue's."""

    delta: float = setting(ap_dtw.DELTA, 'F-score position threshold (normalised units)',
                           positive=True)
    theta_deg: float = setting(ap_dtw.THETA_DEG, 'F-score orientation threshold (degrees, '
                               'below 180)', None, 180.0, positive=True)
    gt_max_spacing: float = setting(ap_dtw.GT_MAX_SPACING_M, 'Largest GT point gap fed to '
                                    'AP_DTW (m)', positive=True)
    confidence_threshold: float = setting(
        0.5, 'Predictions at or above this confidence enter PCD and coverage', 0.0, 1.0)
    coverage: bool = setting(True, 'Simulate paint coverage (the slow part: seconds per '
                             'sample)')
    coverage_samples: int = setting(None, 'Simulate coverage on at most this many samples per '
                                    'category (None: all)', 0, kind='int')
    # The spray model for coverage.
    spray_model: paint.SprayModel = field(default_factory=paint.SprayModel)
    # The limits both the expert paths and the predictions are retimed with for coverage
    # (RetimeLimits' defaults unless given).
    retime_limits: RetimeLimits = field(default_factory=RetimeLimits)
    workers: int = setting(1, 'Worker processes for the DTW F-scores', 1)
    max_samples: int = setting(None, 'At most this many samples per category (None: the whole '
                               'split)', 0, kind='int')
    keep_samples: int = setting(3, 'Keep per-sample films and paths for this many samples per '
                                'category (figures)', 0)
    # As the planner does (PlannerSettings.path_smoothing); the expert's reference film uses
    # its paths as they are.
    path_smoothing: float = setting(
        DEFAULT_SIGMA, 'Low-pass applied to the predicted paths before they are retimed for '
        'coverage (m; 0: raw predictions)', 0.0)

    # As the planner does (PlannerSettings.surface_snap): every prediction's deposition points
    # moved along their spray directions onto a scan of the part (SCAN_POINTS sampled on its
    # mesh), before AP, PCD and coverage. 0 scores the predictions as they are (the paper).
    surface_snap: float = setting(
        DEFAULT_MAX_OFFSET, 'Move predicted deposition points along their spray directions onto a '
        'scan of the part, by at most this, before scoring (m; 0: as they are)', 0.0, 0.5)
    # As the planner does (PlannerSettings.surface_directions): then every prediction's spray
    # directions turned to that scan's local planes where they are within this many degrees.
    surface_directions: float = setting(
        0.0, "Turn predicted spray directions to the normal of the scan's local plane where "
        'it is within this many degrees, after the snap (degrees; 0: as they are)', 0.0, 89.0)

    # As the planner does (PlannerSettings.duplicate_distance, duplicate_overlap): the paths
    # above the threshold that repeat a more confident one are left out of PCD and coverage.
    duplicate_distance: float = setting(
        DEFAULT_DUPLICATE_DISTANCE, 'Predictions above the threshold whose mean distance to a '
        'more confident one is below this are left out of PCD and coverage, as the planner '
        'drops them (m; 0: keep all)', 0.0, 1.0)
    duplicate_overlap: float = setting(
        DEFAULT_DUPLICATE_OVERLAP, 'Predictions above the threshold with more than this share '
        'of their points within duplicate_distance of a more confident one are left out of '
        'PCD and coverage (1: off)', 0.0, 1.0)
    # As the planner does (its limits' position_smoothing): the predictions are retimed with
    # retime_limits smoothed at least this much; the expert's reference with retime_limits.
    position_smoothing: float = setting(
        NETWORK_POSITION_SMOOTHING, 'Smoothing (m, standard deviation) the retimer applies '
        'to the predicted deposition points however clean they look, for coverage (0: only '
        'the estimated noise)', 0.0, 0.02)

    def __post_init__(self):
        """Validate every field, naming it."""
        validate(self)
        if self.theta_deg >= 180.0:
            raise ValueError(f'theta_deg must be below 180, got {self.theta_deg!r}')

    @property
    def prediction_limits(self):
        """Return ``retime_limits`` with ``position_smoothing``: what the predictions get."""
        return replace(self.retime_limits, position_smoothing=self.position_smoothing)

    @property
    def execution_settings(self):
        """Return the planner's settings the predictions are executed with (no time budget)."""
        return PlannerSettings().replace(
            limits=self.prediction_limits, path_smoothing=self.path_smoothing,
            relax_retime=True, retime_path_budget=0.0, retime_plan_budget=0.0)


@dataclass
class SampleScore:
    """Per-sample results; ``detail`` holds paths and films for figures (kept samples only)."""

    category: str
    name: str
    predictions: int
    confident: int
    gt_paths: int
    # predictions at or above the confidence threshold, duplicates of one stroke included
    # (``confident`` falls back to the top one when none is)
    above_threshold: int = 0
    # of the ``confident`` ones, those the planner would publish (duplicates of more
    # confident ones out): what PCD and coverage score
    published: int = 0
    pcd: float = float('nan')
    coverage_percent: float = float('nan')
    uniformity_cv: float = float('nan')
    reference_cv: float = float('nan')
    retime_skipped: int = 0
    best_fscores: list = field(default_factory=list)
    detail: dict = None


def _confident(prediction, threshold):
    """Return the indices of predictions used by PCD/coverage (>= threshold, else the top one)."""
    keep = np.flatnonzero(prediction.confidences >= threshold)
    if keep.size == 0 and len(prediction.confidences):
        keep = np.array([int(np.argmax(prediction.confidences))])
    return keep


def _duplicate_mask(prediction, options):
    """
    Return ``(N,)`` bool: which predictions repeat a more confident one (the planner's test).

    The planner tests its candidates most confident first against those it kept, so whether a
    prediction is a duplicate does not depend on the threshold: at any threshold it publishes
    exactly the predictions above it that are not flagged here.
    """
    published, _ = _published(prediction, np.arange(len(prediction.paths)), options)
    mask = np.ones(len(prediction.paths), dtype=bool)
    mask[published] = False
    return mask


def _published(prediction, keep, options):
    """
    Return ``(indices, paths)``: of ``keep``, what the planner would publish, duplicates out.

    ``keep`` (K,) indices into ``prediction.paths``; they are taken most confident first, as
    the planner takes its candidates, low-pass filtered (``options.path_smoothing``), and each
    one that repeats a more confident one
    (:func:`foldpath_ros.execution.suppress_duplicates`) is left out. ``indices`` are the
    survivors' indices into ``prediction.paths``, most confident first; ``paths`` their
    filtered poses.
    """
    order, smoothed, kept, _ = _candidates(prediction, keep, options)
    return order[kept], [smoothed[k] for k in kept]


def _candidates(prediction, keep, options):
    """
    Return ``(order, smoothed, kept, duplicates)``: ``keep`` as the planner takes its candidates.

    ``order`` (K,) the indices of ``keep`` most confident first; ``smoothed`` their paths
    low-pass filtered (``options.path_smoothing``); ``kept`` and ``duplicates`` what
    :func:`foldpath_ros.execution.suppress_duplicates` says of ``smoothed`` (indices into it).
    """
    keep = np.asarray(keep, dtype=np.int64)
    confidences = np.asarray(prediction.confidences, dtype=np.float64)
    order = keep[np.argsort(-confidences[keep], kind='stable')]
    smoothed = [smooth_path(prediction.paths[k], options.path_smoothing) for k in order]
    kept, duplicates = suppress_duplicates(smoothed, options.duplicate_distance,
                                           options.duplicate_overlap)
    return order, smoothed, kept, duplicates


def _executed(smoothed, kept, duplicates, settings):
    """
    Return ``(trajectories, skipped)``: what the planner would execute of ``smoothed``.

    The survivors ``kept`` of the duplicate test are ordered, turned, split, retried and
    replaced by a spare duplicate as the planner does it
    (:func:`foldpath_ros.execution.order_and_retime` with ``settings``,
    :attr:`ScoreOptions.execution_settings`); ``skipped`` counts the strokes no prediction of
    which retimed.
    """
    result = order_and_retime(smoothed, kept, settings, 1,
                              alternates=spare_duplicates(duplicates))
    return result.trajectories, len(result.dropped)


def seeded_scan(mesh, index):
    """Return the :class:`ScannedSurface` the scoring snaps sample ``index``'s paths onto."""
    from foldpath_ros.data.surface import sample_surface

    return ScannedSurface(sample_surface(mesh.vertices, mesh.faces, SCAN_POINTS,
                                         np.random.default_rng(index)))


def _on_surface(prediction, mesh, index, max_offset, max_angle):
    """
    Return ``prediction`` with its paths snapped onto a seeded scan of ``mesh``, then turned.

    As the planner does (:func:`~foldpath_ros.execution.surface_directions.onto_surface`):
    moved by at most ``max_offset`` m, directions turned to the scan's planes within
    ``max_angle`` degrees (each 0: off).
    """
    surface = seeded_scan(mesh, index)
    return SamplePrediction(paths=[onto_surface(path, surface, max_offset, max_angle)
                                   for path in prediction.paths],
                            confidences=prediction.confidences)


def _ap_input(pred_root, data_root, category, name, index, options, scale):
    """
    Read one sample and its prediction and prepare them for AP as :func:`score_category` does.

    Returns ``(sample, prediction, normalization, predicted paths, GT paths)``: the prediction
    snapped onto the part's seeded scan and turned to it when ``options.surface_snap`` or
    ``options.surface_directions`` is above 0, both path lists
    normalised by ``scale`` about the mesh, the GT densified to ``options.gt_max_spacing``.
    """
    from foldpath_ros.data import paintnet
    from foldpath_ros.data.normalize import Normalization

    sample = paintnet.read_sample(Path(data_root) / category / name)
    prediction = read_prediction(pred_root, category, name)
    if needs_surface(options.surface_snap, options.surface_directions) and prediction.paths:
        prediction = _on_surface(prediction, sample.mesh, index, options.surface_snap,
                                 options.surface_directions)
    norm = Normalization.for_mesh(sample.mesh.vertices, scale)
    spacing = options.gt_max_spacing / scale  # normalised units
    gt_norm = [ap_dtw.densify_path(norm.to_model(p), spacing) for p in sample.paths]
    pred_norm = [norm.to_model(np.asarray(p, dtype=np.float64)) for p in prediction.paths]
    return sample, prediction, norm, pred_norm, gt_norm


def fscore_matrices(pred_root, data_root, category, split='train', options=None,
                    with_duplicates=False):
    """
    Return ``(fscores, confidences)`` of a category's predictions, one entry per sample.

    ``fscores[i]`` is the (N, G) F-score matrix :func:`score_category` ranks for AP (same
    snap, normalisation and tolerances, ``options`` a :class:`ScoreOptions`), ``confidences[i]``
    the (N,) confidences, over the first ``options.max_samples`` parts of ``split``.

    ``with_duplicates``: return ``(fscores, confidences, duplicates)``, ``duplicates[i]`` (N,)
    bool, the predictions the planner would drop as repeats of more confident ones (the same
    snapped predictions, low-pass filtered and tested with ``options.duplicate_distance`` and
    ``duplicate_overlap``, :func:`_duplicate_mask`), read and snapped once with the rest.
    """
    from foldpath_ros.data import paintnet

    options = options or ScoreOptions()
    scale = paintnet.dataset_scale_factor(data_root, [category])
    names = paintnet.read_split(data_root, category, split)[:options.max_samples]
    if not names:
        raise ValueError(f'{data_root}/{category}: the {split} split is empty')
    inputs, confidences, duplicates = [], [], []
    for index, name in enumerate(names):
        _, prediction, _, pred_norm, gt_norm = _ap_input(pred_root, data_root, category, name,
                                                         index, options, scale)
        inputs.append((pred_norm, gt_norm))
        confidences.append(np.asarray(prediction.confidences, dtype=np.float64))
        if with_duplicates:
            duplicates.append(_duplicate_mask(prediction, options))
    fscores = ap_dtw.dataset_fscores(inputs, workers=options.workers, delta=options.delta,
                                     theta_deg=options.theta_deg)
    if with_duplicates:
        return fscores, confidences, duplicates
    return fscores, confidences


def _pcd_gt(gt_paths, poses_per_path):
    from foldpath_ros.data.sampling import resample_path
    s = np.linspace(-1.0, 1.0, poses_per_path)
    return [resample_path(path, s) for path in gt_paths]


def score_category(pred_root, data_root, category, split='test', options=None, progress=None):
    """
    Score one category's predictions.

    Parameters
    ----------
    pred_root
        the predictions folder (layout in :mod:`.predictions`).
    data_root
        the PaintNet-format data set.
    category
        the category folder name.
    split
        'test' or 'train'.
    options
        a :class:`ScoreOptions`.
    progress
        optional ``tqdm``-like wrapper for per-sample progress.

    Returns
    -------
    ``(summary dict, list of SampleScore)``.

    """
    from foldpath_ros.data import paintnet

    options = options or ScoreOptions()
    wrap = progress or (lambda iterable, **_: iterable)
    scale = paintnet.dataset_scale_factor(data_root, [category])
    names = paintnet.read_split(data_root, category, split)
    if options.max_samples is not None:
        names = names[:options.max_samples]
    if not names:
        raise ValueError(f'{data_root}/{category}: the {split} split is empty')
    execution = options.execution_settings
    samples, ap_inputs, confidences = [], [], []
    for index, name in enumerate(wrap(names, desc=f'{category}: PCD, coverage', unit='sample')):
        sample, prediction, norm, pred_norm, gt_norm = _ap_input(
            pred_root, data_root, category, name, index, options, scale)
        ap_inputs.append((pred_norm, gt_norm))
        confidences.append(prediction.confidences)
        keep = _confident(prediction, options.confidence_threshold)
        score = SampleScore(category=category, name=name, predictions=len(prediction.paths),
                            confident=int(keep.size), gt_paths=len(sample.paths),
                            above_threshold=int(np.sum(np.asarray(prediction.confidences)
                                                       >= options.confidence_threshold)))
        # what the planner would publish at the threshold: duplicates out
        order, smoothed, kept, duplicates = _candidates(prediction, keep, options)
        published_indices = order[kept]
        score.published = len(published_indices)
        if published_indices.size:
            per_path = int(np.median([len(pred_norm[k]) for k in published_indices]))
            gt_resampled = [norm.to_model(p) for p in _pcd_gt(sample.paths, max(per_path, 2))]
            score.pcd = pose_chamfer([pred_norm[k] for k in published_indices], gt_resampled)
        do_coverage = options.coverage and (options.coverage_samples is None
                                            or index < options.coverage_samples)
        keep_detail = index < options.keep_samples
        if do_coverage:
            mesh = paint.PaintMesh(sample.mesh, options.spray_model.max_face_edge)
            reference_traj, _ = retime_all(sample.paths, options.retime_limits)
            # ordered, retried, turned round, split or replaced as the planner does it
            predicted_traj, skipped = _executed(smoothed, kept, duplicates, execution)
            score.retime_skipped = skipped
            reference = paint.simulate_thickness(mesh, reference_traj, options.spray_model)
            predicted = paint.simulate_thickness(mesh, predicted_traj, options.spray_model)
            if np.any(reference > 0):
                result = paint.coverage(reference, predicted, mesh.areas)
                score.coverage_percent = result.coverage_percent
                score.uniformity_cv = result.uniformity_cv
                score.reference_cv = paint.coverage(reference, reference, mesh.areas) \
                    .uniformity_cv
            if keep_detail:
                score.detail = {'mesh': mesh, 'reference_film': reference,
                                'predicted_film': predicted, 'retime_skipped': skipped}
        if keep_detail:
            score.detail = dict(score.detail or {}, mesh_m=sample.mesh,
                                gt_paths=sample.paths,
                                pred_paths=[prediction.paths[k] for k in published_indices])
        samples.append(score)
    fscore_progress = None if progress is None else (
        lambda iterable, **kwargs: progress(iterable, desc=f'{category}: AP_DTW',
                                            unit='sample', **kwargs))
    fscores = ap_dtw.dataset_fscores(ap_inputs, workers=options.workers,
                                     progress=fscore_progress, delta=options.delta,
                                     theta_deg=options.theta_deg)
    for score, matrix in zip(samples, fscores):
        score.best_fscores = (matrix.max(axis=0).tolist() if matrix.size else
                              [0.0] * score.gt_paths)
    summary = ap_dtw.ap_summary(fscores, confidences)
    pcds = np.array([s.pcd for s in samples])
    coverages = np.array([s.coverage_percent for s in samples])
    cvs = np.array([s.uniformity_cv for s in samples])
    summary.update({
        'PCD': _nanmean(pcds),
        'coverage': _nanmean(coverages),
        'uniformity_cv': _nanmean(cvs),
        'reference_uniformity_cv': _nanmean(np.array([s.reference_cv for s in samples])),
        'samples': len(samples),
        'samples_without_prediction': int(np.sum(np.isnan(pcds))),
        'coverage_samples': int(np.sum(~np.isnan(coverages))),
        'retime_skipped': int(sum(s.retime_skipped for s in samples)),
        'predictions': int(sum(s.predictions for s in samples)),
        'gt_paths': int(sum(s.gt_paths for s in samples)),
        # paths per part at the threshold against the expert's: duplicates of one stroke
        # count here (and as false positives in AP), not as coverage
        'paths_per_part': float(np.mean([s.above_threshold for s in samples])),
        # what the planner would publish of them (duplicates out)
        'published_per_part': float(np.mean([s.published for s in samples])),
        'gt_paths_per_part': float(np.mean([s.gt_paths for s in samples])),
        'scale_m': scale,
    })
    return summary, samples


def _nanmean(values):
    values = values[~np.isnan(values)]
    return float(values.mean()) if values.size else float('nan')


def categories_present(data_root, split='test'):
    """Return the known categories that have a ``<split>_split.json`` in ``data_root``."""
    from foldpath_ros.data import paintnet
    from foldpath_ros.data.parts import CATEGORIES
    found = [c for c in CATEGORIES if paintnet.split_path(data_root, c, split).is_file()]
    if not found:
        raise FileNotFoundError(f'{data_root}: no category with a {split}_split.json '
                                f'(expected some of {", ".join(CATEGORIES)})')
    return found


def score_predictions(pred_root, data_root, split='test', categories=None, options=None,
                      progress=None):
    """
    Score a predictions folder on every category (or those listed).

    Returns
    -------
    ``(summaries {category: dict}, samples {category: [SampleScore]})``.

    """
    if not Path(pred_root).is_dir():
        raise FileNotFoundError(f'{pred_root}: predictions folder not found')
    if not Path(data_root).is_dir():
        raise FileNotFoundError(f'{data_root}: data set folder not found')
    categories = list(categories) if categories else categories_present(data_root, split)
    summaries, samples = {}, {}
    for category in categories:
        summaries[category], samples[category] = score_category(
            pred_root, data_root, category, split, options, progress)
    return summaries, samples
