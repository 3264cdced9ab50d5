"""
FoldPath's implicit path head: a neural field x(s) conditioned on a path prototype P_j.

A scalar ``s`` in [-1, 1] (relative position along the path) passes through ``L`` blocks

    x^{l+1} = h^l * act(A^l x^l),   h^0 = ReLU(w^0 P_j),   h^{l+1} = ReLU(w^{l+1} [h^l; P_j])

(``modulation`` conditioning, Mehta et al. 2021), or, for the paper's ablation, FoldingNet-style
``concat`` conditioning ``x^{l+1} = act(A^l [x^l; c_j])`` with a reduced codeword
``c_j = W P_j``. A final linear layer maps ``x^L`` to a pose (x, y, z, dx, dy, dz) whose
orientation part is normalised to a unit vector (``F.normalize``).

Activations: ``relu`` (Linear, ReLU, LayerNorm as in FoldingNet's decoder blocks), ``siren``
(``sin(w0 z)``, Sitzmann et al. 2020 initialisation) and ``finer`` (``sin(w0 (|z| + 1) z)`` with
the scale ``|z| + 1`` detached from the graph, Liu et al. 2024; siren initialisation, optional
wide first-layer bias ``U(-k, k)``).

The first block's pre-activation ``A^0 s`` does not depend on the query, so it is computed once
per ``s`` (``[T, H]``) and broadcast; the codeword part of the concat layers is computed once per
query (``[B, N, H]``) and broadcast over ``T``.
"""
import math

import numpy as np
import torch
from torch import nn
import torch.nn.functional as F

from .threads import split_threads

# Floats per cache block of the inference path (1 MiB of float32 activations per buffer).
INFERENCE_BLOCK_FLOATS = 1 << 18


def _sine_init(linear, fan_in, omega0, is_first):
    """Siren initialisation: U(-1/fan_in, 1/fan_in) first, U(+-sqrt(6/fan_in)/w0) after."""
    bound = 1.0 / fan_in if is_first else math.sqrt(6.0 / fan_in) / omega0
    with torch.no_grad():
        linear.weight.uniform_(-bound, bound)


class PathActivation(nn.Module):
    """The head's activation ``act``: relu (with LayerNorm), siren or finer; shape-preserving."""

    def __init__(self, kind, width, omega0):
        """Build activation ``kind`` for features of ``width`` channels."""
        super().__init__()
        self.kind = kind
        self.omega0 = float(omega0)
        self.norm = nn.LayerNorm(width) if kind == 'relu' else None

    def forward(self, z):
        """Apply the activation to pre-activations ``z`` [..., H]."""
        if self.kind == 'relu':
            return self.norm(F.relu(z))
        if self.kind == 'siren':
            return torch.sin(self.omega0 * z)
        scale = z.detach().abs() + 1.0  # finer's variable period, no gradient through it
        return torch.sin(self.omega0 * scale * z)

    def forward_inplace_(self, z, scratch=None):
        """
        Apply the activation to ``z`` in place where possible and return the result.

        For inference only (autograd off): same values as :meth:`forward`, fewer temporaries.
        ``scratch`` (shaped like ``z``) is reused for finer's ``|z|`` when given.
        """
        if self.kind == 'relu':
            return self.norm(z.relu_())
        if self.kind == 'finer':
            magnitude = z.abs() if scratch is None else torch.abs(z, out=scratch)
            z.addcmul_(z, magnitude)  # (|z| + 1) z
        return sin_(z.mul_(self.omega0))


def sin_(z):
    """
    Apply ``sin`` to ``z`` in place and return it (autograd off).

    On the CPU numpy's vectorised float sine (AVX-512/AVX2, within 1-2 ulp of torch's) runs
    about 2.4x faster than ``torch.sin_`` on one thread and still beats it on two.
    """
    if z.device.type == 'cpu' and z.dtype in (torch.float32, torch.float64):
        array = z.numpy()
        np.sin(array, out=array)
        return z
    return z.sin_()


