<?xml version="1.0" encoding="UTF-8"?>

<!-- generated on 2026-12-13T13:04:26.708408+00:00 by Eclipse SUMO netconvert 1.28.0
<netconvertConfiguration xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/netconvertConfiguration.xsd">

    <input>
        <node-files value="/work/main/sumo_nets/intersection/intersection.nod.xml"/>
        <edge-files value="/work/main/sumo_nets/intersection/intersection.edg.xml"/>
        <connection-files value="/work/main/sumo_nets/intersection/intersection.con.xml"/>
    </input>

    <output>
        <output-file value="intersection.net.xml"/>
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

    <location netOffset="0.00,0.00" convBoundary="-150.00,-150.00,150.00,150.00" origBoundary="-150.00,-150.00,150.00,150.00" projParameter="!"/>

    <edge id=":C_0" function="internal">
        <lane id=":C_0_0" index="0" disallow="pedestrian" speed="6.51" length="9.03" width="3.20" shape="-1.60,7.20 -1.95,4.75 -3.00,3.00 -4.75,1.95 -7.20,1.60"/>
    </edge>
    <edge id=":C_1" function="internal">
        <lane id=":C_1_0" index="0" disallow="pedestrian" speed="13.89" length="14.40" width="3.20" shape="-1.60,7.20 -1.60,-7.20"/>
    </edge>
    <edge id=":C_2" function="internal">
        <lane id=":C_2_0" index="0" disallow="pedestrian" speed="8.00" length="14.19" width="3.20" shape="-1.60,7.20 -1.05,3.35 0.60,0.60 3.35,-1.05 7.20,-1.60"/>
    </edge>
    <edge id=":C_3" function="internal">
        <lane id=":C_3_0" index="0" disallow="pedestrian" speed="6.51" length="4.75" width="3.20" shape="7.20,1.60 4.75,1.95 3.00,3.00 2.88,3.20"/>
    </edge>
    <edge id=":C_4" function="internal">
        <lane id=":C_4_0" index="0" disallow="pedestrian" speed="13.89" length="14.40" width="3.20" shape="7.20,1.60 -7.20,1.60"/>
    </edge>
    <edge id=":C_5" function="internal">
        <lane id=":C_5_0" index="0" disallow="pedestrian" speed="8.00" length="4.07" width="3.20" shape="7.20,1.60 3.35,1.05 3.20,0.96"/>
    </edge>
    <edge id=":C_12" function="internal">
        <lane id=":C_12_0" index="0" disallow="pedestrian" speed="6.51" length="4.28" width="3.20" shape="2.88,3.20 1.95,4.75 1.60,7.20"/>
    </edge>
    <edge id=":C_13" function="internal">
        <lane id=":C_13_0" index="0" disallow="pedestrian" speed="8.00" length="10.13" width="3.20" shape="3.20,0.96 0.60,-0.60 -1.05,-3.35 -1.60,-7.20"/>
    </edge>
    <edge id=":C_6" function="internal">
        <lane id=":C_6_0" index="0" disallow="pedestrian" speed="6.51" length="9.03" width="3.20" shape="1.60,-7.20 1.95,-4.75 3.00,-3.00 4.75,-1.95 7.20,-1.60"/>
    </edge>
    <edge id=":C_7" function="internal">
        <lane id=":C_7_0" index="0" disallow="pedestrian" speed="13.89" length="14.40" width="3.20" shape="1.60,-7.20 1.60,7.20"/>
    </edge>
    <edge id=":C_8" function="internal">
        <lane id=":C_8_0" index="0" disallow="pedestrian" speed="8.00" length="14.19" width="3.20" shape="1.60,-7.20 1.05,-3.35 -0.60,-0.60 -3.35,1.05 -7.20,1.60"/>
    </edge>
    <edge id=":C_9" function="internal">
        <lane id=":C_9_0" index="0" disallow="pedestrian" speed="6.51" length="4.75" width="3.20" shape="-7.20,-1.60 -4.75,-1.95 -3.00,-3.00 -2.88,-3.20"/>
    </edge>
    <edge id=":C_10" function="internal">
        <lane id=":C_10_0" index="0" disallow="pedestrian" speed="13.89" length="14.40" width="3.20" shape="-7.20,-1.60 7.20,-1.60"/>
    </edge>
    <edge id=":C_11" function="internal">
        <lane id=":C_11_0" index="0" disallow="pedestrian" speed="8.00" length="4.07" width="3.20" shape="-7.20,-1.60 -3.35,-1.05 -3.20,-0.96"/>
    </edge>
    <edge id=":C_14" function="internal">
        <lane id=":C_14_0" index="0" disallow="pedestrian" speed="6.51" length="4.28" width="3.20" shape="-2.88,-3.20 -1.95,-4.75 -1.60,-7.20"/>
    </edge>
    <edge id=":C_15" function="internal">
        <lane id=":C_15_0" index="0" disallow="pedestrian" speed="8.00" length="10.13" width="3.20" shape="-3.20,-0.96 -0.60,0.60 1.05,3.35 1.60,7.20"/>
    </edge>
    <edge id=":C_c0" function="crossing" crossingEdges="C2N N2C">
        <lane id=":C_c0_0" index="0" allow="pedestrian" speed="2.78" length="6.40" width="4.00" shape="3.20,5.20 -3.20,5.20" outlineShape="3.20,7.20 -3.30,7.20 -7.20,3.20 -7.20,5.20 -5.20,7.20 -3.20,7.20 -7.20,3.20 7.20,3.20 5.98,3.31 4.98,3.64 4.20,4.20 3.64,4.98 3.31,5.98"/>
    </edge>
    <edge id=":C_c1" function="crossing" crossingEdges="C2E E2C">
        <lane id=":C_c1_0" index="0" allow="pedestrian" speed="2.78" length="6.40" width="4.00" shape="5.20,-3.20 5.20,3.20" outlineShape="7.20,-3.20 7.20,3.30 3.20,7.20 5.20,7.20 7.20,5.20 7.20,3.20 3.20,7.20 3.20,-7.20 3.31,-5.98 3.64,-4.98 4.20,-4.20 4.98,-3.64 5.98,-3.31"/>
    </edge>
    <edge id=":C_c2" function="crossing" crossingEdges="C2S S2C">
        <lane id=":C_c2_0" index="0" allow="pedestrian" speed="2.78" length="6.40" width="4.00" shape="-3.20,-5.20 3.20,-5.20" outlineShape="-3.20,-7.20 3.30,-7.20 7.20,-3.20 7.20,-5.20 5.20,-7.20 3.20,-7.20 7.20,-3.20 -7.20,-3.20 -5.98,-3.31 -4.98,-3.64 -4.20,-4.20 -3.64,-4.98 -3.31,-5.98"/>
    </edge>
    <edge id=":C_c3" function="crossing" crossingEdges="C2W W2C">
        <lane id=":C_c3_0" index="0" allow="pedestrian" speed="2.78" length="6.40" width="4.00" shape="-5.20,3.20 -5.20,-3.20" outlineShape="-7.20,3.20 -7.20,-3.30 -3.20,-7.20 -5.20,-7.20 -7.20,-5.20 -7.20,-3.20 -3.20,-7.20 -3.20,7.20 -3.31,5.98 -3.64,4.98 -4.20,4.20 -4.98,3.64 -5.98,3.31"/>
    </edge>
    <edge id=":C_w0" function="walkingarea">
        <lane id=":C_w0_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="-7.20,3.20 -7.20,5.20 -5.20,7.20 -3.20,7.20 -3.31,5.98 -3.64,4.98 -4.20,4.20 -4.98,3.64 -5.98,3.31"/>
    </edge>
    <edge id=":C_w1" function="walkingarea">
        <lane id=":C_w1_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="3.20,7.20 5.20,7.20 7.20,5.20 7.20,3.20 5.98,3.31 4.98,3.64 4.20,4.20 3.64,4.98 3.31,5.98"/>
    </edge>
    <edge id=":C_w2" function="walkingarea">
        <lane id=":C_w2_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="7.20,-3.20 7.20,-5.20 5.20,-7.20 3.20,-7.20 3.31,-5.98 3.64,-4.98 4.20,-4.20 4.98,-3.64 5.98,-3.31"/>
    </edge>
    <edge id=":C_w3" function="walkingarea">
        <lane id=":C_w3_0" index="0" allow="pedestrian" speed="2.78" length="3.30" width="4.00" shape="-3.20,-7.20 -5.20,-7.20 -7.20,-5.20 -7.20,-3.20 -5.98,-3.31 -4.98,-3.64 -4.20,-4.20 -3.64,-4.98 -3.31,-5.98"/>
    </edge>
    <edge id=":E_w0" function="walkingarea">
        <lane id=":E_w0_0" index="0" allow="pedestrian" speed="2.78" length="8.40" width="2.00" shape="150.00,3.20 150.00,5.20 150.00,-5.20 150.00,-3.20"/>
    </edge>
    <edge id=":N_w0" function="walkingarea">
        <lane id=":N_w0_0" index="0" allow="pedestrian" speed="2.78" length="8.40" width="2.00" shape="-3.20,150.00 -5.20,150.00 5.20,150.00 3.20,150.00"/>
    </edge>
    <edge id=":S_w0" function="walkingarea">
        <lane id=":S_w0_0" index="0" allow="pedestrian" speed="2.78" length="8.40" width="2.00" shape="3.20,-150.00 5.20,-150.00 -5.20,-150.00 -3.20,-150.00"/>
    </edge>
    <edge id=":W_w0" function="walkingarea">
        <lane id=":W_w0_0" index="0" allow="pedestrian" speed="2.78" length="8.40" width="2.00" shape="-150.00,-3.20 -150.00,-5.20 -150.00,5.20 -150.00,3.20"/>
    </edge>

    <edge id="C2E" from="C" to="E" priority="3">
        <lane id="C2E_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="7.20,-4.20 150.00,-4.20"/>
        <lane id="C2E_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="7.20,-1.60 150.00,-1.60"/>
    </edge>
    <edge id="C2N" from="C" to="N" priority="1">
        <lane id="C2N_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="4.20,7.20 4.20,150.00"/>
        <lane id="C2N_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="1.60,7.20 1.60,150.00"/>
    </edge>
    <edge id="C2S" from="C" to="S" priority="1">
        <lane id="C2S_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="-4.20,-7.20 -4.20,-150.00"/>
        <lane id="C2S_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="-1.60,-7.20 -1.60,-150.00"/>
    </edge>
    <edge id="C2W" from="C" to="W" priority="3">
        <lane id="C2W_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="-7.20,4.20 -150.00,4.20"/>
        <lane id="C2W_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="-7.20,1.60 -150.00,1.60"/>
    </edge>
    <edge id="E2C" from="E" to="C" priority="3">
        <lane id="E2C_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="150.00,4.20 7.20,4.20"/>
        <lane id="E2C_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="150.00,1.60 7.20,1.60"/>
    </edge>
    <edge id="N2C" from="N" to="C" priority="1">
        <lane id="N2C_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="-4.20,150.00 -4.20,7.20"/>
        <lane id="N2C_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="-1.60,150.00 -1.60,7.20"/>
    </edge>
    <edge id="S2C" from="S" to="C" priority="1">
        <lane id="S2C_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="4.20,-150.00 4.20,-7.20"/>
        <lane id="S2C_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="1.60,-150.00 1.60,-7.20"/>
    </edge>
    <edge id="W2C" from="W" to="C" priority="3">
        <lane id="W2C_0" index="0" allow="pedestrian" speed="13.89" length="142.80" width="2.00" shape="-150.00,-4.20 -7.20,-4.20"/>
        <lane id="W2C_1" index="1" disallow="pedestrian" speed="13.89" length="142.80" width="3.20" shape="-150.00,-1.60 -7.20,-1.60"/>
    </edge>

    <junction id="C" type="priority" x="0.00" y="0.00" incLanes="N2C_0 N2C_1 E2C_0 E2C_1 S2C_0 S2C_1 W2C_0 W2C_1 :C_w1_0 :C_w2_0 :C_w3_0 :C_w0_0" intLanes=":C_0_0 :C_1_0 :C_2_0 :C_12_0 :C_4_0 :C_13_0 :C_6_0 :C_7_0 :C_8_0 :C_14_0 :C_10_0 :C_15_0 :C_c0_0 :C_c1_0 :C_c2_0 :C_c3_0" shape="-5.20,7.20 5.20,7.20 5.42,6.09 5.70,5.70 6.09,5.42 6.59,5.26 7.20,5.20 7.20,-5.20 6.09,-5.42 5.70,-5.70 5.42,-6.09 5.26,-6.59 5.20,-7.20 -5.20,-7.20 -5.42,-6.09 -5.70,-5.70 -6.09,-5.42 -6.59,-5.26 -7.20,-5.20 -7.20,5.20 -6.09,5.42 -5.70,5.70 -5.42,6.09 -5.26,6.59">
        <request index="0"  response="1000000000010000" foes="1001000100010000" cont="0"/>
        <request index="1"  response="0000111000110000" foes="0101111100110000" cont="0"/>
        <request index="2"  response="0010110111110000" foes="0011110111110000" cont="0"/>
        <request index="3"  response="0001000000000000" foes="0011100010000000" cont="1"/>
        <request index="4"  response="0000000000000000" foes="1010100110000111" cont="0"/>
        <request index="5"  response="0100111000000000" foes="0110111110000110" cont="1"/>
        <request index="6"  response="0010010000000000" foes="0110010000000100" cont="0"/>
        <request index="7"  response="0000110000111000" foes="0101110000111100" cont="0"/>
        <request index="8"  response="1000110000110011" foes="1100110000110111" cont="0"/>
        <request index="9"  response="0100000000000000" foes="1100000000100010" cont="1"/>
        <request index="10" response="0000000000000000" foes="1010000111100110" cont="0"/>
        <request index="11" response="0001000000011000" foes="1001000110111110" cont="1"/>
        <request index="12" response="0000000010000111" foes="0000100010001111" cont="0"/>
        <request index="13" response="0000010000111000" foes="0000010001111100" cont="0"/>
        <request index="14" response="0000000111000010" foes="0000001111100010" cont="0"/>
        <request index="15" response="0000111000010000" foes="0000111100010001" cont="0"/>
    </junction>
    <junction id="E" type="dead_end" x="150.00" y="0.00" incLanes="C2E_0 C2E_1" intLanes="" shape="150.00,0.00 150.00,-5.20 150.00,0.00"/>
    <junction id="N" type="dead_end" x="0.00" y="150.00" incLanes="C2N_0 C2N_1" intLanes="" shape="0.00,150.00 5.20,150.00 0.00,150.00"/>
    <junction id="S" type="dead_end" x="0.00" y="-150.00" incLanes="C2S_0 C2S_1" intLanes="" shape="0.00,-150.00 -5.20,-150.00 0.00,-150.00"/>
    <junction id="W" type="dead_end" x="-150.00" y="0.00" incLanes="C2W_0 C2W_1" intLanes="" shape="-150.00,0.00 -150.00,5.20 -150.00,0.00"/>

    <junction id=":C_12_0" type="internal" x="2.88" y="3.20" incLanes=":C_3_0" intLanes=":C_7_0 :C_11_0 :C_c0_0 :C_c1_0"/>
    <junction id=":C_13_0" type="internal" x="3.20" y="0.96" incLanes=":C_5_0 W2C_1" intLanes=":C_1_0 :C_2_0 :C_7_0 :C_8_0 :C_9_0 :C_10_0 :C_c1_0 :C_c2_0"/>
    <junction id=":C_14_0" type="internal" x="-2.88" y="-3.20" incLanes=":C_9_0" intLanes=":C_1_0 :C_5_0 :C_c2_0 :C_c3_0"/>
    <junction id=":C_15_0" type="internal" x="-3.20" y="-0.96" incLanes=":C_11_0 E2C_1" intLanes=":C_1_0 :C_2_0 :C_3_0 :C_4_0 :C_7_0 :C_8_0 :C_c0_0 :C_c3_0"/>

    <connection from="E2C" to="C2N" fromLane="1" toLane="1" via=":C_3_0" dir="r" state="m"/>
    <connection from="E2C" to="C2W" fromLane="1" toLane="1" via=":C_4_0" dir="s" state="M"/>
    <connection from="E2C" to="C2S" fromLane="1" toLane="1" via=":C_5_0" dir="l" state="m"/>
    <connection from="N2C" to="C2W" fromLane="1" toLane="1" via=":C_0_0" dir="r" state="m"/>
    <connection from="N2C" to="C2S" fromLane="1" toLane="1" via=":C_1_0" dir="s" state="m"/>
    <connection from="N2C" to="C2E" fromLane="1" toLane="1" via=":C_2_0" dir="l" state="m"/>
    <connection from="S2C" to="C2E" fromLane="1" toLane="1" via=":C_6_0" dir="r" state="m"/>
    <connection from="S2C" to="C2N" fromLane="1" toLane="1" via=":C_7_0" dir="s" state="m"/>
    <connection from="S2C" to="C2W" fromLane="1" toLane="1" via=":C_8_0" dir="l" state="m"/>
    <connection from="W2C" to="C2S" fromLane="1" toLane="1" via=":C_9_0" dir="r" state="m"/>
    <connection from="W2C" to="C2E" fromLane="1" toLane="1" via=":C_10_0" dir="s" state="M"/>
    <connection from="W2C" to="C2N" fromLane="1" toLane="1" via=":C_11_0" dir="l" state="m"/>

    <connection from=":C_0" to="C2W" fromLane="0" toLane="1" dir="r" state="M"/>
    <connection from=":C_1" to="C2S" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_2" to="C2E" fromLane="0" toLane="1" dir="l" state="M"/>
    <connection from=":C_3" to="C2N" fromLane="0" toLane="1" via=":C_12_0" dir="r" state="m"/>
    <connection from=":C_12" to="C2N" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":C_4" to="C2W" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_5" to="C2S" fromLane="0" toLane="1" via=":C_13_0" dir="l" state="m"/>
    <connection from=":C_13" to="C2S" fromLane="0" toLane="1" dir="l" state="m"/>
    <connection from=":C_6" to="C2E" fromLane="0" toLane="1" dir="r" state="M"/>
    <connection from=":C_7" to="C2N" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_8" to="C2W" fromLane="0" toLane="1" dir="l" state="M"/>
    <connection from=":C_9" to="C2S" fromLane="0" toLane="1" via=":C_14_0" dir="r" state="m"/>
    <connection from=":C_14" to="C2S" fromLane="0" toLane="1" dir="r" state="m"/>
    <connection from=":C_10" to="C2E" fromLane="0" toLane="1" dir="s" state="M"/>
    <connection from=":C_11" to="C2N" fromLane="0" toLane="1" via=":C_15_0" dir="l" state="m"/>
    <connection from=":C_15" to="C2N" fromLane="0" toLane="1" dir="l" state="m"/>

    <connection from=":C_c0" to=":C_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_c1" to=":C_w1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_c2" to=":C_w2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_c3" to=":C_w3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w0" to=":C_c3" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":C_w0" to="C2W" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="N2C" to=":C_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w1" to=":C_c0" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":C_w1" to="C2N" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="E2C" to=":C_w1" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w2" to=":C_c1" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":C_w2" to="C2E" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="S2C" to=":C_w2" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":C_w3" to=":C_c2" fromLane="0" toLane="0" dir="s" state="m"/>
    <connection from=":C_w3" to="C2S" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="W2C" to=":C_w3" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":E_w0" to="E2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2E" to=":E_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":N_w0" to="N2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2N" to=":N_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":S_w0" to="S2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2S" to=":S_w0" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from=":W_w0" to="W2C" fromLane="0" toLane="0" dir="s" state="M"/>
    <connection from="C2W" to=":W_w0" fromLane="0" toLane="0" dir="s" state="M"/>
</net>
