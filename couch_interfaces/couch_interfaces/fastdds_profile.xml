<?xml version="1.0" encoding="UTF-8"?>
<!--
  The couch suite's default Fast DDS participant profile (couch_interfaces.environment points
  FASTRTPS_DEFAULT_PROFILES_FILE and FASTDDS_DEFAULT_PROFILES_FILE here unless you set one).

  One change from Fast DDS's defaults: each participant announces itself every 0.5 s instead
  of every 3 s. A participant that joins a running system (a client beside a running room, a
  node started after the others) waited for a running participant's next periodic
  announcement before they matched, up to 3 s (bench/bench_discovery.py measures it). The
  lease (how long a silent participant is kept) stays at Fast DDS's 20 s.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <participant profile_name="couch_default_participant" is_default_profile="true">
      <rtps>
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
