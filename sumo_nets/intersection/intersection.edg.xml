<?xml version="1.0" encoding="UTF-8"?>
<!-- Every edge: lane 0 = sidewalk (pedestrians only), lane 1 = the driving lane.
     E-W is the major road (priority 3), N-S the minor road (priority 1). -->
<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/edges_file.xsd">
    <edge id="W2C" from="W" to="C" priority="3" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="C2W" from="C" to="W" priority="3" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="E2C" from="E" to="C" priority="3" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="C2E" from="C" to="E" priority="3" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="S2C" from="S" to="C" priority="1" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="C2S" from="C" to="S" priority="1" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="N2C" from="N" to="C" priority="1" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
    <edge id="C2N" from="C" to="N" priority="1" numLanes="2" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="pedestrian" width="3.2"/>
    </edge>
</edges>
