"""A training state written before the train/ redesign resumes with today's code."""
import hashlib
import json
from pathlib import Path
import shutil

from foldpath_ros.model.config import model_config_from_dict
import pytest
import torch

FIXTURES = Path(__file__).parent / 'fixtures'
OLD_RUN = FIXTURES / 'pre_redesign_state'
LOGGED_PER_RUN = ('samples_per_s', 'seconds')  # timings, not results
ADDED_SINCE = ('fshape',)  # held-out measures logged since the fixture was recorded


def _records(run_dir):
    return [json.loads(line) for line in (run_dir / 'metrics.jsonl').read_text().splitlines()
            if line.strip()]


def _results(record):
    return {key: value for key, value in record.items() if key not in LOGGED_PER_RUN}


def _approx(value):
    return pytest.approx(value, rel=1e-5, abs=1e-7) if isinstance(value, float) else value


def test_old_state_restores_step_optimizer_scheduler_and_rng(tmp_path):
    """Restoring the old state gives its counters, Adam moments, schedule and RNG state."""
    from foldpath_ros.data.streaming import StreamingParts
    from foldpath_ros.train.config import TrainConfig
    from foldpath_ros.train.sources import StreamData
    from foldpath_ros.train.trainer import Trainer

    run = tmp_path / 'run'
    shutil.copytree(OLD_RUN, run)
    document = json.loads((run / 'run_config.json').read_text())
    config = TrainConfig.from_dict(document['train'])
    stream = StreamingParts(config.categories, seed_start=config.stream_seed_start,
                            num_points=document['model']['num_points'],
                            scale=document['normalization_scale'], centre=config.centre)
    saved = torch.load(OLD_RUN / 'train_state.pt', weights_only=True)
    rng = torch.get_rng_state()
    try:
        trainer = Trainer(model_config_from_dict(document['model']), config, run,
                          StreamData(stream, config, 0, 1), [], document['normalization_scale'],
                          document['categories'], resume=True, progress=False)
        assert torch.equal(torch.get_rng_state(), saved['torch_rng'])
    finally:
        torch.set_rng_state(rng)
    assert (trainer.step, trainer.samples_seen, trainer.best_heldout) == (
        4, 8, saved['best_heldout'])
    assert trainer.scheduler.last_epoch == 4
    assert trainer.scheduler.get_last_lr() == saved['scheduler']['_last_lr']
    restored = trainer.optimizer.state_dict()['state']
    assert sorted(restored) == sorted(saved['optimizer']['state'])
    for index, moments in saved['optimizer']['state'].items():
        assert float(restored[index]['step']) == 4.0
        for key in ('exp_avg', 'exp_avg_sq'):
            assert torch.equal(restored[index][key], moments[key]), (index, key)


def test_old_state_resumes_to_the_end_as_the_old_code_did(tmp_path):
    """``foldpath train --resume`` on the old folder continues at step 5 with the old losses."""
    from foldpath_ros.cli import main

    run = tmp_path / 'run'
    shutil.copytree(OLD_RUN, run)
    expected = json.loads((FIXTURES / 'pre_redesign_state.expected.json').read_text())
    before = _records(run)
    assert main(['train', '--out', str(run), '--resume', '--no-progress']) == 0
    records = _records(run)
    assert records[:len(before)] == before  # the old log is kept, not restarted
    assert [r['step'] for r in records if r['kind'] == 'train'] == list(range(1, 9))
    continued = [_results(r) for r in records[len(before):]]
    assert len(continued) == len(expected['records'])
    for got, wanted in zip(continued, expected['records']):
        if wanted['kind'] == 'eval':  # a new held-out measure, logged beside the old ones
            assert all(0.0 <= got.pop(key) <= 1.0 for key in ADDED_SINCE)
        assert sorted(got) == sorted(wanted)
        assert got == {key: _approx(value) for key, value in wanted.items()}
    state = torch.load(run / 'train_state.pt', weights_only=True)
    assert (state['step'], state['samples_seen']) == (expected['step'], expected['samples_seen'])
    assert state['scheduler']['last_epoch'] == expected['scheduler_last_epoch']
    assert sorted({float(v['step']) for v in state['optimizer']['state'].values()}) == \
        expected['adam_steps']
    rng = hashlib.sha256(state['torch_rng'].numpy().tobytes()).hexdigest()
    assert rng == expected['torch_rng_sha256']
    from safetensors.torch import load_file

    weights = load_file(str(run / 'last.safetensors'))
    assert sorted(weights) == sorted(expected['weight_sums'])
    # An in_proj_bias is a third the attention's key bias, whose true gradient is zero (softmax
    # ignores a shift shared by all keys): Adam turns its float-level gradient noise into steps
    # of about lr, which differ between hosts (3e-5 on one, under 1e-5 on those before). The
    # losses above and every other tensor check the resume.
    noisy = [name for name in expected['weight_sums'] if name.endswith('in_proj_bias')]
    assert len(noisy) == 2  # the decoder layer's self- and cross-attention
    for name, total in expected['weight_sums'].items():
        if name not in noisy:
            got = float(weights[name].double().sum())
            assert got == pytest.approx(total, rel=1e-4, abs=1e-5), name