class _ModulatedSine(torch.autograd.Function):
    """
    ``h * sin(w0 g(z))`` with ``g(z) = z`` (siren) or ``(|z| + 1) z``, scale detached (finer).

    One autograd node instead of five or six, fewer full-size temporaries in forward and
    backward; ``z`` is [B, N, T, H], ``h`` broadcasts against it ([B, N, 1, H]).
    """

    @staticmethod
    def forward(ctx, z, h, omega0, finer):
        sine = z.abs().add_(1.0).mul_(z) if finer else z.clone()  # g(z), (B, N, T, H)
        sine.mul_(omega0).sin_()
        ctx.save_for_backward(z, h, sine)
        ctx.omega0, ctx.finer = omega0, finer
        return sine * h

    @staticmethod
    def backward(ctx, grad):
        z, h, sine = ctx.saved_tensors
        grad_h = None
        if ctx.needs_input_grad[1]:
            product = grad * sine  # (B, N, T, H)
            dims = [d for d in range(grad.dim()) if h.shape[d] == 1 and grad.shape[d] != 1]
            grad_h = product.sum(dim=dims, keepdim=True) if dims else product
        grad_z = None
        if ctx.needs_input_grad[0]:
            if ctx.finer:
                scale = z.abs().add_(1.0)  # (|z| + 1), treated as a constant
                grad_z = torch.mul(scale, z).mul_(ctx.omega0).cos_().mul_(scale)
            else:
                grad_z = torch.mul(z, ctx.omega0).cos_()
            grad_z.mul_(grad).mul_(h * ctx.omega0)
        return grad_z, grad_h, None, None


def modulated_activation(act, z, hidden):
    """Return ``hidden * act(z)`` for z [B, N, T, H], hidden [B, N, 1, H], any grad mode."""
    if not torch.is_grad_enabled():
        return act.forward_inplace_(z).mul_(hidden)
    if act.kind == 'relu':
        return act(z) * hidden
    return _ModulatedSine.apply(z, hidden, act.omega0, act.kind == 'finer')


def split_pose(raw):
    """Return poses [..., 6] from raw outputs [..., 6]: positions as is, unit orientations."""
    return torch.cat([raw[..., :3], F.normalize(raw[..., 3:], dim=-1, eps=1e-8)], dim=-1)


