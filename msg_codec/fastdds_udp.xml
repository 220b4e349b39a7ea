<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS 2.x profile for two hosts joined by a real network link (`emiff link`, docs/link.md):
     UDPv4 only, no shared-memory transport, so nothing can bypass the link between the hosts.
     Discovery is the default: SPDP multicast (239.255.0.1) on the link, then unicast.
     maxMessageSize 1400 keeps every UDP datagram inside one 1500-byte IP packet: a sample larger than
     that goes out as RTPS fragments (DATA_FRAG) of at most 1400 B, so a packet the link drops costs one
     fragment that the reader NACKs and the writer resends, not a 64 KB IP-fragmented datagram. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>udp_link</transport_id>
      <type>UDPv4</type>
      <maxMessageSize>1400</maxMessageSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="udp_link_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>udp_link</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
