<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS 2.x profile: a 64 MB shared-memory segment so that 1920x1080 frames (multi-MB samples)
     pass between local processes without fragmentation loss (docs/architecture.md#large-messages-and-shared-memory), plus UDPv4
     for other hosts. Only the publisher's setting matters, but every process of the project loads it. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_big</transport_id>
      <type>SHM</type>
      <segment_size>67108864</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp_local</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="big_shm_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_big</transport_id>
        <transport_id>udp_local</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
