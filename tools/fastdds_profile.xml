<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS 2.14 participant profile for tests and the benchmark: more and faster
  initial announcements so a node started in another process is discovered in
  about 1 s instead of about 4 s. Select it with
  FASTRTPS_DEFAULT_PROFILES_FILE=tools/fastdds_profile.xml (the FASTDDS_ name is
  not read by this version).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="posegraph_fast_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period>
              <sec>0</sec>
              <nanosec>100000000</nanosec>
            </period>
          </initialAnnouncements>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
