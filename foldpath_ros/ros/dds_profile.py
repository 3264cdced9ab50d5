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

Large clouds (``msg_docs/planner_node.md``, "Large clouds"): a best-effort sample that does not
fit the *publisher's* Fast DDS shared-memory segment (512 KB by default) is lost on the same
host, and the subscriber cannot change that (measured with ``bench/bench_node.py --arrival``:
0 of 3 clouds of 1, 5 or 20 MB from a default-configured publisher arrived, whatever the
subscriber's transports). The node's own segment only bounds what *it* publishes, so the
profile gives it :data:`SHM_SEGMENT_BYTES` (its path slots then reach best-effort subscribers
too) and asks for :data:`UDP_BUFFER_BYTES` UDP socket buffers (capped by the kernel's
``net.core.rmem_max``/``wmem_max``) for fragmented samples arriving from other hosts. The
publisher-side recipe is :data:`SCANNER_RECIPE` (``msg_docs/scanner_fastdds.xml``).

:func:`install_writer_profile` must run before ``rclpy.init``. It does nothing when the user
configured Fast DDS (``FASTRTPS_DEFAULT_PROFILES_FILE`` / ``FASTDDS_DEFAULT_PROFILES_FILE``)
or chose another middleware; otherwise it writes the profile to a private temporary file
and points ``FASTRTPS_DEFAULT_PROFILES_FILE`` at it (environment of this process only).
"""
import os
import tempfile

HEARTBEAT_PERIOD_NS = 10_000_000
# The node's shared-memory segment (bytes): the largest samples it can publish on this host.
SHM_SEGMENT_BYTES = 64 * 2 ** 20
# Requested UDP send/receive socket buffers (bytes; the kernel caps them at rmem/wmem_max).
UDP_BUFFER_BYTES = 4 * 2 ** 20
#: The tested publisher-side profile for scanners sending large best-effort clouds.
SCANNER_RECIPE = 'msg_docs/scanner_fastdds.xml'

PROFILE = f"""<?xml version="1.0" encoding="UTF-8"?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>foldpath_shm</transport_id>
      <type>SHM</type>
      <segment_size>{SHM_SEGMENT_BYTES}</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>foldpath_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>{UDP_BUFFER_BYTES}</sendBufferSize>
      <receiveBufferSize>{UDP_BUFFER_BYTES}</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="foldpath_planner_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>foldpath_shm</transport_id>
        <transport_id>foldpath_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
  <data_writer profile_name="foldpath_planner_writer" is_default_profile="true">
    <times>
      <heartbeatPeriod><sec>0</sec><nanosec>{HEARTBEAT_PERIOD_NS}</nanosec></heartbeatPeriod>
    </times>
  </data_writer>
</profiles>
"""

_PROFILE_VARIABLES = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def lost_clouds_hint(count):
    """Return the node's warning for ``count`` clouds DDS reported lost on the way."""
    return (f'{count} cloud(s) lost in transport so far (DDS message_lost; best effort drops '
            "a sample it cannot deliver whole). A cloud larger than the publisher's Fast DDS "
            f'shared-memory segment (512 KB by default) never arrives: give the scanner the '
            f'profile {SCANNER_RECIPE}, or publish reliable with cloud_reliability:=reliable '
            '(msg_docs/planner_node.md, "Large clouds")')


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
