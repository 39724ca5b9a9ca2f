<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS 2.14 participant profile for ros.network.discovery_range LOCALHOST with
  ros.network.shared_memory false (avo_core/network.py). rmw_fastrtps's own LOCALHOST mode always
  adds the shared-memory transport, so avo processes run with ROS_AUTOMATIC_DISCOVERY_RANGE
  SYSTEM_DEFAULT and this profile, which does what that mode does without shared memory:
  - the UDPv4 transport only, trying 32 participant ports per peer (rmw's maxInitialPeersRange);
  - no multicast discovery: one unicast metatraffic locator, Fast DDS picking its port;
  - 127.0.0.1 as the one initial peer, so discovery reaches the processes of this machine only.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>avo_udpv4</transport_id>
      <type>UDPv4</type>
      <maxInitialPeersRange>32</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="avo_localhost_udp" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>avo_udpv4</transport_id>
      </userTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator/>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator>
            <udpv4>
              <address>127.0.0.1</address>
            </udpv4>
          </locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
