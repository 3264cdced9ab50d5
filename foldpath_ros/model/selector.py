"""
Which category a part is: a linear classifier on a FoldPath encoder's pooled features.

A model set (:mod:`.model_set`) holds one FoldPath per category, fine-tuned from a general
model, as the paper trains one model per category. The node is not told a part's category, so
the set chooses it: :func:`encoder_features` runs the general model's PointNet++ encoder on the
normalised cloud (the planner's input) and pools its visual tokens (mean and max over the Z
tokens, ``2C`` numbers); :class:`CategorySelector` standardises them and applies a multinomial
logistic regression, fitted by :func:`fit_selector` on labelled training parts. It is small
enough to live in the set's JSON as plain numbers; nothing is unpickled.
"""
import contextlib
import dataclasses
from dataclasses import dataclass
import math

import numpy as np

#: The feature the selector reads (recorded in the JSON, so another one is refused).
FEATURE = 'encoder_tokens_mean_max'


def encoder_features(model, points):
    """
    Return the pooled encoder features ``[B, 2C]`` of normalised ``points`` ``[B, P, 3]``.

    ``model`` is a FoldPath; its encoder's tokens ``[B, Z, C]`` are averaged and max-pooled
    over Z and concatenated (float32, on the points' device, no autograd).
    """
    import torch

    from .threads import torch_threads

    single = points.shape[0] == 1
    with torch.no_grad(), torch_threads(1) if single else contextlib.nullcontext():
        tokens, _ = model.encoder(points)  # (B, Z, C)
        return torch.cat([tokens.mean(dim=1), tokens.amax(dim=1)], dim=-1)  # (B, 2C)


@dataclass(frozen=True)
class CategorySelector:
    """A standardise-then-linear softmax classifier over :data:`FEATURE` features."""

    # The class names, in the order of ``weight``'s rows.
    categories: tuple
    # (F,) feature means and (F,) standard deviations (> 0) of the fitting set.
    mean: np.ndarray
    std: np.ndarray
    # (K, F) weights and (K,) biases on the standardised features.
    weight: np.ndarray
    bias: np.ndarray
    # How it was fitted (samples per category, accuracy on them, regularisation).
    fit: dict = None

    @property
    def num_features(self):
        """Return F, the feature length the selector reads."""
        return int(self.mean.shape[0])

    def probabilities(self, features):
        """Return the class probabilities ``(B, K)`` for ``features`` ``(B, F)``."""
        features = np.asarray(features, dtype=np.float64)
        if features.ndim != 2 or features.shape[1] != self.num_features:
            raise ValueError(f'selector features must have shape (B, {self.num_features}), '
                             f'got {features.shape}')
        logits = ((features - self.mean) / self.std) @ self.weight.T + self.bias  # (B, K)
        logits -= logits.max(axis=1, keepdims=True)
        exp = np.exp(logits)
        return exp / exp.sum(axis=1, keepdims=True)

    def to_dict(self):
        """Return the selector as JSON-ready plain values."""
        return {'feature': FEATURE, 'categories': list(self.categories),
                'mean': self.mean.tolist(), 'std': self.std.tolist(),
                'weight': self.weight.tolist(), 'bias': self.bias.tolist(),
                'fit': dict(self.fit or {})}

    @classmethod
    def from_dict(cls, document):
        """Rebuild a selector from :meth:`to_dict`'s output; ValueError saying what is wrong."""
        if not isinstance(document, dict):
            raise ValueError('selector must be a mapping')
        if document.get('feature') != FEATURE:
            raise ValueError(f'selector feature must be {FEATURE!r}, got '
                             f'{document.get("feature")!r}')
        categories = document.get('categories')
        if (not isinstance(categories, list) or len(categories) < 2
                or not all(isinstance(name, str) and name for name in categories)
                or len(set(categories)) != len(categories)):
            raise ValueError('selector categories must be two or more distinct names')
        arrays = {}
        for key in ('mean', 'std', 'weight', 'bias'):
            try:
                arrays[key] = np.asarray(document[key], dtype=np.float64)
            except KeyError:
                raise ValueError(f'selector is missing "{key}"') from None
            except (TypeError, ValueError):
                raise ValueError(f'selector "{key}" is not an array of numbers') from None
            if not np.isfinite(arrays[key]).all():
                raise ValueError(f'selector "{key}" holds non-finite values')
        size, count = arrays['mean'].shape, len(categories)
        if arrays['mean'].ndim != 1 or arrays['std'].shape != size:
            raise ValueError('selector mean and std must be vectors of one length')
        if not (arrays['std'] > 0).all():
            raise ValueError('selector std must be positive')
        if arrays['weight'].shape != (count, size[0]) or arrays['bias'].shape != (count,):
            raise ValueError(f'selector weight must be ({count}, {size[0]}) and bias '
                             f'({count},), got {arrays["weight"].shape} and '
                             f'{arrays["bias"].shape}')
        fit = document.get('fit', {})
        return cls(tuple(categories), fit=fit if isinstance(fit, dict) else {}, **arrays)


def fit_selector(features, labels, categories, l2=1e-2, max_iterations=200):
    """
    Fit a :class:`CategorySelector` to ``features`` ``(S, F)`` and ``labels`` ``(S,)``.

    ``labels`` are indices into ``categories``; every category needs a sample. Full-batch
    L-BFGS on the mean cross-entropy plus ``l2`` times the mean squared weight, on features
    standardised by the fitting set's mean and deviation (deterministic for given inputs).
    """
    import torch

    features = np.asarray(features, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    categories = tuple(categories)
    if features.ndim != 2 or len(features) != len(labels) or not len(features):
        raise ValueError(f'need (S, F) features and (S,) labels, got {features.shape} and '
                         f'{labels.shape}')
    if not np.isfinite(features).all():
        raise ValueError('selector features hold non-finite values')
    missing = [name for index, name in enumerate(categories) if not (labels == index).any()]
    if missing or labels.min() < 0 or labels.max() >= len(categories):
        raise ValueError(f'every category needs samples and labels must index categories; '
                         f'missing: {missing}')
    mean = features.mean(axis=0)
    std = np.maximum(features.std(axis=0), 1e-6)
    x = torch.from_numpy((features - mean) / std)  # (S, F)
    y = torch.from_numpy(labels)
    weight = torch.zeros(len(categories), x.shape[1], dtype=torch.float64, requires_grad=True)
    bias = torch.zeros(len(categories), dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.LBFGS([weight, bias], max_iter=max_iterations,
                                  line_search_fn='strong_wolfe')

    def closure():
        optimizer.zero_grad()
        loss = torch.nn.functional.cross_entropy(x @ weight.T + bias, y)
        loss = loss + l2 * weight.pow(2).mean()
        loss.backward()
        return loss

    optimizer.step(closure)
    with torch.no_grad():
        loss = float(torch.nn.functional.cross_entropy(x @ weight.T + bias, y))
    if not math.isfinite(loss):
        raise ValueError('selector fit diverged')
    selector = CategorySelector(categories, mean, std, weight.detach().numpy().copy(),
                                bias.detach().numpy().copy())
    accuracy = float((selector.probabilities(features).argmax(axis=1) == labels).mean())
    counts = {name: int((labels == index).sum()) for index, name in enumerate(categories)}
    return dataclasses.replace(selector, fit={'samples': counts, 'accuracy': accuracy,
                                              'loss': loss, 'l2': l2})
