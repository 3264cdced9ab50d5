"""Tests of the trainer: overfitting, exact resume, DDP equivalence, the CLI."""
import json
import os
from pathlib import Path
import socket

from foldpath_ros.data.streaming import make_item
from foldpath_ros.model.checkpoint import load_checkpoint
from foldpath_ros.model.config import model_config_from_dict
from foldpath_ros.train.config import TrainConfig
from foldpath_ros.train.curves import read_metrics
from foldpath_ros.train.sources import MapData, StreamData
from foldpath_ros.train.trainer import Trainer
import numpy as np
import pytest
import torch
import trimesh

TINY = {
    'num_points': 128, 'num_queries': 4, 'width': 32, 'train_waypoints': 16,
    'test_waypoints': 32,
    'encoder': {'set_abstraction': [
        {'num_centroids': 64, 'radius': 0.4, 'num_neighbours': 8, 'channels': [16, 32]},
        {'num_centroids': 16, 'radius': 0.8, 'num_neighbours': 8, 'channels': [32, 32]}]},
    'decoder': {'num_layers': 1, 'num_heads': 2, 'ffn_dim': 32},
    'head': {'hidden_dim': 32, 'num_layers': 2, 'activation': 'relu'},
}
NO_AUGMENT = {'rotate_z': False, 'mirror_probability': 0.0, 'scale_range': (1.0, 1.0)}


def box_sample():
    """Return one synthetic item: a real box surface sample with two straight passes."""
    mesh = trimesh.creation.box(extents=(1.0, 0.8, 0.6))
    points = trimesh.sample.sample_surface(mesh, 128, seed=0)[0].astype(np.float32)
    first = np.array([[0.5, -0.4, -0.2, -1, 0, 0], [0.5, 0.4, -0.2, -1, 0, 0],
                      [0.5, 0.4, 0.2, -1, 0, 0]], np.float32)
    second = np.array([[-0.5, -0.4, 0.0, 1, 0, 0], [-0.5, 0.4, 0.0, 1, 0, 0]], np.float32)
    return {'points': points, 'paths': [first, second], 'category': 'cuboids', 'name': 'box',
            'centre': np.zeros(3), 'scale': 1.0}


