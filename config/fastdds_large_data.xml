<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile for point clouds between processes on one machine.

  Fast DDS's default shared-memory segment is 512 KB: a depth camera's 640 x 480 cloud (~5 MB)
  or a 128k-point LiDAR scan (~3 MB) does not fit and goes over UDP loopback in fragments, where
  best-effort readers lose most of them. Measured on the development machine, one 5 MB cloud at
  15 Hz from one process to another: 6 of 137 received with the default transports, 134 of 134
  with this profile (a 16 MB segment per participant, messages up to 8 MB; a 64 MB segment
  delivered as well and cost the node ~70 MB more resident memory).

  Use it for every process of the rig (the drivers publish into their own segment):
      export FASTRTPS_DEFAULT_PROFILES_FILE=$(ros2 pkg prefix vrhcf_ros)/share/vrhcf_ros/config/fastdds_large_data.xml
  (the repository copy is config/fastdds_large_data.xml). benchmarks/bench_node.py uses it by
  default (`--fastdds-profile ''` measures the default transports).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_large_data</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
      <maxMessageSize>8388608</maxMessageSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="vrhcf_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_large_data</transport_id>
      </userTransports>
      <useBuiltinTransports>true</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
