"""
The planner node's ``/diagnostics`` status, keys in the order of ``msg_docs/planner_node.md``.

:data:`KEYS` is that order; ``rejected (<kind>)`` entries follow ``clouds rejected`` (one per
kind seen) and ``last <stage> ms`` entries follow ``last latency ms`` in :data:`STAGES` order,
once a plan exists. ``test/test_ros_node.py`` checks the document against a live node.
"""
import math

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

#: Stage timings of a plan, in pipeline order (``last <stage> ms``).
STAGES = ('decode', 'normalise', 'fps', 'network', 'smooth', 'retime', 'order', 'messages',
          'publish', 'total')

#: Keys in publication order; '<kind>' and '<stage>' stand for the per-kind/per-stage groups.
KEYS = (
    'clouds received', 'clouds dropped (newer arrived)', 'clouds lost in transport',
    'clouds rejected', 'rejected (<kind>)', 'last rejection', 'plans', 'plan failures',
    'last plan id', 'last plan paths', 'last plan dropped paths', 'last plan drop reasons',
    'last size warning', 'last model choice', 'last latency ms', 'last <stage> ms', 'model',
    'device')

# Longest text value (characters); DiagnosticStatus values are meant for a screen.
MAX_TEXT = 1000


def drop_summary(dropped):
    """Return ``query Q: reason; ...`` for a plan's ``dropped_paths`` entries ('' for none)."""
    return '; '.join(f"query {entry['query']}: {entry['reason']}" for entry in dropped)


def plan_summary(plan, latency_ms):
    """Return the one-line summary of a plan (log, diagnostics message, ``replan`` answer)."""
    message = (f'plan {plan.plan_id}: {plan.num_paths} paths in {latency_ms:.0f} ms (network '
               f'{plan.timings["network"]:.0f} ms, retime {plan.timings["retime"]:.0f} ms)')
    if plan.extras.get('category_probabilities') is not None:  # a model set's selector ran
        message += f"; model {plan.extras['model']} ({plan.extras['model_choice']})"
    split = plan.extras.get('split_paths', [])
    if split:
        message += '; split ' + ', '.join(
            f"query {entry['query']} into {entry['pieces']}" for entry in split)
    dropped = plan.extras.get('dropped_paths', [])
    if dropped:
        message += f'; dropped {len(dropped)}: {drop_summary(dropped)}'
    return message


def planner_status(name, level, message, hardware_id, stats, rejections, last_rejection,
                   plan, model, device):
    """Return the ``DiagnosticStatus`` of the node (see the module docstring for the keys)."""
    values = [
        ('clouds received', stats['received']),
        ('clouds dropped (newer arrived)', stats['dropped']),
        ('clouds lost in transport', stats['lost']),
        ('clouds rejected', stats['rejected']),
    ]
    values += [(f'rejected ({kind})', count) for kind, count in sorted(rejections.items())]
    values += [('last rejection', last_rejection), ('plans', stats['planned']),
               ('plan failures', stats['plan_failures'])]
    if plan is not None:
        dropped = plan.extras.get('dropped_paths', [])
        values += [
            ('last plan id', plan.plan_id),
            ('last plan paths', plan.num_paths),
            ('last plan dropped paths', len(dropped)),
            ('last plan drop reasons', drop_summary(dropped)[:MAX_TEXT]),
            ('last size warning', plan.extras.get('size_warning') or ''),
            ('last model choice', f"{plan.extras.get('model', '')}: "
                                  f"{plan.extras.get('model_choice', '')}"),
            ('last latency ms', f'{plan.extras.get("latency_ms", math.nan):.1f}'),
        ]
        values += [(f'last {stage} ms', f'{plan.timings[stage]:.1f}') for stage in STAGES
                   if stage in plan.timings]
    values += [('model', model), ('device', device)]
    return DiagnosticStatus(level=level, name=name, message=message[:500],
                            hardware_id=hardware_id,
                            values=[KeyValue(key=key, value=str(value)) for key, value in values])
