<?xml version="1.0" encoding="UTF-8"?>
<!--
  The Fast DDS participant profile of a couch's drive (couch_plant, couch_ideal_plant,
  couch_bridge) when the room runs on two hosts (couch_interfaces.hosts): the drive's
  participant sends and listens on the loopback interface only, and on shared memory (which
  is this host's own), so nothing that arrives over the network reaches a drive. The
  controller, on the same host, is the couch host's one door to the network.

  Fast DDS's built-in transports (UDPv4 on every interface, and shared memory) are replaced
  by a UDPv4 transport whitelisted to 127.0.0.1 and a shared-memory transport. The
  announcement period is the suite's (0.5 s, as in fastdds_profile.xml).
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>couch_drive_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>couch_drive_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="couch_drive_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>couch_drive_loopback</transport_id>
          <transport_id>couch_drive_shm</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
        <builtin>
          <discovery_config>
            <leaseAnnouncement>
              <sec>0</sec>
              <nanosec>500000000</nanosec>
            </leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
