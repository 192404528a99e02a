<?xml version="1.0" encoding="UTF-8"?>
<!-- Cross-section of each direction, from the kerb outwards (right-hand traffic):
       lane 0  sidewalk       2.0 m  pedestrians only
       lane 1  parking strip  2.5 m  no traffic at all; off-road parkingAreas of the driving lane
                                     (two_lane_road.add.xml) put parked cars exactly on it
       lane 2  driving lane   3.2 m
     The two driving lanes are each other's opposite lane (<neigh>), so a vehicle can overtake
     through the oncoming lane. -->
<edges xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/edges_file.xsd">
    <edge id="AB" from="A" to="B" priority="1" numLanes="3" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="all" width="2.5"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
        <neigh lane="BA_2"/>
    </edge>
    <edge id="BA" from="B" to="A" priority="1" numLanes="3" speed="13.89">
        <lane index="0" allow="pedestrian" width="2.0"/>
        <lane index="1" disallow="all" width="2.5"/>
        <lane index="2" disallow="pedestrian" width="3.2"/>
        <neigh lane="AB_2"/>
    </edge>
</edges>
