"""
Widen a trained FoldPath into a wider architecture that computes the same function.

Issue 12's category models stopped improving at the ``small`` width (C = 128, decoder FFN
256, head H = 256) while their training loss still equalled the held-out one: capacity, not
data, is the suspect. Training ``medium`` (C = 256, FFN 512, H = 512) from scratch on two CPU
cores would take several sessions just to return to where ``small`` stands. This module starts
it there instead, Net2WiderNet style (Chen, Goodfellow, Shlens 2016): every channel of a
doubled space is copied twice (new channel ``j`` is old channel ``j // 2``, so a layer of the
wider model sees each old value twice), and a Linear layer's weight from a copied input is split
between the two copies, ``alpha w`` and ``(1 - alpha) w`` with a random ``alpha`` per weight,
so the next layer's sums are unchanged while the copies receive different gradients from the
first step on (equal halves would keep them identical under any optimiser).

Why the rule holds through every layer of FoldPath:

* a LayerNorm over a vector whose entries all appear twice sees the same mean and variance,
  so its (copied) outputs are the old ones, copied;
* elementwise activations (ReLU, finer's sine) and the path head's modulation products keep
  copies equal;
* concatenations of doubled spaces (the head's ``[h; P]``, attention's packed ``[q; k; v]``)
  map ``j -> j // 2`` as a whole, because every part doubles;
* attention keeps its head count, so each head's dimension doubles and ``q . k`` over the
  copied dimensions is twice the old one; the query projection is scaled by
  ``sqrt(old_head_dim / new_head_dim)`` to cancel that against torch's ``1 / sqrt(head_dim)``.

The learned queries are values in the residual space, copied without a split. The two
architectures must agree in everything but their widths, and every width must stay or double.
"""
import math

import torch
from torch import nn


class WidenError(ValueError):
    """The target architecture is not a widening of the source by factors of 1 or 2."""


# Largest change of a pose or confidence `foldpath widen` accepts (float32 rounding is ~1e-6).
WIDEN_TOLERANCE = 1e-4

# Range of the random share of a split weight kept by the first copy (the second gets the rest).
SPLIT_RANGE = (0.25, 0.75)


def _index(old, new, name, dim):
    if new == old:
        return None
    if new != 2 * old:
        raise WidenError(f'{name}: dimension {dim} goes from {old} to {new}; only widths that '
                         f'stay or double can be widened')
    return torch.arange(new) // 2  # new channel j copies old channel j // 2


def _block_index(blocks, name, dim):
    """Return the copy map of a concatenation of spaces ``[(old, new), ...]`` (or None)."""
    if all(old == new for old, new in blocks):
        return None
    parts, offset = [], 0
    for old, new in blocks:
        index = _index(old, new, name, dim)
        parts.append(offset + (torch.arange(old) if index is None else index))
        offset += old
    return torch.cat(parts)


def _copy_maps(name, old_shape, new_shape, input_blocks=None):
    """
    Return each dimension's copy map of tensor ``name`` (None where the size stays).

    ``input_blocks`` ``[(old, new), ...]`` names the spaces concatenated along dimension 1
    when they do not all double (the path head's ``[h; P]``).
    """
    if len(old_shape) != len(new_shape):
        raise WidenError(f'{name}: rank {len(old_shape)} in the source, {len(new_shape)} in the '
                         'target')
    maps = []
    for dim, (old, new) in enumerate(zip(old_shape, new_shape)):
        if dim == 1 and input_blocks is not None:
            if sum(block[0] for block in input_blocks) != old or sum(
                    block[1] for block in input_blocks) != new:
                raise WidenError(f'{name}: its input blocks {input_blocks} do not add up to '
                                 f'{old} -> {new}')
            maps.append(_block_index(input_blocks, name, dim))
        else:
            maps.append(_index(old, new, name, dim))
    return maps


def _copied(tensor, maps):
    """Return ``tensor`` with every dimension's channels copied by its map (j -> j // 2)."""
    for dim, index in enumerate(maps):
        if index is not None:
            tensor = tensor.index_select(dim, index)
    return tensor


def _split_inputs(weight, index, generator):
    """
    Scale a copied weight [out, in'] so each old input's two copies share it at random.

    ``index`` [in'] is the copy map of its inputs (None: nothing was copied); an input with one
    copy keeps its weight, one with two gives ``alpha w`` to the first, ``(1 - alpha) w`` to the
    second.
    """
    if index is None:
        return weight
    low, high = SPLIT_RANGE
    rows = weight.shape[0]
    share = torch.empty(rows, int(index.max()) + 1, dtype=weight.dtype).uniform_(
        low, high, generator=generator)[:, index]  # (out, in')
    first = torch.ones_like(index, dtype=torch.bool)
    first[1:] = index[1:] != index[:-1]  # the first copy of each old input
    copies = torch.bincount(index)[index]  # (in',) 1 or 2
    ratios = torch.where(first, share, 1.0 - share)
    ratios = torch.where(copies == 2, ratios, torch.ones_like(ratios))
    return weight * ratios.to(weight.device)


