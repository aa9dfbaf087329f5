<?xml version="1.0"?>
<!-- thex-sitl MAVLink 2 dialect: the wire contract between the hexarotor controller (companion
     computer or `thex-sitl controller`) and the autopilot / `thex-sitl plant`.
     Message ids are in 54000-60000 (unallocated, free for private use). MAVLink 2 only.
     Frames on the wire follow MAVLink: local NED, body FRD. See bridge/README.md. -->
<mavlink>
  <include>common.xml</include>
  <include>esc_status.xml</include>
  <version>3</version>
  <dialect>54</dialect>
  <enums>
    <enum name="THEX_CONTROL_LEVEL">
      <description>Which controller produced a setpoint.</description>
      <entry value="0" name="THEX_CONTROL_LEVEL_NONE"><description>Not a QP controller (hold / safe setpoint).</description></entry>
      <entry value="1" name="THEX_CONTROL_LEVEL_ACC"><description>Acceleration-level QP.</description></entry>
      <entry value="2" name="THEX_CONTROL_LEVEL_JERK"><description>Jerk-level QP.</description></entry>
    </enum>
    <enum name="THEX_FT_FRAME">
      <description>Frame of a force/torque sample.</description>
      <entry value="0" name="THEX_FT_FRAME_SENSOR"><description>Sensor frame S (FLU-like axes of the sensor, x along the stick), moments about the sensor origin.</description></entry>
    </enum>
    <enum name="THEX_FT_STATUS" bitmask="true">
      <description>Health of a force/torque sample.</description>
      <entry value="1" name="THEX_FT_STATUS_VALID"><description>Sample valid.</description></entry>
      <entry value="2" name="THEX_FT_STATUS_SATURATED"><description>A channel is at its range limit.</description></entry>
      <entry value="4" name="THEX_FT_STATUS_SIMULATED"><description>Produced by a simulator.</description></entry>
    </enum>
    <enum name="THEX_QP_STATUS">
      <description>Outcome of the controller's QP in one period.</description>
      <entry value="0" name="THEX_QP_SOLVED"><description>Solved.</description></entry>
      <entry value="1" name="THEX_QP_INFEASIBLE"><description>Infeasible.</description></entry>
      <entry value="2" name="THEX_QP_MAX_ITER"><description>Iteration limit.</description></entry>
      <entry value="3" name="THEX_QP_NUMERICAL"><description>Numerical error.</description></entry>
      <entry value="4" name="THEX_QP_FALLBACK"><description>Fallback command (hold previous / hover allocation).</description></entry>
      <entry value="5" name="THEX_QP_OTHER"><description>Other status.</description></entry>
    </enum>
    <enum name="THEX_FAULT" bitmask="true">
      <description>Active fault flags reported by the controller.</description>
      <entry value="1" name="THEX_FAULT_QP_FAILED"><description>QP not solved this period.</description></entry>
      <entry value="2" name="THEX_FAULT_SATURATED"><description>A propeller speed or rate bound was active.</description></entry>
      <entry value="4" name="THEX_FAULT_FT_STALE"><description>No fresh force/torque sample.</description></entry>
      <entry value="8" name="THEX_FAULT_TELEMETRY_STALE"><description>Telemetry older than two periods.</description></entry>
      <entry value="16" name="THEX_FAULT_SHADOW"><description>Shadow mode: commands computed, not sent.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="54000" name="PROPELLER_SPEED_SETPOINT">
      <description>Propeller-speed setpoint for the six rotors (controller to autopilot). Not a PX4 message: a PX4 build must be extended to consume it (see bridge/README.md).</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the measurement the setpoint was computed from (autopilot clock).</field>
      <field type="uint32_t" name="seq">Setpoint sequence number, +1 per new setpoint (a repeat with the same seq is a resend).</field>
      <field type="float[6]" name="omega" units="rad/s">Propeller speeds, rotor order of the vehicle file, positive.</field>
      <field type="uint8_t" name="target_system">System ID.</field>
      <field type="uint8_t" name="target_component">Component ID.</field>
      <field type="uint8_t" name="level" enum="THEX_CONTROL_LEVEL">Control level that produced it.</field>
      <field type="uint8_t" name="flags">bit0: controller in its contact (constrained) formulation; bit1: saturated.</field>
    </message>
    <message id="54001" name="FT_SAMPLE">
      <description>Force/torque sample of the end-effector sensor: the wrench the end-effector applies to the environment.</description>
      <field type="uint64_t" name="time_usec" units="us">Sample time (autopilot clock).</field>
      <field type="float[3]" name="force" units="N">Force, sensor frame.</field>
      <field type="float[3]" name="torque" units="N.m">Torque about the sensor origin, sensor frame.</field>
      <field type="uint8_t" name="frame" enum="THEX_FT_FRAME">Frame of the sample.</field>
      <field type="uint8_t" name="status" enum="THEX_FT_STATUS" display="bitmask">Sensor status.</field>
    </message>
    <message id="54002" name="CONTROLLER_STATUS">
      <description>Controller health, once per control period or at a lower rate (controller to autopilot / GCS).</description>
      <field type="uint64_t" name="time_usec" units="us">Time of the measurement used.</field>
      <field type="float" name="solve_time_us" units="us">QP build + solve time.</field>
      <field type="float" name="eq_residual">Equality residual of the QP (scaled units).</field>
      <field type="uint32_t" name="fault_flags" enum="THEX_FAULT" display="bitmask">Active faults.</field>
      <field type="uint16_t" name="iterations">Solver iterations.</field>
      <field type="uint8_t" name="qp_status" enum="THEX_QP_STATUS">QP outcome.</field>
      <field type="uint8_t" name="level" enum="THEX_CONTROL_LEVEL">Control level.</field>
    </message>
    <message id="54003" name="SIM_GROUND_TRUTH">
      <description>Simulator ground truth (only `thex-sitl plant` sends it; never used for control, only for logs and metrics).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time.</field>
      <field type="float[3]" name="position" units="m">CoM position, local NED.</field>
      <field type="float[3]" name="velocity" units="m/s">CoM velocity, local NED.</field>
      <field type="float[4]" name="q">Attitude quaternion (w, x, y, z), body FRD to local NED.</field>
      <field type="float[3]" name="angular_velocity" units="rad/s">Body rates, FRD.</field>
      <field type="float[6]" name="omega" units="rad/s">Actual propeller speeds.</field>
      <field type="float[6]" name="contact_wrench" units="N">True wrench applied to the wall, contact frame C [N; N.m] (C as in the task file).</field>
      <field type="uint8_t" name="in_contact">1 when the end-effector touches the wall.</field>
    </message>
  </messages>
</mavlink>
