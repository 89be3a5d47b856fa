<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="lift_position" guid="{5a1c0d52-lift-position-fmi2}"
                     description="P position control of the lift cylinder (tests/fmu/lift_position.c)"
                     variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="lift_position" canHandleVariableCommunicationStepSize="true"/>
  <UnitDefinitions>
    <Unit name="mm"><BaseUnit m="1" factor="0.001"/></Unit>
    <Unit name="MPa"><BaseUnit kg="1" m="-1" s="-2" factor="1e6"/></Unit>
    <Unit name="1/mm"><BaseUnit m="-1" factor="1000"/></Unit>
  </UnitDefinitions>
  <DefaultExperiment stepSize="0.001"/>
  <ModelVariables>
    <ScalarVariable name="x_lift" valueReference="0" causality="input" variability="continuous">
      <Real start="0" unit="mm"/></ScalarVariable>
    <ScalarVariable name="x_ref_lift" valueReference="1" causality="input" variability="continuous">
      <Real start="0" unit="mm"/></ScalarVariable>
    <ScalarVariable name="Kp" valueReference="2" causality="parameter" variability="fixed" initial="exact"
                    description="DFCU states per mm of position error"><Real start="1" unit="1/mm"/></ScalarVariable>
    <ScalarVariable name="deadband" valueReference="3" causality="parameter" variability="fixed" initial="exact">
      <Real start="0.5" unit="mm"/></ScalarVariable>
    <ScalarVariable name="p_supply" valueReference="4" causality="parameter" variability="fixed" initial="exact">
      <Real start="10" unit="MPa"/></ScalarVariable>
    <ScalarVariable name="u_PA" valueReference="5" causality="output" variability="discrete"><Integer/></ScalarVariable>
    <ScalarVariable name="u_AT" valueReference="6" causality="output" variability="discrete"><Integer/></ScalarVariable>
    <ScalarVariable name="u_PB" valueReference="7" causality="output" variability="discrete"><Integer/></ScalarVariable>
    <ScalarVariable name="u_BT" valueReference="8" causality="output" variability="discrete"><Integer/></ScalarVariable>
    <ScalarVariable name="p_ref" valueReference="9" causality="output" variability="discrete">
      <Real unit="MPa"/></ScalarVariable>
    <ScalarVariable name="error" valueReference="10" causality="output" variability="discrete">
      <Real unit="mm"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="6"/><Unknown index="7"/><Unknown index="8"/><Unknown index="9"/><Unknown index="10"/>
      <Unknown index="11"/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="6"/><Unknown index="7"/><Unknown index="8"/><Unknown index="9"/><Unknown index="10"/>
      <Unknown index="11"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
