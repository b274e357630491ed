<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profile for large messages (point clouds of several MB) between processes of one host.

  The default shared-memory segment of Fast DDS is 512 kB; a 2 MB PointCloud2 then travels as
  fragments and, with a best-effort reader, is lost as soon as one fragment is. A 16 MB segment
  carries a whole cloud in shared memory. The participant profile is the default one, so every
  participant of a process that loads this file uses it: the SHM transport with the large segment,
  plus UDPv4 so that other hosts are still reached. useBuiltinTransports=false replaces the
  built-in transports (default 512 kB SHM + UDPv4) by these two.

  dbenet_register loads it for its own process when neither FASTRTPS_DEFAULT_PROFILES_FILE nor
  FASTDDS_DEFAULT_PROFILES_FILE is set. Export one of them with this path to use it system-wide
  (the publisher's process is the one that matters, see docs/ROS.md).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>dbenet_shm_16mb</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>dbenet_udpv4</transport_id>
        <type>UDPv4</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="dbenet_large_data" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>dbenet_shm_16mb</transport_id>
          <transport_id>dbenet_udpv4</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
