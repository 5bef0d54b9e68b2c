<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="TankRig"
  guid="{2b8f5d1c-7e3a-4f60-a9d2-6c1b0e4f8a37}"
  description="Three-tank rig (docs/plant.md) with its own names and units: levels in cm, the pump input as a 0-100 % duty, a tunable pump gain"
  generationTool="TankRig hand-written C (tankd test FMU)"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">

  <ModelExchange modelIdentifier="TankRig" canGetAndSetFMUstate="false" canSerializeFMUstate="false" providesDirectionalDerivative="false">
    <SourceFiles><File name="tankrig.c"/></SourceFiles>
  </ModelExchange>

  <CoSimulation modelIdentifier="TankRig" canHandleVariableCommunicationStepSize="true" canInterpolateInputs="false"
    maxOutputDerivativeOrder="0" canGetAndSetFMUstate="false" canSerializeFMUstate="false" providesDirectionalDerivative="false">
    <SourceFiles><File name="tankrig.c"/></SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="cm"><BaseUnit m="1" factor="0.01"/></Unit>
    <Unit name="cm/s"><BaseUnit m="1" s="-1" factor="0.01"/></Unit>
    <Unit name="%"><BaseUnit factor="0.01"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>
    <Unit name="m3/(s.V)"><BaseUnit kg="-1" m="1" s="2" A="1"/></Unit>
  </UnitDefinitions>

  <DefaultExperiment startTime="0" stopTime="250" stepSize="0.01"/>

  <ModelVariables>
    <ScalarVariable name="duty" valueReference="0" causality="input" variability="continuous" description="pump duty: 100 % is 1 V">
      <Real unit="%" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="level_top" valueReference="1" causality="output" variability="continuous" initial="calculated">
      <Real unit="cm"/>
    </ScalarVariable>
    <ScalarVariable name="level_mid" valueReference="2" causality="output" variability="continuous" initial="calculated">
      <Real unit="cm"/>
    </ScalarVariable>
    <ScalarVariable name="level_bottom" valueReference="3" causality="output" variability="continuous" initial="calculated">
      <Real unit="cm"/>
    </ScalarVariable>
    <ScalarVariable name="spilling" valueReference="4" causality="output" variability="discrete" initial="calculated" description="some tank is at the rim">
      <Boolean/>
    </ScalarVariable>
    <ScalarVariable name="gain" valueReference="5" causality="parameter" variability="tunable" initial="exact" description="pump gain">
      <Real unit="m3/(s.V)" start="9.78e-5"/>
    </ScalarVariable>
    <ScalarVariable name="dead_zone" valueReference="6" causality="parameter" variability="tunable" initial="exact" description="pump dead zone">
      <Real unit="V" start="0.3867"/>
    </ScalarVariable>
    <ScalarVariable name="valve1" valueReference="7" causality="parameter" variability="tunable" initial="exact" description="outflow coefficient of the top tank (m^2.5/s)">
      <Real start="1.1081e-4"/>
    </ScalarVariable>
    <ScalarVariable name="valve2" valueReference="8" causality="parameter" variability="tunable" initial="exact">
      <Real start="8.4315e-5"/>
    </ScalarVariable>
    <ScalarVariable name="valve3" valueReference="9" causality="parameter" variability="tunable" initial="exact">
      <Real start="8.2107e-5"/>
    </ScalarVariable>
    <ScalarVariable name="level_top_start" valueReference="10" causality="parameter" variability="fixed" initial="exact">
      <Real unit="cm" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="level_mid_start" valueReference="11" causality="parameter" variability="fixed" initial="exact">
      <Real unit="cm" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="level_bottom_start" valueReference="12" causality="parameter" variability="fixed" initial="exact">
      <Real unit="cm" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="der(level_top)" valueReference="13" causality="local" variability="continuous" initial="calculated">
      <Real unit="cm/s" derivative="2"/>
    </ScalarVariable>
    <ScalarVariable name="der(level_mid)" valueReference="14" causality="local" variability="continuous" initial="calculated">
      <Real unit="cm/s" derivative="3"/>
    </ScalarVariable>
    <ScalarVariable name="der(level_bottom)" valueReference="15" causality="local" variability="continuous" initial="calculated">
      <Real unit="cm/s" derivative="4"/>
    </ScalarVariable>
    <ScalarVariable name="max_step" valueReference="16" causality="parameter" variability="tunable" initial="exact" description="longest internal RK4 step of doStep">
      <Real unit="s" start="0.0025"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="2"/>
      <Unknown index="3"/>
      <Unknown index="4"/>
      <Unknown index="5"/>
    </Outputs>
    <Derivatives>
      <Unknown index="14"/>
      <Unknown index="15"/>
      <Unknown index="16"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="2"/>
      <Unknown index="3"/>
      <Unknown index="4"/>
      <Unknown index="5"/>
      <Unknown index="14"/>
      <Unknown index="15"/>
      <Unknown index="16"/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
