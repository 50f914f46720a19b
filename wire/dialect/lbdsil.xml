<?xml version="1.0"?>
<!-- lbdsil MAVLink dialect: common.xml plus what it lacks for laser-charged IoT data collection.
     Message ids 53100-53109 are reserved for this dialect (no collision with pymavlink's dialects;
     tests/sil/test_dialect.py checks). Generated with pymavlink's mavgen: `python -m sil.dialect.generate`. -->
<mavlink>
  <include>common.xml</include>
  <version>1</version>
  <dialect>0</dialect>
  <enums>
    <enum name="LBDSIL_SENSOR_STATUS">
      <description>Whether an IoT sensor can send status updates.</description>
      <entry value="0" name="LBDSIL_SENSOR_STATUS_OK"><description>Operational.</description></entry>
      <entry value="1" name="LBDSIL_SENSOR_STATUS_FAULTY"><description>Marked faulty: sends nothing.</description></entry>
      <entry value="2" name="LBDSIL_SENSOR_STATUS_DEPLETED"><description>Energy at the reserve E_theta: sends nothing.</description></entry>
    </enum>
    <enum name="LBDSIL_BEACON_SOURCE">
      <description>How the sender knows the sensor's age.</description>
      <entry value="0" name="LBDSIL_BEACON_SOURCE_RADIO"><description>Heard directly: the sensor is in radio range of this vehicle.</description></entry>
      <entry value="1" name="LBDSIL_BEACON_SOURCE_FLEET"><description>From the fleet's shared age table (collections by any fleet member).</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="53100" name="LBDSIL_SENSOR_BEACON">
      <description>Status of one IoT sensor as seen by a vehicle: position, age of its freshest update, status.</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="uint16_t" name="sensor_id">Sensor index (0-based).</field>
      <field type="float" name="x" units="m">Sensor position north of the local origin (NED).</field>
      <field type="float" name="y" units="m">Sensor position east of the local origin (NED).</field>
      <field type="float" name="age" units="s">Age of information of the sensor's freshest update.</field>
      <field type="uint8_t" name="status" enum="LBDSIL_SENSOR_STATUS">Sensor status.</field>
      <field type="uint8_t" name="source" enum="LBDSIL_BEACON_SOURCE">How the age is known.</field>
    </message>
    <message id="53101" name="LBDSIL_CHARGING_STATUS">
      <description>Laser charging of this vehicle by a laser beam director (LBD).</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="int16_t" name="lbd_id">Index of the LBD whose beam charges the vehicle, -1 if none.</field>
      <field type="float" name="received_power" units="W">Electrical power received from the beam (eq. 2 of the model).</field>
      <field type="float" name="distance" units="m">3-D distance to that LBD (NaN if none).</field>
      <field type="uint8_t" name="inside_area">1 if the vehicle is inside a charging area, else 0.</field>
    </message>
    <message id="53102" name="LBDSIL_ENERGY_STATUS">
      <description>Battery energy of this vehicle from the energy ledger, in joules (BATTERY_STATUS only carries whole percent and hectojoules).</description>
      <field type="uint32_t" name="time_boot_ms" units="ms">Timestamp (time since system boot).</field>
      <field type="float" name="energy" units="J">Energy left in the battery.</field>
      <field type="float" name="capacity" units="J">Battery capacity.</field>
      <field type="uint8_t" name="alive">1 while the vehicle has energy, 0 once it ran dry.</field>
    </message>
  </messages>
</mavlink>
