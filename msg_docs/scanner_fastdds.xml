<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for a scanner (or any publisher) that sends large best-effort PointCloud2
  messages to the foldpath_ros planner on the same host. Use it in the PUBLISHER's process:

    export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/scanner_fastdds.xml   # before it starts

  Why: on one host Fast DDS hands a sample over in the publisher's shared-memory segment,
  512 KB by default; a best-effort sample that does not fit is lost (measured: 0 of 3 clouds
  of 1, 5 or 20 MB arrived; with this profile 3 of 3, the arrival phase of bench/bench_node.py).
  The segment must hold the samples in flight: 64 MB carries clouds up to ~20 MB; raise it
  for bigger ones. UDP stays enabled for other hosts, with 4 MB socket buffers
  (capped by net.core.rmem_max / wmem_max).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>scanner_shm</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>scanner_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="scanner_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>scanner_shm</transport_id>
        <transport_id>scanner_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
