"""
Evaluation report: the paper-layout table (Markdown + JSON) and PNG figures.

``write_report(out_dir, summaries, samples, ...)`` writes::

    <out>/report.md                  the table per category, settings, how to read it
    <out>/report.json                the same numbers, per-tau APs, per-sample scores
    <out>/figures/paths_<cat>.png    a few samples: GT paths (black) and predictions (colours)
    <out>/figures/coverage_<cat>.png the film of the expert paths and of the predictions

``comparison_table(report_dirs)`` puts several reports (FoldPath, the Path-wise head, the
retrieval baseline, ...) side by side in the paper's layout: one block per category, one row
per method.
"""
import json
import math
from pathlib import Path

import numpy as np

COLUMNS = (
    ('PCD', 'PCD ↓', '{:.1f}'),
    ('AP_DTW_50', 'AP<sub>DTW</sub><sup>50</sup> ↑', '{:.1f}'),
    ('AP_DTW', 'AP<sub>DTW</sub> ↑', '{:.1f}'),
    ('AP_DTW_easy', 'AP<sub>DTW</sub><sup>easy</sup> ↑', '{:.1f}'),
    ('coverage', 'Coverage % ↑', '{:.1f}'),
    ('uniformity_cv', 'Film CV ↓', '{:.2f}'),
    ('paths_per_part', 'Paths/part ≥ thr.', '{:.1f}'),
    ('published_per_part', 'Published/part', '{:.1f}'),
    ('gt_paths_per_part', 'Expert paths/part', '{:.1f}'),
)


def _cell(value, fmt):
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return '–'
    return fmt.format(value)


def markdown_table(summaries, method):
    """Return the Markdown table: one row per category, the paper's columns plus film CV."""
    header = ['Category', 'Method'] + [title for _, title, _ in COLUMNS] + ['Samples']
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for category, summary in summaries.items():
        cells = [category, method] + [_cell(summary.get(key), fmt) for key, _, fmt in COLUMNS]
        cells.append(str(summary['samples']))
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return None if math.isnan(value) or math.isinf(value) else value
    if isinstance(value, np.integer):
        return int(value)
    return value


