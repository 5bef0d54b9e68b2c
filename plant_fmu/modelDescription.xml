<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="ThreeTank"
  guid="{5f0c2f7e-6a7b-4d0e-9b1c-3a2d1e0f7c42}"
  description="Three-tank plant (the equations of daemon/model/__init__.py): one pump fills tank 1, water falls through valves from tank 1 to 2, 2 to 3 and 3 to the reservoir; a tank at hmax overflows"
  generationTool="tankd plant_fmu"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">

  <ModelExchange modelIdentifier="ThreeTank"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="false"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="model.c"/>
      <File name="fmi2Functions.c"/>
    </SourceFiles>
  </ModelExchange>

  <CoSimulation modelIdentifier="ThreeTank"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="false"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="model.c"/>
      <File name="fmi2Functions.c"/>
    </SourceFiles>
  </CoSimulation>

  <UnitDefinitions>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
    <Unit name="V"><BaseUnit kg="1" m="2" s="-3" A="-1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="m3/s"><BaseUnit m="3" s="-1"/></Unit>
    <Unit name="m3/(s.V)"><BaseUnit kg="-1" m="1" s="2" A="1"/></Unit>
  </UnitDefinitions>

  <LogCategories>
    <Category name="logStatusError" description="errors: bad parameters, calls in the wrong state"/>
    <Category name="logEvents" description="begin and end of an overflow"/>
  </LogCategories>

  <DefaultExperiment startTime="0" stopTime="250" stepSize="0.01"/>

  <ModelVariables>
    <!-- index 1 -->
    <ScalarVariable name="time" valueReference="0" causality="independent" variability="continuous" description="simulation time">
      <Real unit="s"/>
    </ScalarVariable>
    <!-- index 2 -->
    <ScalarVariable name="u" valueReference="1" causality="input" variability="continuous" description="pump voltage, held over a communication step">
      <Real unit="V" start="0.54"/>
    </ScalarVariable>
    <!-- index 3..5: the continuous states -->
    <ScalarVariable name="H1" valueReference="2" causality="output" variability="continuous" initial="calculated" description="level of tank 1 (top)">
      <Real unit="m"/>
    </ScalarVariable>
    <ScalarVariable name="H2" valueReference="3" causality="output" variability="continuous" initial="calculated" description="level of tank 2 (middle, trapezoid)">
      <Real unit="m"/>
    </ScalarVariable>
    <ScalarVariable name="H3" valueReference="4" causality="output" variability="continuous" initial="calculated" description="level of tank 3 (bottom, circular)">
      <Real unit="m"/>
    </ScalarVariable>
    <!-- index 6 -->
    <ScalarVariable name="q" valueReference="5" causality="output" variability="continuous" initial="calculated" description="pump inflow kq*max(u-u0, 0)">
      <Real unit="m3/s"/>
    </ScalarVariable>
    <!-- index 7..9 -->
    <ScalarVariable name="der(H1)" valueReference="6" causality="local" variability="continuous" initial="calculated">
      <Real unit="m/s" derivative="3"/>
    </ScalarVariable>
    <ScalarVariable name="der(H2)" valueReference="7" causality="local" variability="continuous" initial="calculated">
      <Real unit="m/s" derivative="4"/>
    </ScalarVariable>
    <ScalarVariable name="der(H3)" valueReference="8" causality="local" variability="continuous" initial="calculated">
      <Real unit="m/s" derivative="5"/>
    </ScalarVariable>
    <!-- index 10 -->
    <ScalarVariable name="overflow" valueReference="9" causality="output" variability="discrete" initial="calculated" description="true while some tank is at hmax">
      <Boolean/>
    </ScalarVariable>
    <!-- index 11..27: daemon.model.PlantParams -->
    <ScalarVariable name="hmax" valueReference="10" causality="parameter" variability="tunable" initial="exact" description="height of every tank; a level at hmax overflows">
      <Real unit="m" start="0.35"/>
    </ScalarVariable>
    <ScalarVariable name="a" valueReference="11" causality="parameter" variability="tunable" initial="exact" description="width of the top tank's constant section">
      <Real unit="m" start="0.25"/>
    </ScalarVariable>
    <ScalarVariable name="b" valueReference="12" causality="parameter" variability="tunable" initial="exact" description="widening of the middle tank over its height">
      <Real unit="m" start="0.345"/>
    </ScalarVariable>
    <ScalarVariable name="c" valueReference="13" causality="parameter" variability="tunable" initial="exact" description="bottom width of the middle tank">
      <Real unit="m" start="0.10"/>
    </ScalarVariable>
    <ScalarVariable name="w" valueReference="14" causality="parameter" variability="tunable" initial="exact" description="depth of all tanks">
      <Real unit="m" start="0.035"/>
    </ScalarVariable>
    <ScalarVariable name="R" valueReference="15" causality="parameter" variability="tunable" initial="exact" description="radius of the bottom tank's circular profile">
      <Real unit="m" start="0.364"/>
    </ScalarVariable>
    <ScalarVariable name="alpha1" valueReference="16" causality="parameter" variability="tunable" initial="exact" description="outflow exponent of tank 1, in (0, 1]">
      <Real start="0.5"/>
    </ScalarVariable>
    <ScalarVariable name="alpha2" valueReference="17" causality="parameter" variability="tunable" initial="exact" description="outflow exponent of tank 2, in (0, 1]">
      <Real start="0.5"/>
    </ScalarVariable>
    <ScalarVariable name="alpha3" valueReference="18" causality="parameter" variability="tunable" initial="exact" description="outflow exponent of tank 3, in (0, 1]">
      <Real start="0.5"/>
    </ScalarVariable>
    <ScalarVariable name="C1" valueReference="19" causality="parameter" variability="tunable" initial="exact" description="outflow coefficient of tank 1 (m^2.5/s for alpha1=0.5)">
      <Real start="1.1081e-4"/>
    </ScalarVariable>
    <ScalarVariable name="C2" valueReference="20" causality="parameter" variability="tunable" initial="exact" description="outflow coefficient of tank 2 (m^2.5/s for alpha2=0.5)">
      <Real start="8.4315e-5"/>
    </ScalarVariable>
    <ScalarVariable name="C3" valueReference="21" causality="parameter" variability="tunable" initial="exact" description="outflow coefficient of tank 3 (m^2.5/s for alpha3=0.5)">
      <Real start="8.2107e-5"/>
    </ScalarVariable>
    <ScalarVariable name="kq" valueReference="22" causality="parameter" variability="tunable" initial="exact" description="pump gain">
      <Real unit="m3/(s.V)" start="9.78e-5"/>
    </ScalarVariable>
    <ScalarVariable name="u0" valueReference="23" causality="parameter" variability="tunable" initial="exact" description="pump dead zone">
      <Real unit="V" start="0.3867"/>
    </ScalarVariable>
    <ScalarVariable name="u_min" valueReference="24" causality="parameter" variability="tunable" initial="exact" description="low end of the control range (checked, not applied: the plant takes any u)">
      <Real unit="V" start="0.54"/>
    </ScalarVariable>
    <ScalarVariable name="u_max" valueReference="25" causality="parameter" variability="tunable" initial="exact" description="high end of the control range (checked, not applied: the plant takes any u)">
      <Real unit="V" start="1.0"/>
    </ScalarVariable>
    <ScalarVariable name="beta3_floor_level" valueReference="26" causality="parameter" variability="tunable" initial="exact" description="level below which the bottom tank's section is held constant">
      <Real unit="m" start="1e-3"/>
    </ScalarVariable>
    <!-- index 28..30 -->
    <ScalarVariable name="H1_start" valueReference="27" causality="parameter" variability="fixed" initial="exact" description="initial level of tank 1, in [0, hmax]">
      <Real unit="m" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="H2_start" valueReference="28" causality="parameter" variability="fixed" initial="exact" description="initial level of tank 2, in [0, hmax]">
      <Real unit="m" start="0"/>
    </ScalarVariable>
    <ScalarVariable name="H3_start" valueReference="29" causality="parameter" variability="fixed" initial="exact" description="initial level of tank 3, in [0, hmax]">
      <Real unit="m" start="0"/>
    </ScalarVariable>
    <!-- index 31 -->
    <ScalarVariable name="nSubsteps" valueReference="30" causality="parameter" variability="tunable" initial="exact" description="RK4 sub-steps per Co-Simulation step (as daemon.model.step's substeps)">
      <Integer start="10" min="1"/>
    </ScalarVariable>
  </ModelVariables>

  <ModelStructure>
    <Outputs>
      <Unknown index="3"/>
      <Unknown index="4"/>
      <Unknown index="5"/>
      <Unknown index="6" dependencies="2" dependenciesKind="dependent"/>
      <Unknown index="10"/>
    </Outputs>
    <Derivatives>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="3"/>
      <Unknown index="4"/>
      <Unknown index="5"/>
      <Unknown index="6"/>
      <Unknown index="7"/>
      <Unknown index="8"/>
      <Unknown index="9"/>
      <Unknown index="10"/>
    </InitialUnknowns>
  </ModelStructure>

</fmiModelDescription>