def _input_blocks(name, source, target):
    """Return the concatenated input spaces of weight ``name`` when they differ in growth."""
    head = target.config.head
    if (name.startswith('head.modulations.') and name.endswith('.weight')
            and head.conditioning == 'modulation' and name != 'head.modulations.0.weight'):
        return [(source.config.head.hidden_dim, head.hidden_dim),
                (source.config.width, target.config.width)]  # [h^l; P_j]
    return None


def widen_state(source, target, seed=0):
    """
    Return a state dict for ``target`` (a wider FoldPath) computing what ``source`` computes.

    ``source`` and ``target`` are FoldPath modules; ``target``'s weights are not read, only its
    shapes. Raises :class:`WidenError` when a tensor's dimension neither stays nor doubles or
    the two hold different tensors (:func:`check_widening` compares the rest of the
    architectures).
    """
    old_state = source.state_dict()
    new_shapes = {name: tensor.shape for name, tensor in target.state_dict().items()}
    if set(old_state) != set(new_shapes):
        missing = sorted(set(new_shapes) - set(old_state))
        extra = sorted(set(old_state) - set(new_shapes))
        raise WidenError(f'the architectures differ in more than width: target-only tensors '
                         f'{missing[:4]}, source-only {extra[:4]}')
    generator = torch.Generator().manual_seed(int(seed))
    widened, input_index = {}, {}
    with torch.no_grad():
        for name in sorted(old_state):
            maps = _copy_maps(name, old_state[name].shape, new_shapes[name],
                              _input_blocks(name, source, target))
            widened[name] = _copied(old_state[name], maps)
            if len(maps) == 2:
                input_index[name] = maps[1]  # the copy map of a weight's inputs
        for module_name, module in target.named_modules():
            prefix = f'{module_name}.' if module_name else ''
            if isinstance(module, nn.Linear):
                name = prefix + 'weight'
                widened[name] = _split_inputs(widened[name], input_index[name], generator)
            elif isinstance(module, nn.MultiheadAttention):
                _widen_attention(module, prefix, old_state, widened, input_index, generator)
    return widened


def _widen_attention(module, prefix, old_state, widened, input_index, generator):
    """Split the packed in-projection's inputs and rescale its query rows (head dim grew)."""
    if not module._qkv_same_embed_dim:
        raise WidenError(f'{prefix}: attention with separate key/value widths is not supported')
    name = prefix + 'in_proj_weight'
    old_width = old_state[name].shape[1]
    widened[name] = _split_inputs(widened[name], input_index[name], generator)
    width = module.embed_dim
    factor = math.sqrt(old_width / width)  # sqrt(old head dim / new head dim)
    widened[name][:width] *= factor
    bias = prefix + 'in_proj_bias'
    if bias in widened:
        widened[bias][:width] *= factor


# Architecture fields that are widths (a widening may double them); everything else must match.
WIDTH_FIELDS = {('width',), ('decoder', 'ffn_dim'), ('head', 'hidden_dim'),
                ('head', 'concat_code_dim'), ('encoder', 'propagation'),
                ('encoder', 'set_abstraction', 'channels')}


def _fixed_fields(document, path=()):
    """Return ``{field path: value}`` of a config dict's fields that are not widths."""
    if isinstance(document, dict):
        items = document.items()
    elif isinstance(document, list) and document and isinstance(document[0], dict):
        items = ((str(index), value) for index, value in enumerate(document))
    else:
        return {path: document}
    fields = {}
    for key, value in items:
        key_path = path + (key,)
        if tuple(part for part in key_path if not part.isdigit()) not in WIDTH_FIELDS:
            fields.update(_fixed_fields(value, key_path))
    return fields


def check_widening(source_config, target_config):
    """Raise :class:`WidenError` unless the two configs differ in widths only."""
    from .config import model_config_to_dict

    source = _fixed_fields(model_config_to_dict(source_config))
    target = _fixed_fields(model_config_to_dict(target_config))
    differing = sorted('.'.join(key) for key in set(source) | set(target)
                       if source.get(key) != target.get(key))
    if differing:
        raise WidenError('the target architecture differs in more than its widths: '
                         + ', '.join(f'{key} ({_show(source, key)} -> {_show(target, key)})'
                                     for key in differing[:4]))


def _show(fields, dotted):
    return fields.get(tuple(dotted.split('.')), 'absent')


def widen_model(source, config, seed=0):
    """Return a new FoldPath built from ``config`` that computes what ``source`` computes."""
    from .foldpath import build_model

    check_widening(source.config, config)
    dtype = next(source.parameters()).dtype
    target = build_model(config).to(dtype)
    target.load_state_dict(widen_state(source, target, seed=seed), strict=True)
    return target.eval()
