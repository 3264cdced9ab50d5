"""The run's log read back: ``metrics.jsonl`` records and the loss-curve figure."""
import json
from pathlib import Path


def read_metrics(path):
    """Return the records of a ``metrics.jsonl`` file as a list of dicts."""
    records = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as error:
            raise ValueError(f'{path}:{number}: not JSON: {error}') from None
    return records


def plot_loss_curve(metrics_path, png_path):
    """Plot train and held-out loss terms against the step from ``metrics.jsonl`` into a PNG."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    records = read_metrics(metrics_path)
    train = [r for r in records if r.get('kind') == 'train']
    heldout = [r for r in records if r.get('kind') == 'eval']
    figure, axes = plt.subplots(1, 2, figsize=(11, 4))
    for key, colour in (('loss', 'k'), ('position', 'tab:blue'), ('orientation', 'tab:green'),
                        ('conf', 'tab:red')):
        if train:
            axes[0].plot([r['step'] for r in train], [r[key] for r in train], colour,
                         alpha=0.5, label=f'train {key}')
        if heldout:
            axes[0].plot([r['step'] for r in heldout], [r[key] for r in heldout], colour,
                         linestyle='--', marker='o', markersize=3, label=f'held-out {key}')
    axes[0].set_yscale('log')
    axes[0].set_xlabel('step')
    axes[0].set_ylabel('loss (normalised units)')
    axes[0].legend(fontsize=7)
    if heldout:
        for key in ('fproxy', 'recall50', 'precision50'):
            axes[1].plot([r['step'] for r in heldout], [r.get(key, 0.0) for r in heldout],
                         marker='o', markersize=3, label=f'held-out {key}')
        axes[1].set_ylim(0.0, 1.0)
        axes[1].legend(fontsize=7)
    axes[1].set_xlabel('step')
    figure.tight_layout()
    figure.savefig(png_path, dpi=100)
    plt.close(figure)
