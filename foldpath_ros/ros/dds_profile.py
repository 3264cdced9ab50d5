"""
A Fast DDS writer profile for the planner: 10 ms heartbeats instead of Fast DDS' 3 s.

The planner publishes large reliable messages (a path slot is tens to hundreds of KB). When
the middleware loses a fragment (a busy receiver's socket buffer), a reliable writer repairs
it only after its next heartbeat: with Fast DDS' default 3 s period, measured on this
machine, one plan in three reached a subscriber 2.5-3 s late. With a 50 ms period that tail
was gone, but the last output of a plan still arrived ~80 ms (median) after the first; at
10 ms that spread is ~30 ms and the end-to-end p50 of ``bench/bench_node.py`` fell from 279
to 194 ms (windows part, 15 paths). The node's CPU in the 10 s after a plan (its reader gone)
was 0.4 % of a core at 50 ms and 0.5 % at 10 ms.

:func:`install_writer_profile` must run before ``rclpy.init``. It does nothing when the user
configured Fast DDS (``FASTRTPS_DEFAULT_PROFILES_FILE`` / ``FASTDDS_DEFAULT_PROFILES_FILE``)
or chose another middleware; otherwise it writes the profile to a private temporary file
and points ``FASTRTPS_DEFAULT_PROFILES_FILE`` at it (environment of this process only).
"""
import os
import tempfile

HEARTBEAT_PERIOD_NS = 10_000_000

PROFILE = f"""<?xml version="1.0" encoding="UTF-8"?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <data_writer profile_name="foldpath_planner_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>{HEARTBEAT_PERIOD_NS}</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""

_PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def install_writer_profile(environ=os.environ):
    """Install the profile for Fast DDS unless configured otherwise; return its path or None."""
    middleware = environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp')
    configured = any(environ.get(name) for name in _PROFILE_VARIABLES)
    if not middleware.startswith('rmw_fastrtps') or configured:
        return None
    handle, path = tempfile.mkstemp(prefix='foldpath_planner_fastdds_', suffix='.xml')
    with os.fdopen(handle, 'w') as stream:
        stream.write(PROFILE)
    environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = path
    return path