def procedural_items(count, seed_start=5_000):
    """Return ``count`` real procedural items (128 points) over all categories."""
    categories = ('cuboids', 'windows', 'shelves', 'containers')
    return [make_item(categories[i % 4], seed_start + i // 4, 128, 1.0) for i in range(count)]


def trainer(out_dir, items, heldout=(), **overrides):
    """Return a Trainer of the tiny model on a map dataset of ``items``."""
    settings = {'batch_size': 2, 'epochs': 3, 'lr': 3e-3, 'workers': 0, 'log_every': 1,
                'checkpoint_minutes': 0.0, 't_min': 8, 't_max': 24, 'heldout_size': 2}
    extra = {key: overrides.pop(key) for key in ('resume', 'stop_at_step', 'init_from',
                                                 'init_optimizer') if key in overrides}
    settings.update(overrides)
    config = TrainConfig(**settings)
    return Trainer(model_config_from_dict(TINY), config, out_dir, MapData(items, config, 0, 1),
                   list(heldout), 1.0, ['cuboids'], progress=False, **extra)


def train_losses(run_dir):
    """Return ``{step: loss terms}`` of a run's train records."""
    return {r['step']: (r['loss'], r['position'], r['orientation'], r['conf'], r['T'])
            for r in read_metrics(run_dir / 'metrics.jsonl') if r['kind'] == 'train'}


@pytest.mark.slow
def test_tiny_model_overfits_one_sample(tmp_path):
    torch.manual_seed(0)
    item = box_sample()
    run = trainer(tmp_path, [item] * 2, [item], epochs=50, lr=1e-2, augment=NO_AUGMENT,
                  waypoint_spacing_m=None, eval_every=50, log_every=1)
    summary = run.run()
    losses = [v[0] for _, v in sorted(train_losses(tmp_path).items())]
    assert summary['reason'] == 'done' and len(losses) == 50
    assert np.mean(losses[-5:]) < np.mean(losses[:3]) / 10.0
    assert (tmp_path / 'loss_curve.png').stat().st_size > 1000
    best = load_checkpoint(tmp_path / 'best')
    assert best.metadata['step'] == 50 and best.categories == ('cuboids',)


def test_resume_continues_the_same_loss_curve(tmp_path):
    items = procedural_items(6)
    heldout = procedural_items(2, seed_start=9_000)
    full, split = tmp_path / 'full', tmp_path / 'split'
    trainer(full, items, heldout, eval_every=2, s_sampling='uniform').run()
    first = trainer(split, items, heldout, eval_every=2, s_sampling='uniform', stop_at_step=5)
    assert first.run()['reason'] == 'stop_at_step'
    assert max(train_losses(split)) == 5
    with open(split / 'metrics.jsonl', 'a') as stream:  # a line written after the checkpoint
        stream.write(json.dumps({'kind': 'train', 'step': 6, 'loss': -1.0}) + '\n')
    second = trainer(split, items, heldout, eval_every=2, s_sampling='uniform', resume=True)
    assert second.step == 5
    assert second.run()['reason'] == 'done'
    expected, got = train_losses(full), train_losses(split)
    assert sorted(expected) == sorted(got) == list(range(1, 10))
    for step in expected:
        assert got[step] == pytest.approx(expected[step], rel=1e-6, abs=1e-7), step
    weights_full = load_checkpoint(full / 'last').model.state_dict()
    weights_split = load_checkpoint(split / 'last').model.state_dict()
    for name, tensor in weights_full.items():
        assert torch.allclose(tensor, weights_split[name], atol=1e-6), name


def test_warmup_then_cosine_and_an_exact_resume_inside_the_warmup(tmp_path):
    """
    ``warmup_steps``: a linear climb, then the cosine to lr_min; resuming is exact.

    A run stopped inside the warm-up resumes to the same losses and rates.
    """
    items = procedural_items(6)
    full, split = tmp_path / 'full', tmp_path / 'split'
    settings = {'max_steps': 8, 'warmup_steps': 4, 'lr': 2e-3, 'lr_min': 2e-7}
    trainer(full, items, **settings).run()
    rates = {r['step']: r['lr'] for r in read_metrics(full / 'metrics.jsonl')
             if r['kind'] == 'train'}
    # the rate logged at step k is the one step k + 1 uses: (k + 1) / 4 of lr while warming up
    assert [rates[k] for k in (1, 2, 3)] == pytest.approx([1e-3, 1.5e-3, 2e-3])
    cosine = [2e-7 + (2e-3 - 2e-7) * 0.5 * (1 + np.cos(np.pi * (k - 4) / 4))
              for k in (4, 5, 6, 8)]
    assert [rates[k] for k in (4, 5, 6, 8)] == pytest.approx(cosine)
    trainer(split, items, stop_at_step=2, **settings).run()
    trainer(split, items, resume=True, **settings).run()
    expected, got = train_losses(full), train_losses(split)
    assert sorted(got) == list(range(1, 9))
    for step in expected:
        assert got[step] == pytest.approx(expected[step], rel=1e-6, abs=1e-7), step
    with pytest.raises(ValueError, match='warmup_steps .8. must be below'):
        TrainConfig(max_steps=8, warmup_steps=8)
    with pytest.raises(ValueError, match='train.warmup_steps'):
        TrainConfig(warmup_steps=-1)


@pytest.mark.slow
def test_stream_resume_mid_epoch_and_workers(tmp_path):
    from foldpath_ros.data.streaming import StreamingParts

    stream = StreamingParts(('cuboids', 'shelves'), seed_start=20_000, num_points=128,
                            scale=1.0, length=64)

    def run(out, workers, **extra):
        config = TrainConfig(batch_size=2, max_steps=6, stream_epoch_size=8, lr=1e-3,
                             workers=workers, log_every=1, checkpoint_minutes=0.0, t_min=8,
                             t_max=16, heldout_size=1, categories=('cuboids', 'shelves'))
        return Trainer(model_config_from_dict(TINY), config, out,
                       StreamData(stream, config, 0, 1), [], 1.0, ['cuboids', 'shelves'],
                       progress=False, **extra).run()

    run(tmp_path / 'full', 0)
    run(tmp_path / 'split', 1, stop_at_step=3)  # a worker process, stopped mid-epoch
    run(tmp_path / 'split', 0, resume=True)
    expected, got = train_losses(tmp_path / 'full'), train_losses(tmp_path / 'split')
    assert sorted(got) == list(range(1, 7))
    for step in expected:
        assert got[step] == pytest.approx(expected[step], rel=1e-6, abs=1e-7), step


def test_bad_resume_and_config_are_refused(tmp_path):
    from foldpath_ros.train.distributed import Distributed

    items = procedural_items(4)
    with pytest.raises(FileNotFoundError, match='train_state.pt'):
        trainer(tmp_path / 'none', items, resume=True)
    trainer(tmp_path / 'run', items, epochs=1).run()
    with pytest.raises(ValueError, match='already holds a run'):
        trainer(tmp_path / 'run', items, epochs=1)
    with pytest.raises(ValueError, match=r"\['lr'\]"):
        trainer(tmp_path / 'run', items, epochs=1, lr=1e-2, resume=True)
    (tmp_path / 'run' / 'train_state.pt').write_bytes(b'not a torch file')
    with pytest.raises(ValueError, match='train_state.pt'):
        trainer(tmp_path / 'run', items, epochs=1, resume=True)
    with pytest.raises(ValueError, match='s_sampling'):
        TrainConfig(s_sampling='random')
    with pytest.raises(ValueError, match='unknown field'):
        TrainConfig.from_dict({'batchsize': 4})
    with pytest.raises(ValueError, match='divisible'):
        config = TrainConfig(batch_size=3)
        Trainer(model_config_from_dict(TINY), config, tmp_path / 'x',
                MapData(items, config, 0, 2), [], 1.0, ['cuboids'],
                dist_info=Distributed(0, 2), progress=False)


def _ddp_worker(rank, world, port, out_dir, items):
    os.environ.update(MASTER_ADDR='127.0.0.1', MASTER_PORT=str(port), RANK=str(rank),
                      WORLD_SIZE=str(world), LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from foldpath_ros.train.distributed import init_distributed

    dist_info = init_distributed('cpu')
    config = TrainConfig(batch_size=4, epochs=2, lr=3e-3, workers=0, log_every=1,
                         checkpoint_minutes=0.0, t_min=8, t_max=24)
    Trainer(model_config_from_dict(TINY), config, out_dir,
            MapData(items, config, dist_info.rank, dist_info.world), [], 1.0, ['cuboids'],
            dist_info=dist_info, progress=False).run()
    # Both ranks past their last collective before either tears gloo down.
    torch.distributed.barrier()
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_two_process_gloo_matches_one_process(tmp_path):
    items = procedural_items(8)
    with socket.socket() as probe:
        probe.bind(('127.0.0.1', 0))
        port = probe.getsockname()[1]
    torch.multiprocessing.spawn(_ddp_worker, args=(2, port, tmp_path / 'ddp', items),
                                nprocs=2, join=True)
    config = TrainConfig(batch_size=4, epochs=2, lr=3e-3, workers=0, log_every=1,
                         checkpoint_minutes=0.0, t_min=8, t_max=24)
    Trainer(model_config_from_dict(TINY), config, tmp_path / 'one',
            MapData(items, config, 0, 1), [], 1.0, ['cuboids'], progress=False).run()
    expected, got = train_losses(tmp_path / 'one'), train_losses(tmp_path / 'ddp')
    assert sorted(got) == sorted(expected) == [1, 2, 3, 4]
    for step in expected:
        assert got[step] == pytest.approx(expected[step], rel=1e-4, abs=1e-5), step
    one = load_checkpoint(tmp_path / 'one' / 'last').model.state_dict()
    ddp = load_checkpoint(tmp_path / 'ddp' / 'last').model.state_dict()
    for name, tensor in one.items():
        assert torch.allclose(tensor, ddp[name], atol=1e-4), name


def test_confidence_head_only_training_keeps_every_other_weight(tmp_path):
    """``trainable: confidence_head`` moves the confidence head only; it needs --init."""
    items = procedural_items(4)
    trainer(tmp_path / 'start', items, epochs=1).run()
    start = tmp_path / 'start' / 'last.safetensors'
    run = trainer(tmp_path / 'ranked', items, epochs=2, init_from=start,
                  trainable='confidence_head', confidence_target='quality')
    run.run()
    before = load_checkpoint(start).model.state_dict()
    after = load_checkpoint(tmp_path / 'ranked' / 'last').model.state_dict()
    moved = {name for name in before if not torch.equal(before[name], after[name])}
    assert moved and all(name.startswith('confidence_head.') for name in moved), moved
    assert len(run.optimizer.param_groups[0]['params']) == len(
        list(run.model.confidence_head.parameters()))
    with pytest.raises(ValueError, match='give --init'):
        trainer(tmp_path / 'nothing', items, trainable='confidence_head')
    with pytest.raises(ValueError, match='train.trainable must be one of'):
        TrainConfig(trainable='decoder')


def test_matched_only_head_gives_the_full_gradient():
    from foldpath_ros.model.foldpath import FoldPath
    from foldpath_ros.train.criterion import SetCriterion, TrainingLoss
    from foldpath_ros.train.sources import collate
    from foldpath_ros.train.targets import build_targets

    torch.manual_seed(3)
    model = FoldPath(model_config_from_dict(TINY))
    batch = collate(procedural_items(3))
    s = torch.linspace(-1.0, 1.0, 20)
    targets = build_targets(batch['paths'], s)
    fast = TrainingLoss(model, SetCriterion(), match_waypoints=6)
    terms, out = fast(batch['points'], s, targets)
    match = out.match
    terms.total.backward()
    fast_grads = {n: p.grad.clone() for n, p in model.named_parameters()}
    model.zero_grad()
    poses, logits = model(batch['points'], s, confidence_logits=True)  # the paper's way
    full = SetCriterion()(poses, logits, targets, match, logits=True)  # same matching
    full.total.backward()
    assert full.total.item() == pytest.approx(terms.total.item(), rel=1e-5)
    for name, parameter in model.named_parameters():
        assert torch.allclose(parameter.grad, fast_grads[name], rtol=1e-4, atol=1e-6), name


def test_cli_train_stop_and_resume(tmp_path, capsys):
    import yaml

    from foldpath_ros.cli import main

    config = tmp_path / 'tiny.yaml'
    config.write_text(yaml.safe_dump({'model': TINY, 'train': {
        'batch_size': 2, 'max_steps': 4, 'stream_epoch_size': 4, 'log_every': 1,
        'heldout_size': 1, 't_min': 8, 't_max': 16, 'workers': 0, 'lr': 1e-3}}))
    out = tmp_path / 'run'
    common = ['--categories', 'cuboids', '--no-progress', '--threads', '1']
    assert main(['train', '--config', str(config), '--data', 'stream', '--out', str(out),
                 '--stop-at-step', '2'] + common) == 0
    assert 'continue with: foldpath train --out' in capsys.readouterr().out
    assert main(['train', '--out', str(out), '--resume', '--no-progress']) == 0
    records = read_metrics(out / 'metrics.jsonl')
    assert [r['step'] for r in records if r['kind'] == 'train'] == [1, 2, 3, 4]
    assert [r['step'] for r in records if r['kind'] == 'eval'] == [2, 4]
    assert (out / 'loss_curve.png').is_file() and (out / 'best.safetensors').is_file()
    assert load_checkpoint(out / 'last').metadata['step'] == 4
    # bad input: a clear error and exit status 1, never a traceback
    assert main(['train', '--out', str(tmp_path / 'nothing'), '--resume']) == 1
    assert 'run_config.json not found' in capsys.readouterr().err
    assert main(['train', '--out', str(out), '--resume', '--lr', '0.1']) == 1
    assert 'keeps its settings' in capsys.readouterr().err
    assert main(['train', '--config', str(config), '--data', 'stream', '--out',
                 str(tmp_path / 'x'), '--set', 'no_such_field=1'] + common) == 1
    assert 'unknown field' in capsys.readouterr().err
    assert main(['train', '--config', str(config), '--data', 'stream', '--out',
                 str(tmp_path / 'x'), '--set', 'lr=fast'] + common) == 1
    assert "train.lr must be a positive finite number <= 1, got 'fast'" in capsys.readouterr().err
    assert main(['train', '--config', str(config), '--data', str(tmp_path / 'missing'),
                 '--out', str(tmp_path / 'y')] + common) == 1
    assert 'not a folder' in capsys.readouterr().err


def test_non_finite_gradient_step_is_skipped(tmp_path):
    run = trainer(tmp_path, procedural_items(2), epochs=1)
    before = {n: p.detach().clone() for n, p in run.model.named_parameters()}
    parameter = next(run.model.parameters())
    handle = parameter.register_hook(lambda grad: grad * float('nan'))
    record = run.train_step(procedural_items(2))
    handle.remove()
    assert record['grad_norm'] is None and record['skipped_steps'] == 1
    for name, tensor in run.model.named_parameters():
        assert torch.equal(tensor, before[name]), name  # no update, nothing NaN
    record = run.train_step(procedural_items(2))
    assert record['grad_norm'] > 0 and record['skipped_steps'] == 1
    assert not torch.equal(next(run.model.parameters()), before[next(iter(before))])


def test_thread_split_step_gives_the_one_thread_gradient(tmp_path):
    """On 2 torch threads the batch runs as 2 single-threaded shares: same grads and terms."""
    items = procedural_items(4)
    s = torch.sort(torch.rand(12, generator=torch.Generator().manual_seed(0)) * 2 - 1).values
    results = []
    threads = torch.get_num_threads()
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            torch.manual_seed(0)
            run = trainer(tmp_path / f'run{count}', items, batch_size=4,
                          augment=NO_AUGMENT, match_waypoints=6)
            run.optimizer.zero_grad(set_to_none=True)
            record = run._forward_backward(items, s, normalizer=3.0)
            assert torch.get_num_threads() == count  # restored after the split
            results.append((record, {n: p.grad.clone()
                                     for n, p in run.model.named_parameters()}))
    finally:
        torch.set_num_threads(threads)
    (one_record, one_grads), (split_record, split_grads) = results
    assert sorted(one_record) == sorted(split_record)
    for key, value in one_record.items():
        assert split_record[key] == pytest.approx(value, rel=1e-5, abs=1e-7), key
    for name, grad in one_grads.items():
        torch.testing.assert_close(split_grads[name], grad, rtol=1e-4, atol=1e-6)


def test_init_warm_starts_from_a_checkpoint(tmp_path, capsys):
    """--init: the run starts from the checkpoint's weights; mismatches and --resume refused."""
    import yaml

    from foldpath_ros.cli import main
    from foldpath_ros.data.streaming import procedural_scale_factor
    from foldpath_ros.model.checkpoint import save_checkpoint
    from foldpath_ros.model.foldpath import build_model

    torch.manual_seed(123)
    scale = procedural_scale_factor(['cuboids'])  # what a cuboids stream run uses
    source = save_checkpoint(tmp_path / 'source', build_model(model_config_from_dict(TINY)),
                             normalization_scale=scale, categories=['cuboids'],
                             metadata={'step': 77, 'samples_seen': 1234})
    items = [box_sample()] * 2
    config = trainer(tmp_path / 'warm', items).config
    started = Trainer(model_config_from_dict(TINY), config, tmp_path / 'warm2',
                      MapData(items, config, 0, 1), [], scale, ['cuboids'],
                      progress=False, init_from=source)
    expected = load_checkpoint(source).model.state_dict()
    for name, value in started.model.state_dict().items():
        torch.testing.assert_close(value, expected[name], rtol=0, atol=0)
    assert started.init_from == {'path': str(source), 'samples_seen': 1234, 'step': 77}
    cold = trainer(tmp_path / 'cold', items)
    assert any(not torch.equal(value, expected[name])
               for name, value in cold.model.state_dict().items())
    # Another architecture or scale is refused, naming what differs.
    other = dict(TINY, width=16)
    with pytest.raises(ValueError, match='architecture differs .* width'):
        Trainer(model_config_from_dict(other), config, tmp_path / 'w3',
                MapData(items, config, 0, 1), [], scale, ['cuboids'], progress=False,
                init_from=source)
    with pytest.raises(ValueError, match='normalization_scale'):
        Trainer(model_config_from_dict(TINY), config, tmp_path / 'w4',
                MapData(items, config, 0, 1), [], 2.0 * scale, ['cuboids'], progress=False,
                init_from=source)
    # Through the CLI: a short warm run records where it started; --init with --resume and a
    # missing checkpoint give a clear error and exit status 1.
    preset = tmp_path / 'tiny.yaml'
    preset.write_text(yaml.safe_dump({'model': TINY, 'train': {
        'batch_size': 2, 'max_steps': 2, 'stream_epoch_size': 4, 'log_every': 1,
        'heldout_size': 1, 't_min': 8, 't_max': 16, 'workers': 0, 'lr': 1e-3}}))
    out = tmp_path / 'run'
    common = ['--categories', 'cuboids', '--no-progress', '--threads', '1',
              '--set', 'centre=surface']
    assert main(['train', '--config', str(preset), '--data', 'stream', '--out', str(out),
                 '--init', str(source)] + common) == 0
    assert load_checkpoint(out / 'last').metadata['init_from']['path'] == str(source)
    assert json.loads((out / 'run_config.json').read_text())['init_from']['step'] == 77
    assert main(['train', '--out', str(out), '--resume', '--init', str(source)]) == 1
    assert '--init starts a new run' in capsys.readouterr().err
    # A fine-tune on another category keeps the source's scale (the weights are tied to it),
    # and so does its resume.
    windows = tmp_path / 'windows'
    fine_tune = ['train', '--config', str(preset), '--data', 'stream', '--out', str(windows),
                 '--init', str(source), '--categories', 'windows', '--no-progress',
                 '--threads', '1', '--set', 'centre=surface']
    assert main(fine_tune + ['--stop-at-step', '1']) == 0
    assert load_checkpoint(windows / 'last').normalization_scale == pytest.approx(scale)
    assert main(['train', '--out', str(windows), '--resume', '--no-progress']) == 0
    assert load_checkpoint(windows / 'last').metadata['step'] == 2
    assert load_checkpoint(windows / 'last').normalization_scale == pytest.approx(scale)
    assert main(['train', '--config', str(preset), '--data', 'stream', '--out',
                 str(tmp_path / 'z'), '--init', str(tmp_path / 'missing.safetensors')]
                + common) == 1
    assert 'missing' in capsys.readouterr().err


def test_a_signal_to_the_whole_run_stops_it_cleanly_with_data_workers(tmp_path):
    """
    SIGTERM to the run's process group (systemctl stop, pkill -f; Ctrl-C sends SIGINT so).

    The data workers leave the signal to the trainer, which stops at the step's end, saves
    and exits 0; the run resumes from there. (Before, a worker died of it and the main
    process crashed with "DataLoader worker ... is killed by signal".)
    """
    import signal
    import subprocess
    import sys
    import time

    import yaml

    preset = tmp_path / 'tiny.yaml'
    preset.write_text(yaml.safe_dump({'model': TINY, 'train': {
        'batch_size': 2, 'max_steps': 100_000, 'stream_epoch_size': 64, 'log_every': 1,
        'heldout_size': 1, 't_min': 8, 't_max': 16, 'workers': 1, 'lr': 1e-3,
        'checkpoint_every': 100_000, 'checkpoint_minutes': 0.0}}))
    out = tmp_path / 'run'
    command = [sys.executable, '-m', 'foldpath_ros.cli', 'train', '--config', str(preset),
               '--data', 'stream', '--out', str(out), '--categories', 'cuboids',
               '--no-progress', '--threads', '1', '--set', 'centre=surface']
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 120.0
        metrics = out / 'metrics.jsonl'
        while time.monotonic() < deadline and process.poll() is None:
            if metrics.is_file() and sum(1 for record in read_metrics(metrics)
                                         if record['kind'] == 'train') >= 3:
                break
            time.sleep(0.2)
        assert process.poll() is None, process.communicate()[0]
        os.killpg(process.pid, signal.SIGTERM)
        output = process.communicate(timeout=60)[0]
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    assert process.returncode == 0, output
    assert '(signal)' in output and 'killed by signal' not in output, output
    step = torch.load(out / 'train_state.pt', weights_only=True)['step']
    assert step >= 3 and load_checkpoint(out / 'last').metadata['step'] == step
    resumed = subprocess.run([sys.executable, '-m', 'foldpath_ros.cli', 'train', '--out',
                              str(out), '--resume', '--no-progress', '--threads', '1',
                              '--stop-at-step', str(step + 1)],
                             capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert load_checkpoint(out / 'last').metadata['step'] == step + 1


def test_init_optimizer_carries_the_source_runs_adam_moments(tmp_path, capsys):
    """
    --init-optimizer: Adam starts from the source run's moments, with this run's own rate.

    Its first update is Adam's from those moments (checked against the formula), where a
    fresh Adam moves nearly every weight by the full learning rate; mismatches are refused.
    """
    items = procedural_items(4)
    source = tmp_path / 'source'
    trainer(source, items, epochs=2).run()  # 4 steps, then its state and last.* are there
    saved = torch.load(source / 'train_state.pt', weights_only=True)['optimizer']
    lr = 1e-4
    warm = trainer(tmp_path / 'warm', items, lr=lr, init_from=source / 'last.safetensors',
                   init_optimizer=source)
    fresh = trainer(tmp_path / 'fresh', items, lr=lr, init_from=source / 'last.safetensors')
    assert warm.init_from['optimizer_from'] == {'path': str(source), 'step': 4}
    assert warm.optimizer.param_groups[0]['lr'] == pytest.approx(lr)
    parameters = warm.optimizer.param_groups[0]['params']
    for index, parameter in zip(saved['param_groups'][0]['params'], parameters):
        carried = warm.optimizer.state[parameter]
        for key in ('exp_avg', 'exp_avg_sq', 'step'):
            torch.testing.assert_close(carried[key], saved['state'][index][key], rtol=0, atol=0)
    before = [p.detach().clone() for p in parameters]
    beta1, beta2 = warm.optimizer.param_groups[0]['betas']
    eps = warm.optimizer.param_groups[0]['eps']
    moments = [(saved['state'][i]['exp_avg'], saved['state'][i]['exp_avg_sq'])
               for i in saved['param_groups'][0]['params']]
    warm.train_step(items[:2])
    n = float(saved['state'][saved['param_groups'][0]['params'][0]]['step']) + 1.0
    ratios = []
    for parameter, old, (m, v) in zip(parameters, before, moments):
        if parameter.grad is None:
            continue
        g = parameter.grad
        m1, v1 = beta1 * m + (1 - beta1) * g, beta2 * v + (1 - beta2) * g * g
        expected = old - lr * (m1 / (1 - beta1 ** n)) / ((v1 / (1 - beta2 ** n)).sqrt() + eps)
        torch.testing.assert_close(parameter.detach(), expected, rtol=1e-5, atol=1e-9)
        ratios.append(((parameter.detach() - old).abs() / lr).flatten())
    fresh_before = [p.detach().clone() for p in fresh.optimizer.param_groups[0]['params']]
    fresh.train_step(items[:2])
    fresh_ratios = torch.cat([((p.detach() - old).abs() / lr).flatten() for p, old in zip(
        fresh.optimizer.param_groups[0]['params'], fresh_before) if p.grad is not None])
    warm_median, fresh_median = float(torch.cat(ratios).median()), float(fresh_ratios.median())
    assert fresh_median > 0.9 and warm_median < 0.8 * fresh_median, (warm_median, fresh_median)
    # Refusals: no --init; a run whose trainable parameters differ; not a run folder.
    with pytest.raises(ValueError, match='give init_from'):
        trainer(tmp_path / 'a', items, init_optimizer=source)
    with pytest.raises(ValueError, match='parameter tensors, this run trains'):
        trainer(tmp_path / 'b', items, init_from=source / 'last.safetensors',
                init_optimizer=source, trainable='confidence_head')
    from foldpath_ros.model.checkpoint import save_checkpoint
    from foldpath_ros.model.foldpath import build_model

    narrow = model_config_from_dict(dict(TINY, width=16))  # same tensors, other shapes
    other = save_checkpoint(tmp_path / 'narrow', build_model(narrow), normalization_scale=1.0,
                            categories=['cuboids'])
    with pytest.raises(ValueError, match=r'parameter \d+ has shape \[.*\] there'):
        Trainer(narrow, warm.config, tmp_path / 'n', MapData(items, warm.config, 0, 1), [], 1.0,
                ['cuboids'], progress=False, init_from=other, init_optimizer=source)
    with pytest.raises(FileNotFoundError, match='not a run folder'):
        trainer(tmp_path / 'c', items, init_from=source / 'last.safetensors',
                init_optimizer=tmp_path)
    (tmp_path / 'bad').mkdir()
    (tmp_path / 'bad' / 'train_state.pt').write_bytes(b'not a state')
    with pytest.raises(ValueError, match='not a readable training state'):
        trainer(tmp_path / 'd', items, init_from=source / 'last.safetensors',
                init_optimizer=tmp_path / 'bad')
    # The CLI refuses --init-optimizer without --init before it builds any data.
    from foldpath_ros.cli import main

    preset = Path(__file__).resolve().parents[1] / 'configs' / 'small.yaml'
    assert main(['train', '--config', str(preset), '--data', 'stream', '--out',
                 str(tmp_path / 'e'), '--init-optimizer', str(source)]) == 1
    assert 'give --init CHECKPOINT' in capsys.readouterr().err


def test_init_with_another_query_count_keeps_the_trained_queries(tmp_path):
    """--init into more queries: trained ones kept, added ones near copies, trains; not fewer."""
    from foldpath_ros.model.checkpoint import save_checkpoint
    from foldpath_ros.model.foldpath import build_model
    from foldpath_ros.train.trainer import QUERY_COPY_NOISE

    torch.manual_seed(7)
    source = save_checkpoint(tmp_path / 'source', build_model(model_config_from_dict(TINY)),
                             normalization_scale=1.0, categories=['cuboids'],
                             metadata={'step': 5, 'samples_seen': 10})
    trained = load_checkpoint(source).model.state_dict()
    items = [box_sample()] * 2
    config = trainer(tmp_path / 'cfg', items).config

    def started(out, **changes):
        return Trainer(model_config_from_dict(dict(TINY, **changes)), config, tmp_path / out,
                       MapData(items, config, 0, 1), [], 1.0, ['cuboids'], progress=False,
                       init_from=source)

    grown = started('grown', num_queries=7)
    queries = grown.model.state_dict()['decoder.queries']
    old = trained['decoder.queries']
    assert queries.shape == (7, old.shape[1])
    torch.testing.assert_close(queries[:4], old, rtol=0, atol=0)
    spread = QUERY_COPY_NOISE * float(old.std())
    for k in range(3):  # query 4 + k copies query k, off by noise of the stated size
        offset = (queries[4 + k] - old[k]).abs()
        assert 0 < float(offset.max()) < 6 * spread
    # Every other weight is the checkpoint's, unchanged.
    for name, value in grown.model.state_dict().items():
        if name != 'decoder.queries':
            torch.testing.assert_close(value, trained[name], rtol=0, atol=0)
    assert grown.init_from['num_queries'] == 4
    grown.run()
    assert load_checkpoint(tmp_path / 'grown' / 'last').config.num_queries == 7
    # Dropping trained queries is refused, naming both counts.
    with pytest.raises(ValueError, match='has 4 queries, this run 2'):
        started('shrunk', num_queries=2)
    # Only the query count may differ; a second difference is refused, naming both.
    with pytest.raises(ValueError, match='architecture differs .*num_queries, width'):
        started('both', num_queries=7, width=16)
    # The cloud's size may differ too (no weight depends on it): every weight is taken.
    denser = started('denser', num_points=2 * TINY['num_points'])
    for name, value in denser.model.state_dict().items():
        torch.testing.assert_close(value, trained[name], rtol=0, atol=0)
    assert denser.init_from['num_points'] == TINY['num_points']
    with pytest.raises(ValueError, match='architecture differs .*num_points, width'):
        started('denser_wider', num_points=2 * TINY['num_points'], width=16)


def test_canonical_pose_turns_training_and_heldout_items(tmp_path):
    """With train.canonical_pose every sample and held-out part is seen in the canonical yaw."""
    from foldpath_ros.data.canonical import canonical_yaw, rotate_poses, rotation_z

    item = make_item('shelves', 11, 512, 1.0, centre='surface')
    turned = dict(item, name='turned')
    turn = rotation_z(2.0)
    turned['points'] = rotate_poses(item['points'], turn)
    turned['paths'] = [rotate_poses(p, turn) for p in item['paths']]
    run = trainer(tmp_path / 'canon', [turned, turned], heldout=[turned], canonical_pose=True,
                  augment=NO_AUGMENT)
    for prepared in (run._prepare([turned], step=0, augment=True)[0], run.heldout_items[0]):
        assert abs(canonical_yaw(prepared['points'])) < 1e-6
        np.testing.assert_allclose(prepared['points'], item['points'], atol=1e-5)
        np.testing.assert_allclose(prepared['paths'][0], item['paths'][0], atol=1e-5)
    plain = trainer(tmp_path / 'plain', [turned, turned], heldout=[turned], augment=NO_AUGMENT)
    np.testing.assert_allclose(plain._prepare([turned], step=0, augment=True)[0]['points'],
                               turned['points'])
    with pytest.raises(ValueError, match='canonical_pose'):
        TrainConfig(canonical_pose='yes')


def test_shape_weight_adds_the_logged_shape_term(tmp_path):
    """``shape_weight`` > 0: the train records log the shape term and their loss includes it."""
    items = procedural_items(4)
    heldout = procedural_items(2, seed_start=9_000)
    torch.manual_seed(0)
    trainer(tmp_path / 'plain', items, heldout, eval_every=2, epochs=1).run()
    torch.manual_seed(0)
    trainer(tmp_path / 'shape', items, heldout, eval_every=2, epochs=1, shape_weight=3.0).run()
    plain = list(read_metrics(tmp_path / 'plain' / 'metrics.jsonl'))
    shaped = list(read_metrics(tmp_path / 'shape' / 'metrics.jsonl'))
    assert all('shape' not in r for r in plain)
    first = next(r for r in shaped if r['kind'] == 'train')
    same_first = next(r for r in plain if r['kind'] == 'train')
    # the first step's weights are the same: only the total differs, by 3 x the shape term
    assert first['position'] == pytest.approx(same_first['position'], rel=1e-6)
    assert 0.0 < first['shape'] <= first['position'] + 1e-6  # a curve is never farther
    assert first['loss'] == pytest.approx(same_first['loss'] + 3.0 * first['shape'], rel=1e-5)
    evals = [r for r in shaped if r['kind'] == 'eval']
    assert evals and all(0.0 <= r['fshape'] <= 1.0 and 'shape' in r for r in evals)
