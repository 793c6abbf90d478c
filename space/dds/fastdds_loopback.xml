<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of `space ros2` with [ros2] discovery = "loopback" (the default): every
     socket on 127.0.0.1, discovery by unicast to this host's participants (no multicast), so
     nothing leaves the machine. Set discovery = "network" (or FASTRTPS_DEFAULT_PROFILES_FILE
     to a profile of your own) for robots on other hosts. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>space_loopback_udp</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      <maxInitialPeersRange>64</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="space_loopback" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>space_loopback_udp</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
