<?xml version="1.0"?>
<mavlink>
  <!-- cotrack: communication-aware cooperative multi-target tracking with
       fixed-wing UAVs and gimbaled cameras (J. Oh, master's thesis, 2021).
       Only what no common.xml message covers lives here; vehicle state,
       attitude, gimbal and command traffic use the standard messages.

       Message id range: 58000 - 58099. (52000 - 52099, the range suggested
       first, belongs to csAirLink.xml; 52100 is the next range upstream
       allocates, so we stay well above it and below storm32's 60000.)
       tests/test_mavlink.py checks that no id or name clashes with
       pymavlink's all.xml.

       Conventions: every time_usec is *simulated* time in microseconds
       since the start of the mission (the simulator's clock, not the wall
       clock). Positions are local NED metres about the scenario origin,
       angles are radians, elevation is positive below the horizon
       (cotrack/geometry.py). Batched arrays are valid up to `count`;
       entries past it are zero on the wire (MAVLink 2 truncates trailing
       zeros, so short batches cost short packets). -->
  <include>common.xml</include>
  <dialect>58</dialect>
  <enums>
    <enum name="COTRACK_ESTIMATE_FLAGS" bitmask="true">
      <description>State of a fused target estimate in COTRACK_TARGET_ESTIMATE.</description>
      <entry value="1" name="COTRACK_ESTIMATE_FLAGS_INITIALISED">
        <description>The track has been initialised; state and covariance are meaningful.</description>
      </entry>
      <entry value="2" name="COTRACK_ESTIMATE_FLAGS_UPDATED">
        <description>At least one bearing was fused since the previous estimate of this target (otherwise the estimate is a pure prediction).</description>
      </entry>
      <entry value="4" name="COTRACK_ESTIMATE_FLAGS_FUSED">
        <description>The estimate fuses bearings from more than one UAV.</description>
      </entry>
      <entry value="8" name="COTRACK_ESTIMATE_FLAGS_GROUND_STATION">
        <description>The estimate was produced by the ground station (otherwise by a UAV's onboard agent).</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="58000" name="COTRACK_TARGET_DETECTION">
      <description>The detections of one camera frame, with the vehicle and gimbal state at exposure (like ArduPilot's CAMERA_FEEDBACK). A frame with more targets than fit is split into `parts` messages, each carrying the full state so that every part is usable on its own when another is lost. A frame with no detection is still sent (count 0).</description>
      <field type="uint64_t" name="time_usec" units="us">Exposure time (simulated time since mission start).</field>
      <field type="uint8_t" name="camera_id">Camera index on the vehicle (0 for the single gimbaled camera).</field>
      <field type="uint32_t" name="frame_seq">Frame sequence number of this camera, incremented per frame.</field>
      <field type="uint8_t" name="part">Index of this message within the frame, 0 .. parts-1.</field>
      <field type="uint8_t" name="parts">Number of messages this frame is split into (at least 1).</field>
      <field type="float" name="north" units="m">Vehicle position north at exposure (local NED).</field>
      <field type="float" name="east" units="m">Vehicle position east at exposure (local NED).</field>
      <field type="float" name="down" units="m">Vehicle position down at exposure (local NED, -altitude).</field>
      <field type="float" name="roll" units="rad">Vehicle roll at exposure.</field>
      <field type="float" name="pitch" units="rad">Vehicle pitch at exposure.</field>
      <field type="float" name="yaw" units="rad">Vehicle yaw at exposure (0 north, positive east).</field>
      <field type="float" name="gimbal_az" units="rad">Gimbal azimuth relative to the body at exposure.</field>
      <field type="float" name="gimbal_el" units="rad">Gimbal elevation relative to the body at exposure, positive toward the body's down axis.</field>
      <field type="uint8_t" name="count">Number of valid detections in this message (at most 20).</field>
      <field type="uint16_t[20]" name="target_id">Identifier of each detected target (data association is given by the simulator).</field>
      <field type="float[20]" name="px">Horizontal pixel coordinate of each detection, principal point at 0.</field>
      <field type="float[20]" name="py">Vertical pixel coordinate of each detection, principal point at 0.</field>
    </message>
    <message id="58001" name="COTRACK_BEARING">
      <description>Target bearings (azimuth and elevation of the line of sight from the UAV to the target) from one camera frame, shared between nodes and relayed to the ground station. Each entry is self-contained: a frame with more targets than fit is simply sent as several messages.</description>
      <field type="uint64_t" name="time_usec" units="us">Time of the frame the bearings were measured in (simulated time since mission start).</field>
      <field type="uint8_t" name="source_sysid">System id of the vehicle whose camera measured the bearings (1..N).</field>
      <field type="float" name="p_north" units="m">Sensor position north at the measurement (local NED).</field>
      <field type="float" name="p_east" units="m">Sensor position east at the measurement (local NED).</field>
      <field type="float" name="p_down" units="m">Sensor position down at the measurement (local NED).</field>
      <field type="float" name="sigma" units="rad">Standard deviation of the bearing noise.</field>
      <field type="uint8_t" name="count">Number of valid bearings in this message (at most 22).</field>
      <field type="uint16_t[22]" name="target_id">Identifier of the target of each bearing.</field>
      <field type="float[22]" name="az" units="rad">Azimuth of the line of sight, atan2(east, north), in (-pi, pi].</field>
      <field type="float[22]" name="el" units="rad">Elevation of the line of sight, positive below the horizon.</field>
    </message>
    <message id="58002" name="COTRACK_PLAN">
      <description>A UAV's planned inputs over the receding horizon, broadcast so that the other UAVs can predict its motion and sensing.</description>
      <field type="uint64_t" name="time_usec" units="us">Start time of the plan (simulated time since mission start).</field>
      <field type="uint8_t" name="uav_sysid">System id of the vehicle the plan is for (1..N).</field>
      <field type="float" name="period_s" units="s">Duration of each plan step.</field>
      <field type="uint8_t" name="horizon">Number of valid plan steps (at most 8).</field>
      <field type="float" name="north" units="m">UAV position north at plan start (local NED).</field>
      <field type="float" name="east" units="m">UAV position east at plan start (local NED).</field>
      <field type="float" name="course" units="rad">UAV course at plan start (0 north, positive east).</field>
      <field type="float" name="roll" units="rad">UAV roll at plan start.</field>
      <field type="float" name="altitude" units="m">UAV altitude at plan start (-down).</field>
      <field type="float[8]" name="roll_cmd" units="rad">Roll command of each plan step.</field>
      <field type="int16_t[8]" name="gimbal_target">Target id the gimbal points at in each plan step, -1 for none.</field>
      <field type="int16_t" name="cluster_id">Target cluster assigned to this UAV, -1 for none, -2 when the UAV flies as a relay.</field>
      <field type="float" name="w2">Weight w2 of the approach term J2 in the plan's objective (eq 53 corrected).</field>
    </message>
    <message id="58003" name="COTRACK_TARGET_ESTIMATE">
      <description>A fused estimate of one target's planar state [north, v_north, east, v_east] with its covariance.</description>
      <field type="uint64_t" name="time_usec" units="us">Time the estimate is valid at (simulated time since mission start).</field>
      <field type="uint8_t" name="source_sysid">System id of the node that produced the estimate (an agent 100+n or the ground station).</field>
      <field type="uint16_t" name="target_id">Identifier of the target.</field>
      <field type="float" name="north" units="m">Estimated target position north (local NED).</field>
      <field type="float" name="v_north" units="m/s">Estimated target velocity north.</field>
      <field type="float" name="east" units="m">Estimated target position east (local NED).</field>
      <field type="float" name="v_east" units="m/s">Estimated target velocity east.</field>
      <field type="float[10]" name="covariance">Upper triangle of the 4x4 state covariance in row-major order, state order [north, v_north, east, v_east]: P00 P01 P02 P03 P11 P12 P13 P22 P23 P33 (SI units: m^2, m^2/s, m^2/s^2).</field>
      <field type="uint8_t" name="flags" enum="COTRACK_ESTIMATE_FLAGS" display="bitmask">Estimate state flags.</field>
    </message>
    <message id="58004" name="COTRACK_TARGET_TRUTH">
      <description>Simulator ground truth of the targets, for mission metrics and displays only (never fed to an estimator). A batch with more targets than fit is sent as several messages.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulated time of the truth sample (since mission start).</field>
      <field type="uint8_t" name="count">Number of valid targets in this message (at most 13).</field>
      <field type="uint16_t[13]" name="target_id">Identifier of each target.</field>
      <field type="float[13]" name="north" units="m">True target position north (local NED).</field>
      <field type="float[13]" name="east" units="m">True target position east (local NED).</field>
      <field type="float[13]" name="v_north" units="m/s">True target velocity north.</field>
      <field type="float[13]" name="v_east" units="m/s">True target velocity east.</field>
    </message>
    <message id="58005" name="COTRACK_LINK_STATUS">
      <description>Per-UAV link state reported by the (simulated) radio: the modelled probability of reaching the ground station over the best relay path and the measured delivery counters.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulated time of the report (since mission start).</field>
      <field type="uint8_t" name="uav_sysid">System id of the vehicle the report is for (1..N).</field>
      <field type="float" name="link_probability">Modelled probability of delivering a packet to the ground station over the best path (product of the per-hop probabilities), 0..1.</field>
      <field type="float" name="delivery_ratio">Measured fraction of this UAV's packets delivered to the ground station, 0..1.</field>
      <field type="uint8_t" name="hops">Number of hops of the best path to the ground station (valid entries in path).</field>
      <field type="uint8_t[8]" name="path">System ids of the nodes after this UAV along the best path, ending with the ground station's.</field>
      <field type="uint32_t" name="sent">Packets this UAV sent toward the ground station.</field>
      <field type="uint32_t" name="delivered">Packets of this UAV delivered to the ground station.</field>
      <field type="uint32_t" name="dropped">Packets of this UAV dropped on the way.</field>
    </message>
  </messages>
</mavlink>