def write_report(out_dir, summaries, samples, method, settings, figures=True):
    """
    Write ``report.md``, ``report.json`` and (optionally) figures into ``out_dir``.

    Parameters
    ----------
    out_dir
        the report folder (created).
    summaries
        ``{category: summary dict}`` from :func:`foldpath_ros.metrics.scoring.score_predictions`.
    samples
        ``{category: [SampleScore]}`` from the same call.
    method
        the method's name for the table (e.g. the checkpoint file name, 'retrieval').
    settings
        dict of what was run (data, split, thresholds), recorded in both files.
    figures
        draw the PNG figures.

    Returns
    -------
    the list of files written.

    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    table = markdown_table(summaries, method)
    lines = [f'# Evaluation: {method}', '', table, '',
             'PCD: PaintNet pose-wise chamfer x 10^4 (lower is better). AP<sub>DTW</sub>: mean '
             'AP over F-score thresholds 0.50:0.05:0.95, <sup>50</sup> at 0.5, <sup>easy</sup> '
             'over 0.05:0.05:0.50 (0-100, higher is better). Coverage: share of the '
             'expert-painted area the predictions also paint (simulated spray, '
             '`foldpath_ros/metrics/coverage.py`). Film CV: coefficient of variation of the '
             "predictions' film thickness over the area they cover. Paths/part: predictions "
             'at or above the confidence threshold, duplicates of one stroke included, beside '
             "the expert's count. Published/part: of those, what the node would publish, "
             'duplicates of more confident ones out: the paths PCD and coverage score.', '',
             '## Settings', '']
    lines += [f'- {key}: `{value}`' for key, value in settings.items()]
    lines += ['', '## Per category', '']
    for category, summary in summaries.items():
        lines.append(f'- **{category}**: {summary["samples"]} samples, '
                     f'{summary["predictions"]} predictions, {summary["gt_paths"]} GT paths, '
                     f'{summary["samples_without_prediction"]} samples without prediction, '
                     f'coverage simulated on {summary["coverage_samples"]} samples '
                     f'({summary["retime_skipped"]} predicted paths not retimable) '
                     f'(expert film CV {_cell(summary["reference_uniformity_cv"], "{:.2f}")}), '
                     f'scale {summary["scale_m"]:.4f} m')
    if figures:
        figure_files = draw_figures(out / 'figures', samples)
        written += figure_files
        if figure_files:
            lines += ['', '## Figures', '']
            lines += [f'![{f.stem}](figures/{f.name})' for f in figure_files]
    (out / 'report.md').write_text('\n'.join(lines) + '\n', encoding='utf-8')
    document = {
        'method': method,
        'settings': settings,
        'categories': summaries,
        'samples': {category: [{key: value for key, value in vars(s).items() if key != 'detail'}
                               for s in scores] for category, scores in samples.items()},
    }
    (out / 'report.json').write_text(json.dumps(_jsonable(document), indent=1) + '\n',
                                     encoding='utf-8')
    return [out / 'report.md', out / 'report.json'] + written


def comparison_table(report_dirs):
    """
    Return a Markdown table comparing several reports, one block per category as in the paper.

    Parameters
    ----------
    report_dirs
        folders holding a ``report.json`` each (from ``foldpath eval`` or ``foldpath score``).

    Returns
    -------
    the Markdown text.

    """
    reports = []
    for folder in report_dirs:
        path = Path(folder) / 'report.json'
        if not path.is_file():
            raise FileNotFoundError(f'{path}: not found (expected a foldpath eval/score report)')
        try:
            reports.append(json.loads(path.read_text(encoding='utf-8')))
        except json.JSONDecodeError as error:
            raise ValueError(f'{path}: not valid JSON ({error})') from None
    categories = []
    for report in reports:
        categories += [c for c in report['categories'] if c not in categories]
    header = ['Method'] + [title for _, title, _ in COLUMNS]
    lines = []
    for category in categories:
        lines += [f'**{category.upper()}**', '', '| ' + ' | '.join(header) + ' |',
                  '|' + '---|' * len(header)]
        for report in reports:
            summary = report['categories'].get(category)
            if summary is None:
                continue
            cells = [report['method']] + [
                _cell(float('nan') if summary.get(key) is None else summary[key], fmt)
                for key, _, fmt in COLUMNS]
            lines.append('| ' + ' | '.join(cells) + ' |')
        lines.append('')
    return '\n'.join(lines)


def _axes_equal(ax, points):
    low, high = points.min(axis=0), points.max(axis=0)
    centre, radius = (low + high) / 2, (high - low).max() / 2 or 1.0
    ax.set_xlim(centre[0] - radius, centre[0] + radius)
    ax.set_ylim(centre[1] - radius, centre[1] + radius)
    ax.set_zlim(centre[2] - radius, centre[2] + radius)


def draw_figures(folder, samples):
    """Draw path and coverage figures for the samples that kept details; return the files."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for category, scores in samples.items():
        kept = [s for s in scores if s.detail and 'gt_paths' in s.detail]
        if kept:
            figure = plt.figure(figsize=(5 * len(kept), 5))
            for column, score in enumerate(kept, start=1):
                ax = figure.add_subplot(1, len(kept), column, projection='3d')
                mesh = score.detail['mesh_m']
                ax.add_collection3d(Poly3DCollection(mesh.triangles, facecolor=(0.8, 0.8, 0.8),
                                                     edgecolor='none', alpha=0.25))
                for path in score.detail['gt_paths']:
                    ax.plot(*path[:, :3].T, color='black', linewidth=1.0, linestyle='--')
                colours = plt.cm.tab10(np.linspace(0, 1, 10))
                for k, path in enumerate(score.detail['pred_paths']):
                    ax.plot(*np.asarray(path)[:, :3].T, color=colours[k % 10], linewidth=1.6)
                _axes_equal(ax, np.asarray(mesh.vertices))
                f = ', '.join(f'{v:.2f}' for v in score.best_fscores[:6])
                ax.set_title(f'{score.name}\nGT (black, dashed) vs {score.confident} predicted'
                             f'\nbest F per GT: {f}{"…" if score.gt_paths > 6 else ""}',
                             fontsize=8)
                ax.set_axis_off()
            path = folder / f'paths_{category}.png'
            figure.tight_layout()
            figure.savefig(path, dpi=110)
            plt.close(figure)
            files.append(path)
        films = [s for s in scores if s.detail and 'reference_film' in s.detail]
        if films:
            score = films[0]
            mesh = score.detail['mesh']
            reference = score.detail['reference_film'] * 1e6  # micrometres
            predicted = score.detail['predicted_film'] * 1e6
            top = max(float(np.percentile(reference[reference > 0], 99))
                      if np.any(reference > 0) else 1.0, 1e-9)
            figure = plt.figure(figsize=(11, 5))
            for column, (film, title) in enumerate(
                    ((reference, 'expert paths'), (predicted, 'predicted paths')), start=1):
                ax = figure.add_subplot(1, 2, column, projection='3d')
                colours = plt.cm.viridis(np.clip(film / top, 0, 1))
                colours[film <= 0] = (0.85, 0.85, 0.85, 1.0)
                ax.add_collection3d(Poly3DCollection(mesh.mesh.triangles, facecolors=colours,
                                                     edgecolor='none'))
                _axes_equal(ax, mesh.centroids)
                ax.set_axis_off()
                ax.set_title(f'{score.name}: film of the {title} (µm)', fontsize=9)
            mappable = plt.cm.ScalarMappable(cmap='viridis',
                                             norm=matplotlib.colors.Normalize(0, top))
            figure.colorbar(mappable, ax=figure.axes, shrink=0.6,
                            label='film thickness (µm); grey: no paint')
            figure.suptitle(f'{category}: coverage {score.coverage_percent:.1f} %, '
                            f'film CV {score.uniformity_cv:.2f}', fontsize=10)
            path = folder / f'coverage_{category}.png'
            figure.savefig(path, dpi=110)
            plt.close(figure)
            files.append(path)
    return files
