<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="lift_position" instantiationToken="{5a1c0d52-lift-position-fmi3}"
                     description="P position control of the lift cylinder (tests/fmu/lift_position.c)">
  <CoSimulation modelIdentifier="lift_position" canHandleVariableCommunicationStepSize="true"/>
  <UnitDefinitions>
    <Unit name="mm"><BaseUnit m="1" factor="0.001"/></Unit>
    <Unit name="MPa"><BaseUnit kg="1" m="-1" s="-2" factor="1e6"/></Unit>
    <Unit name="1/mm"><BaseUnit m="-1" factor="1000"/></Unit>
  </UnitDefinitions>
  <DefaultExperiment stepSize="0.001"/>
  <ModelVariables>
    <Float64 name="time" valueReference="11" causality="independent" variability="continuous"/>
    <Float64 name="x_lift" valueReference="0" causality="input" start="0" unit="mm"/>
    <Float64 name="x_ref_lift" valueReference="1" causality="input" start="0" unit="mm"/>
    <Float64 name="Kp" valueReference="2" causality="parameter" variability="fixed" start="1" unit="1/mm"
             description="DFCU states per mm of position error"/>
    <Float64 name="deadband" valueReference="3" causality="parameter" variability="fixed" start="0.5" unit="mm"/>
    <Float64 name="p_supply" valueReference="4" causality="parameter" variability="fixed" start="10" unit="MPa"/>
    <Int32 name="u_PA" valueReference="5" causality="output" variability="discrete"/>
    <Int32 name="u_AT" valueReference="6" causality="output" variability="discrete"/>
    <Int32 name="u_PB" valueReference="7" causality="output" variability="discrete"/>
    <Int32 name="u_BT" valueReference="8" causality="output" variability="discrete"/>
    <Float64 name="p_ref" valueReference="9" causality="output" variability="discrete" unit="MPa"/>
    <Float64 name="error" valueReference="10" causality="output" variability="discrete" unit="mm"/>
  </ModelVariables>
  <ModelStructure>
    <Output valueReference="5"/><Output valueReference="6"/><Output valueReference="7"/>
    <Output valueReference="8"/><Output valueReference="9"/><Output valueReference="10"/>
    <InitialUnknown valueReference="5"/><InitialUnknown valueReference="6"/><InitialUnknown valueReference="7"/>
    <InitialUnknown valueReference="8"/><InitialUnknown valueReference="9"/><InitialUnknown valueReference="10"/>
  </ModelStructure>
</fmiModelDescription>
