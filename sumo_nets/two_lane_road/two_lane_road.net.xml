<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-13T13:04:26.825032+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="/work/main/sumo_nets/two_lane_road/two_lane_road.nod.xml"/>
        <edge-files value="/work/main/sumo_nets/two_lane_road/two_lane_road.edg.xml"/>
    </input>

    <output>
        <output-file value="two_lane_road.net.xml"/>
    </output>

    <processing>
        <offset.disable-normalization value="true"/>
    </processing>

    <junctions>
        <no-turnarounds value="true"/>
    </junctions>

    <pedestrian>
        <sidewalks.guess value="false"/>
        <crossings.guess value="false"/>
        <walkingareas value="true"/>
    </pedestrian>

    <report>
        <verbose value="false"/>
    </report>

</netconvertConfiguration>
-->

<net version="1.20" junctionCornerDetail="5" walkingareas="true" limitTurnSpeed="5.50" xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/net_file.xsd">

    <location netOffset="0.00,0.00" convBoundary="0.00,0.00,600.00,0.00" origBoundary="0.00,0.00,600.00,0.00" projParameter="!"/>

    <edge id=":A_w0" function="walkingarea">
        <lane id=":A_w0_0" index="0" allow="pedestrian" speed="2.78" length="13.40" width="2.00" shape="0.00,-5.70 0.00,-7.70 0.00,7.70 0.00,5.70"/>
    </edge>
    <edge id=":B_w0" function="walkingarea">
        <lane id=":B_w0_0" index="0" allow="pedestrian" speed="2.78" length="13.40" width="2.00" shape="600.00,5.70 600.00,7.70 600.00,-7.70 600.00,-5.70"/>
    </edge>
    <edge id="AB" from="A" to="B" priority="1">
        <lane id="AB_0" index="0" allow="pedestrian" speed="13.89" length="600.00" width="2.00" shape="0.00,-6.70 600.00,-6.70"/>
        <lane id="AB_1" index="1" disallow="all" speed="13.89" length="600.00" width="2.50" shape="0.00,-4.45 600.00,-4.45"/>
        <lane id="AB_2" index="2" disallow="pedestrian" speed="13.89" length="600.00" width="3.20" shape="0.00,-1.60 600.00,-1.60">
            <neigh lane="BA_2"/>
        </lane>
    </edge>
    <edge id="BA" from="B" to="A" priority="1">
        <lane id="BA_0" index="0" allow="pedestrian" speed="13.89" length="600.00" width="2.00" shape="600.00,6.70 0.00,6.70"/>
        <lane id="BA_1" index="1" disallow="all" speed="13.89" length="600.00" width="2.50" shape="600.00,4.45 0.00,4.45"/>
        <lane id="BA_2" index="2" disallow="pedestrian" speed="13.89" length="600.00" width="3.20" shape="600.00,1.60 0.00,1.60">
            <neigh lane="AB_2"/>
        </lane>
    </edge>

    <junction id="A" type="dead_end" x="0.00" y="0.00" incLanes="BA_0 BA_1 BA_2" intLanes="" shape="0.00,0.00 0.00,7.70 0.00,0.00"/>
    <junction id="B" type="dead_end" x="600.00" y="0.00" incLanes="AB_0 AB_1 AB_2" intLanes="" shape="600.00,0.00 600.00,-7.70 600.00,0.00"/>

    <connection from=":A_w0" to="AB" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="BA" to=":A_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":B_w0" to="BA" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="AB" to=":B_w0" fromLane="0" toLane="0" dir="s" state="M"/>
</net>
