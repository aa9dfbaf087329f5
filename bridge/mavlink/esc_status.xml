<?xml version="1.0"?>
<!-- MAVLink common ESC_STATUS (291), verbatim field layout (CRC extra 10). pymavlink releases
     whose common.xml lacks it get it from here; bridge/mavlink/dialect.py replaces this include by an
     empty one when common.xml already defines it. -->
<mavlink>
  <messages>
    <message id="291" name="ESC_STATUS">
      <description>ESC information for higher rate streaming. Recommended streaming rate is ~10 Hz.</description>
      <field type="uint8_t" name="index">Index of the first ESC in this message. minValue = 0, maxValue = 60, increment = 4.</field>
      <field type="uint64_t" name="time_usec" units="us">Timestamp (UNIX Epoch time or time since system boot).</field>
      <field type="int32_t[4]" name="rpm" units="rpm">Reported motor RPM from each ESC (negative for reverse rotation).</field>
      <field type="float[4]" name="voltage" units="V">Voltage measured from each ESC.</field>
      <field type="float[4]" name="current" units="A">Current measured from each ESC.</field>
    </message>
  </messages>
</mavlink>