class ImplicitPathHead(nn.Module):
    """Conditioned neural field mapping (prototype P_j [C], s) to a 6-D pose, for all j and s."""

    def __init__(self, width, hidden_dim=512, num_layers=4, activation='finer',
                 conditioning='modulation', omega0=30.0, first_bias_scale=None,
                 concat_code_dim=32):
        """Build a head for prototypes of ``width`` C with ``num_layers`` blocks of H units."""
        super().__init__()
        self.conditioning = conditioning
        self.activation_kind = activation
        sine = activation in ('siren', 'finer')
        if conditioning == 'modulation':
            # w^0: C -> H, w^{l>0}: (H + C) -> H
            self.modulations = nn.ModuleList(
                [nn.Linear(width, hidden_dim)]
                + [nn.Linear(hidden_dim + width, hidden_dim) for _ in range(num_layers - 1)])
            code_dim = 0
        else:
            self.code_proj = nn.Linear(width, concat_code_dim)  # FoldingNet-style reduction
            self.code_layers = nn.ModuleList(
                [nn.Linear(concat_code_dim, hidden_dim, bias=False) for _ in range(num_layers)])
            code_dim = concat_code_dim
        # A^0: 1 -> H, A^{l>0}: H -> H, then A^{L+1}: H -> 6
        self.layers = nn.ModuleList(
            [nn.Linear(1, hidden_dim)]
            + [nn.Linear(hidden_dim, hidden_dim) for _ in range(num_layers - 1)])
        self.activations = nn.ModuleList(
            [PathActivation(activation, hidden_dim, omega0) for _ in range(num_layers)])
        self.output = nn.Linear(hidden_dim, 6)
        if sine:
            for index, layer in enumerate(self.layers):
                fan_in = layer.in_features + code_dim
                _sine_init(layer, fan_in, omega0, is_first=index == 0)
                if code_dim:
                    _sine_init(self.code_layers[index], fan_in, omega0, is_first=index == 0)
            _sine_init(self.output, hidden_dim, omega0, is_first=False)
            if activation == 'finer' and first_bias_scale is not None:
                with torch.no_grad():
                    self.layers[0].bias.uniform_(-first_bias_scale, first_bias_scale)

    def forward(self, prototypes, s):
        """
        Return poses [B, N, T, 6] (unit orientations) for ``prototypes`` [B, N, C].

        ``s`` is [T] (shared by the batch) or [B, T], relative positions in [-1, 1].
        """
        s = s.to(prototypes.dtype).unsqueeze(-1)  # (T, 1) or (B, T, 1)
        if s.dim() == 2:
            s = s.unsqueeze(0)  # (1, T, 1)
        s = s.unsqueeze(1)  # (B or 1, 1, T, 1)
        if self.conditioning == 'modulation':
            return self._forward_modulated(prototypes, s)
        return self._forward_concat(prototypes, s)

    def _forward_modulated(self, prototypes, s):
        if not torch.is_grad_enabled():
            return self._forward_modulated_inference(prototypes, s)
        hidden = F.relu(self.modulations[0](prototypes))  # (B, N, H)
        x = self.activations[0](self.layers[0](s)) * hidden.unsqueeze(2)  # (B, N, T, H)
        for modulation, layer, act in zip(self.modulations[1:], self.layers[1:],
                                          self.activations[1:]):
            hidden = F.relu(modulation(torch.cat([hidden, prototypes], dim=-1)))  # (B, N, H)
            x = modulated_activation(act, layer(x), hidden.unsqueeze(2))  # (B, N, T, H)
        return split_pose(self.output(x))  # (B, N, T, 6)

    def _forward_modulated_inference(self, prototypes, s):
        """
        Compute the same values as the autograd path, cache-blocked over the queries.

        Queries are processed a few at a time so that each block's [B, n, T, H] activations
        (about ``INFERENCE_BLOCK_FLOATS`` floats) stay in cache through the matmul and the
        in-place activation passes; three block buffers are reused throughout. For the sine
        activations ``w0`` is folded into the weights (``w0 z`` comes out of the matmul), so
        finer's argument ``w0 (|z| + 1) z = w0 z + (w0 z) |w0 z| / w0`` takes two passes, and
        the sine is numpy's vectorised one (:func:`sin_`). The output layer runs as
        ``W x^T`` (a 6-row result), which the matmul library does faster than ``x W^T``.

        On the CPU with ``torch.get_num_threads() > 1`` and enough work, the queries are split
        into one contiguous range per thread and each range runs single-threaded on its own
        Python thread (:func:`split_threads`): the blocks' matmuls and passes are too small to
        amortise an OpenMP fork/join each (measured: 2 threads were no faster than 1).
        """
        hiddens = [F.relu(self.modulations[0](prototypes))]  # (B, N, H) per block
        for modulation in self.modulations[1:]:
            hiddens.append(F.relu(modulation(torch.cat([hiddens[-1], prototypes], dim=-1))))
        first = self.activations[0](self.layers[0](s))  # (B or 1, 1, T, H)
        sine = self.activation_kind in ('siren', 'finer')
        omega0 = self.activations[0].omega0 if sine else 1.0
        weights = [(layer.weight * omega0 if sine else layer.weight).t()
                   for layer in self.layers[1:]]  # (H, H) each, w0 folded in for sines
        biases = [layer.bias * omega0 if sine else layer.bias for layer in self.layers[1:]]
        batch, queries, _ = hiddens[0].shape
        raw = prototypes.new_empty(batch, queries, first.shape[2], 6)

        def run(start, stop):
            self._modulated_range(first, hiddens, weights, biases, omega0, raw, start, stop)

        split_threads(run, queries, prototypes.device, raw.numel() // 6 * hiddens[0].shape[-1])
        return split_pose(raw.add_(self.output.bias))  # (B, N, T, 6)

    def _modulated_range(self, first, hiddens, weights, biases, omega0, raw, start, stop):
        """Write raw outputs (no bias) of queries ``start:stop`` into ``raw``, block by block."""
        kind = self.activation_kind
        batch, _, width = hiddens[0].shape
        steps = first.shape[2]
        block = max(1, min(stop - start, INFERENCE_BLOCK_FLOATS // (batch * steps * width)))
        buffers = [first.new_empty(batch * block * steps * width) for _ in range(3)]
        for low in range(start, stop, block):
            high = min(stop, low + block)
            shape = (batch, high - low, steps, width)
            size = batch * (high - low) * steps * width
            x, spare, scratch = (buffer[:size].view(shape) for buffer in buffers)
            torch.mul(first, hiddens[0][:, low:high].unsqueeze(2), out=x)  # (B, n, T, H)
            for weight, bias, act, hidden in zip(weights, biases, self.activations[1:],
                                                 hiddens[1:]):
                z = torch.addmm(bias, x.view(-1, width), weight,
                                out=spare.view(-1, width)).view(shape)  # (B, n, T, H)
                if kind == 'finer':
                    z.addcmul_(z, torch.abs(z, out=scratch), value=1.0 / omega0)
                z = sin_(z) if kind in ('siren', 'finer') else act.forward_inplace_(z, scratch)
                z.mul_(hidden[:, low:high].unsqueeze(2))
                x, spare = z, x
            out = torch.mm(self.output.weight, x.view(-1, width).t())  # (6, B n T)
            raw[:, low:high] = out.t().view(batch, high - low, steps, 6)

    def _forward_concat(self, prototypes, s):
        inplace = not torch.is_grad_enabled()
        code = self.code_proj(prototypes)  # (B, N, D)
        x = s
        for code_layer, layer, act in zip(self.code_layers, self.layers, self.activations):
            z = layer(x) + code_layer(code).unsqueeze(2)  # (B, N, T, H)
            x = act.forward_inplace_(z) if inplace else act(z)
        return split_pose(self.output(x))  # (B, N, T, 6)
