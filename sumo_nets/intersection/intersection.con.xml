<?xml version="1.0" encoding="UTF-8"?>
<!-- Vehicle connections are computed by netconvert (all movements except U-turns).
     One unsignalised crossing per arm; priority="false": pedestrians do NOT have right of way,
     they wait at the kerb for a gap in the traffic on the crossed lanes.
     No xsi:noNamespaceSchemaLocation here on purpose: SUMO 1.28's connections_file.xsd types
     crossing/@priority as xsd:int although netconvert reads it as a bool, so validation
     (xml-validation=auto) would reject "false". -->
<connections>
    <crossing node="C" edges="W2C C2W" priority="false" width="4.0"/>
    <crossing node="C" edges="E2C C2E" priority="false" width="4.0"/>
    <crossing node="C" edges="S2C C2S" priority="false" width="4.0"/>
    <crossing node="C" edges="N2C C2N" priority="false" width="4.0"/>
</connections>
