<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS profile of the mof sim stack: every DDS socket stays on the loopback interface.

  - UDPv4 only on 127.0.0.1 (interfaceWhiteList): no socket on another interface, so no other
    machine can reach a node, whatever ROS_DOMAIN_ID it uses.
  - No multicast: the one metatraffic locator is unicast (its port is the domain's, filled in by
    Fast DDS); participants find each other through the unicast initial peers on 127.0.0.1
    (participant ids 0..31 of the domain are probed).
  - Shared memory stays on for large local messages (it never leaves the machine).

  With ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (what scripts/env.sh exports) rmw_fastrtps adds a
  UDP transport of its own on top of this profile: every listening socket is still on 127.0.0.1,
  but that transport opens send-only sockets on the other interfaces. With
  ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT the rmw leaves the profile alone and no socket of
  the process is off loopback (tests/ros/test_dds_profile.py checks both).

  Used by `mof sim` and scripts/env.sh through FASTRTPS_DEFAULT_PROFILES_FILE (Fast DDS 2.x, ROS 2
  Jazzy) and FASTDDS_DEFAULT_PROFILES_FILE (Fast DDS 3.x). See docs/loop.md, "Network and security".
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>mof_loopback_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <!-- initial peers are probed on participant ids 0..31 (Fast DDS's default is 4: a sixth
             process on the domain would not be found) -->
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>mof_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="mof_loopback" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>mof_loopback_udp</transport_id>
          <transport_id>mof_shm</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <!-- a unicast metatraffic locator (port and address filled in by Fast DDS: the domain's
               port on the whitelisted 127.0.0.1) replaces the default multicast one -->
          <metatrafficUnicastLocatorList>
            <locator>
              <udpv4/>
            </locator>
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
</dds>
