<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS 2.14 participant profile for ros.network.discovery_range LOCALHOST with
  ros.network.shared_memory false (avo_core/network.py). rmw_fastrtps's own LOCALHOST mode always
  adds the shared-memory transport, so avo processes run with ROS_AUTOMATIC_DISCOVERY_RANGE
  SYSTEM_DEFAULT and this profile, which does what that mode does without shared memory:
  - the UDPv4 transport only, trying 32 participant ports per peer (rmw's maxInitialPeersRange);
  - no multicast discovery: one unicast metatraffic locator, Fast DDS picking its port;
  - 127.0.0.1 as the one initial peer, so discovery reaches the processes of this machine only;
  - one participant announcement every 0.5 s instead of Fast DDS's 3 s (leaseAnnouncement).
    The first message of a node the launcher restarts after a SIGKILL reached a long-lived
    subscriber up to one announcement period after the node was ready: bench/dds_restart.py
    (bench/dds_restart_2cores.json, 40 restarts each) measured a median of 1.19 s and at most
    2.74 s with the 3 s period, a median of 0.008 s and at most 0.48 s with 0.5 s. That delay
    decided whether a restarted state estimator beat the sequencer's invalid_grace_s (ros.yaml). Cost: the idle value server, whose CPU is almost all
    discovery, went from 0.001 to 0.002 cores; the whole idle graph's 0.82-1.15 cores varied more
    between runs of one setting than between the settings (bench/graph_cpu.py run as for
    ros.network.shared_memory in ros.yaml, two runs of each in alternating order, the 3 s runs
    with FASTRTPS_DEFAULT_PROFILES_FILE set to this profile without its discovery_config:
    bench/graph_cpu_idle_announce_*.json). No double hyphen in this comment: XML forbids it.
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
        <discovery_config>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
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
