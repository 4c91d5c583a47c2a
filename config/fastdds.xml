<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile of every graph needle-steering starts (rosenv.py sets
  FASTRTPS_DEFAULT_PROFILES_FILE to this file unless the caller has a profile of their own).

  Discovery: a participant announces itself 5 times, 100 ms apart, then every 3 s. The nodes
  of a run start within about 1 s of each other, so a participant that came after another's
  first five announcements often learnt of it only 3 s later: 1.7 s of a 3.8 s start-up
  (BENCHMARKS.md, issue 11). 40 announcements, 100 ms apart, cover a whole start-up (and a
  restarted node's rejoining) for a few packets on loopback.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="needle_steering_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>40</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
