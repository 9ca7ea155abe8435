<?xml version="1.0"?>
<!-- gse payload dialect: MAVLink 2 messages of the tetrahedral MEMS-gyro payload.
     Single source of truth for the MAVLink layouts; decoders/mavlink_dialect.py is generated from it
     (python -m decoders.generate) and docs/protocol.md likewise (python -m decoders.protocol_doc).
     Conventions: SI units, payload time in integer microseconds, quaternions scalar-last (q1, q2, q3, q4 = scalar),
     covariances as upper triangles row-major. Message ids 81000-81009 lie above every public dialect. -->
<mavlink>
  <include>minimal.xml</include>
  <version>1</version>
  <dialect>81</dialect>
  <enums>
    <enum name="GSE_GYRO_STATUS" bitmask="true">
      <description>Per-gyro status bits of GSE_GYRO_RAW.status (gyro i = 0..3).</description>
      <entry value="1" name="GSE_GYRO_STATUS_SATURATED_0"><description>Gyro 0 saturated.</description></entry>
      <entry value="2" name="GSE_GYRO_STATUS_SATURATED_1"><description>Gyro 1 saturated.</description></entry>
      <entry value="4" name="GSE_GYRO_STATUS_SATURATED_2"><description>Gyro 2 saturated.</description></entry>
      <entry value="8" name="GSE_GYRO_STATUS_SATURATED_3"><description>Gyro 3 saturated.</description></entry>
      <entry value="16" name="GSE_GYRO_STATUS_FAULT_0"><description>Gyro 0 self-test fault.</description></entry>
      <entry value="32" name="GSE_GYRO_STATUS_FAULT_1"><description>Gyro 1 self-test fault.</description></entry>
      <entry value="64" name="GSE_GYRO_STATUS_FAULT_2"><description>Gyro 2 self-test fault.</description></entry>
      <entry value="128" name="GSE_GYRO_STATUS_FAULT_3"><description>Gyro 3 self-test fault.</description></entry>
    </enum>
    <enum name="GSE_ESTIMATE_STATUS" bitmask="true">
      <description>Status bits of GSE_ONBOARD_ESTIMATE.status.</description>
      <entry value="1" name="GSE_ESTIMATE_STATUS_INITIALISED"><description>The filter is initialised.</description></entry>
      <entry value="2" name="GSE_ESTIMATE_STATUS_ACS_REJECTED"><description>The last ACS update was rejected by the onboard gate.</description></entry>
      <entry value="4" name="GSE_ESTIMATE_STATUS_GYRO_EXCLUDED"><description>The filter runs on a 3-gyro subset.</description></entry>
      <entry value="8" name="GSE_ESTIMATE_STATUS_DIVERGED"><description>The payload's own health check tripped.</description></entry>
    </enum>
    <enum name="GSE_PAYLOAD_MODE">
      <description>Payload mode of GSE_PAYLOAD_STATUS.mode.</description>
      <entry value="0" name="GSE_PAYLOAD_MODE_BOOT"><description>Booting.</description></entry>
      <entry value="1" name="GSE_PAYLOAD_MODE_IDLE"><description>Idle, filter not running.</description></entry>
      <entry value="2" name="GSE_PAYLOAD_MODE_RUNNING"><description>Filter running.</description></entry>
      <entry value="3" name="GSE_PAYLOAD_MODE_FAULT"><description>Payload fault.</description></entry>
    </enum>
    <enum name="GSE_RESET_FLAGS" bitmask="true">
      <description>What GSE_FILTER_RESET resets.</description>
      <entry value="1" name="GSE_RESET_ATTITUDE"><description>Reset the attitude state and its covariance.</description></entry>
      <entry value="2" name="GSE_RESET_BIAS"><description>Reset the gyro bias state and its covariance.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="81000" name="GSE_GYRO_RAW">
      <description>Payload to ground, 10 Hz: one raw sample of the four tetrahedral gyros along their sense axes (not body rates). The sample holds for [time_usec, time_usec + dt).</description>
      <field type="uint64_t" name="time_usec" units="us">Payload time of the sample (payload clock).</field>
      <field type="uint32_t" name="counter">Gyro sample counter, wraps at 2^32.</field>
      <field type="float[4]" name="rates" units="rad/s">Angular rate of gyros 0..3 along their sense axes.</field>
      <field type="uint8_t" name="status" enum="GSE_GYRO_STATUS" display="bitmask">Per-gyro status: bit i saturated, bit 4+i self-test fault (gyro i = 0..3).</field>
      <field type="float" name="temperature" units="degC">Gyro block temperature.</field>
    </message>
    <message id="81001" name="GSE_ACS_ATTITUDE">
      <description>Payload to ground, 1 Hz or less: the ACS attitude the payload received and used in its filter update.</description>
      <field type="uint64_t" name="time_usec" units="us">Payload time at which the update was applied (payload receive time).</field>
      <field type="uint64_t" name="acs_time_usec" units="us">The ACS's own time stamp of the measurement.</field>
      <field type="float[4]" name="q">Attitude quaternion, scalar-last (q1, q2, q3, q4 = scalar), A(q) maps reference vectors into the body frame.</field>
      <field type="float[6]" name="cov" units="rad^2">3x3 attitude-error covariance (full angle, body frame), upper triangle row-major: xx, xy, xz, yy, yz, zz.</field>
      <field type="uint16_t" name="counter">ACS attitude sequence number as received.</field>
    </message>
    <message id="81002" name="GSE_ONBOARD_ESTIMATE">
      <description>Payload to ground, 10 Hz: the payload's own MEKF estimate after processing its inputs up to time_usec.</description>
      <field type="uint64_t" name="time_usec" units="us">Payload time of the estimate.</field>
      <field type="float[4]" name="q">Estimated attitude quaternion, scalar-last (q1, q2, q3, q4 = scalar).</field>
      <field type="float[3]" name="bias" units="rad/s">Estimated body-frame gyro bias.</field>
      <field type="float[21]" name="cov">6x6 covariance of the error state [dtheta (rad, full angle, body); dbias (rad/s)], upper triangle row-major (21 numbers; units rad^2, rad^2/s, rad^2/s^2 by block).</field>
      <field type="uint8_t" name="gyros_in_use" display="bitmask">Gyros used by the filter: bit i = gyro i (0..3).</field>
      <field type="uint8_t" name="status" enum="GSE_ESTIMATE_STATUS" display="bitmask">Filter status bits.</field>
    </message>
    <message id="81003" name="GSE_PAYLOAD_STATUS">
      <description>Payload to ground, 1 Hz: payload heartbeat and health counters.</description>
      <field type="uint64_t" name="time_usec" units="us">Payload time.</field>
      <field type="uint8_t" name="mode" enum="GSE_PAYLOAD_MODE">Payload mode.</field>
      <field type="uint32_t" name="gyro_count">Gyro samples taken since boot.</field>
      <field type="uint32_t" name="acs_accepted">ACS updates applied since boot.</field>
      <field type="uint32_t" name="acs_rejected">ACS updates rejected by the onboard gate since boot.</field>
      <field type="uint32_t" name="resets">Filter resets since boot.</field>
      <field type="float" name="cpu_load">CPU load as a fraction, 0..1.</field>
    </message>
    <message id="81004" name="GSE_ACS_STIMULUS">
      <description>Ground to payload (hardware in the loop): an ACS attitude for the payload's filter update; the station plays the ACS.</description>
      <field type="uint8_t" name="target_system">System id of the target payload.</field>
      <field type="uint64_t" name="acs_time_usec" units="us">The ACS's (here the station's) time stamp of the measurement.</field>
      <field type="float[4]" name="q">Attitude quaternion, scalar-last (q1, q2, q3, q4 = scalar).</field>
      <field type="float[6]" name="cov" units="rad^2">3x3 attitude-error covariance (full angle, body frame), upper triangle row-major: xx, xy, xz, yy, yz, zz.</field>
      <field type="uint16_t" name="counter">Stimulus sequence number, wraps at 2^16.</field>
    </message>
    <message id="81005" name="GSE_FILTER_RESET">
      <description>Ground to payload: reset the onboard filter's attitude and/or bias state and covariance.</description>
      <field type="uint8_t" name="target_system">System id of the target payload.</field>
      <field type="uint8_t" name="what" enum="GSE_RESET_FLAGS" display="bitmask">What to reset.</field>
    </message>
  </messages>
</mavlink>
