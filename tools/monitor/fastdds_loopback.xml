<?xml version="1.0" encoding="UTF-8" ?>
<!-- coophaul's ROS 2 (Fast DDS) participants on this host only: every socket bound to 127.0.0.1, no multicast.
     Discovery by unicast to 127.0.0.1 (the initial peer), which nodes started with
     ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST also use, so RViz or Foxglove started that way find them.
     Used with ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT: rmw_fastrtps's own LOCALHOST mode opens two more
     sockets, on 0.0.0.0 and on the host's own address (tools/monitor/ros_env.py). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="coophaul_loopback" is_default_profile="true">
    <rtps>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
      </builtin>
      <defaultUnicastLocatorList>
        <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
      </defaultUnicastLocatorList>
      <userTransports>
        <transport_id>loopback_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
