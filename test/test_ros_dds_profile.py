"""The planner's Fast DDS writer profile is installed only when nobody configured Fast DDS."""
import os
import xml.etree.ElementTree as ElementTree

from foldpath_ros.ros.dds_profile import HEARTBEAT_PERIOD_NS, install_writer_profile


def test_installs_a_valid_profile_when_unconfigured():
    """No profile variable and Fast DDS: a parseable XML with the 10 ms heartbeat."""
    environ = {'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    path = install_writer_profile(environ)
    try:
        assert environ['FASTRTPS_DEFAULT_PROFILES_FILE'] == path
        root = ElementTree.parse(path).getroot()
        namespace = '{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}'
        writer = root.find(f'{namespace}data_writer')
        assert writer.get('is_default_profile') == 'true'
        period = writer.find(f'{namespace}times/{namespace}heartbeatPeriod')
        assert int(period.find(f'{namespace}sec').text) == 0
        assert int(period.find(f'{namespace}nanosec').text) == HEARTBEAT_PERIOD_NS == 10_000_000
    finally:
        os.unlink(path)


def test_respects_user_configuration_and_other_middleware():
    """A user's profile file, or another RMW, leaves the environment untouched."""
    for environ in ({'FASTRTPS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'},
                    {'FASTDDS_DEFAULT_PROFILES_FILE': '/etc/mine.xml'},
                    {'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}):
        before = dict(environ)
        assert install_writer_profile(environ) is None
        assert environ == before
