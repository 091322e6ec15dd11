<?xml version="1.0" encoding="UTF-8"?>
<!-- Fast DDS defaults for every KALM process (scripts/env.sh sets FASTRTPS_DEFAULT_PROFILES_FILE to this file).
     A participant that stops announcing itself (its process was killed or crashed) is dropped from the graph after
     leaseDuration: 5 s instead of Fast DDS's 20 s, so `kalm run` and the executive name a dead node within 10 s
     (kalm_cell/graph_watch.py). Announcements go out every second from Fast DDS's own thread. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="kalm_participant" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>1</sec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
