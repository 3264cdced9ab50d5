"""
Settings that describe themselves: one :class:`Rule` per dataclass field, one check.

A settings dataclass (``PlannerSettings``, ``RetimeLimits``, the node's own options) declares
each field with :func:`setting`: its default, a one-line description with the unit, and what
it accepts (a range, a choice, None for "the model's value"). That field is the single
source of the setting: ``__post_init__`` validates every field with :func:`validate`, and the
ROS node declares its parameters (description, range, default) from :func:`rules` of the same
classes, so the node and the core can no longer disagree on a bound.
"""
from dataclasses import dataclass, field, fields
import math
import numbers

KINDS = ('double', 'int', 'bool', 'string')


@dataclass(frozen=True)
class Rule:
    """What one setting accepts, and the text that describes it (help, parameter docs)."""

    # One line: what the setting does, with its unit.
    text: str
    # 'double', 'int', 'bool' or 'string'.
    kind: str
    # Inclusive bounds (None: unbounded on that side).
    low: float = None
    high: float = None
    # Strictly above ``low`` (or above 0 when ``low`` is None).
    positive: bool = False
    # None is accepted (it stands for a value resolved later, e.g. from the model).
    optional: bool = False
    # The accepted values of a 'string' setting (None: any string).
    choices: tuple = None

    def describe(self):
        """Return what the rule accepts, as words (used in error messages)."""
        if self.kind == 'bool':
            return 'a bool'
        if self.kind == 'string':
            return f'one of {self.choices}' if self.choices else 'a string'
        noun = 'an integer' if self.kind == 'int' else 'a finite number'
        low = self.low
        if self.kind == 'double' and (self.positive or (low is not None and low > 0)):
            noun = 'a positive finite number'
            low = low if low is not None and low > 0 else None
        if low is not None and self.high is not None:
            return f'{noun} in [{low:g}, {self.high:g}]'
        if low is not None:
            return f'{noun} >= {low:g}'
        if self.high is not None:
            return f'{noun} <= {self.high:g}'
        return noun


def setting(default, text, low=None, high=None, *, kind=None, positive=False, choices=None):
    """
    Return a dataclass field with ``default`` and the :class:`Rule` that validates it.

    ``kind`` is taken from the default's type unless given (it must be for a None default,
    which makes the setting optional).
    """
    if kind is None:
        kind = {bool: 'bool', int: 'int', float: 'double', str: 'string'}[type(default)]
    if kind not in KINDS:
        raise ValueError(f'unknown setting kind {kind!r}')
    rule = Rule(text, kind, low, high, positive, default is None, choices)
    return field(default=default, metadata={'rule': rule})


def check(name, value, rule):
    """
    Return ``value`` checked against ``rule`` (doubles as float, integers as int).

    Raises ValueError naming the setting and what it accepts. A bool is never a number, a
    float never an integer; numpy scalars are accepted.
    """
    if value is None and rule.optional:
        return None
    if rule.kind == 'bool':
        if isinstance(value, bool):
            return value
    elif rule.kind == 'string':
        if isinstance(value, str) and (not rule.choices or value in rule.choices):
            return value
    elif not isinstance(value, bool):
        if rule.kind == 'int' and isinstance(value, numbers.Integral):
            number = int(value)
        elif rule.kind == 'double' and isinstance(value, numbers.Real):
            number = float(value)
        else:
            number = None
        if number is not None and math.isfinite(number) and _within(number, rule):
            return number
    raise ValueError(f'{name} must be {rule.describe()}, got {value!r}')


def _within(number, rule):
    low = rule.low if rule.low is not None else (0.0 if rule.positive else -math.inf)
    high = rule.high if rule.high is not None else math.inf
    if rule.positive and number <= low:
        return False
    return low <= number <= high


def validate(settings, prefix=''):
    """Check every :func:`setting` field of the frozen dataclass ``settings`` in place."""
    for item in fields(settings):
        rule = item.metadata.get('rule')
        if rule is not None:
            value = check(prefix + item.name, getattr(settings, item.name), rule)
            object.__setattr__(settings, item.name, value)


def rules(cls):
    """Return ``{name: (default, Rule)}`` of the :func:`setting` fields of ``cls``, in order."""
    return {item.name: (item.default, item.metadata['rule']) for item in fields(cls)
            if 'rule' in item.metadata}
