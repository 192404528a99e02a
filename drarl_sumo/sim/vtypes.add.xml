<?xml version="1.0" encoding="UTF-8"?>
<!-- Vehicle and person types of drarl-sumo, loaded into every simulation (SimConfig.argv).
     Driver parameters are sampled per vehicle (drarl_sumo.sim.spawn.DriverParamRanges) and set
     on the vehicle after insertion; the values here are only the types' starting points.
     speedDev=0: the desired speed is sampled explicitly, SUMO adds no second spread.
     lcOpposite=0 on normal traffic: the double yellow line, nobody overtakes through the
     opposite lane except a scripted vehicle of type "overtaker". -->
<additional>
    <vType id="npc" vClass="passenger" length="4.5" width="1.8" minGap="2.0"
           carFollowModel="IDM" accel="1.4" decel="2.0" emergencyDecel="7.5" tau="1.5" delta="4" stepping="0.25"
           speedFactor="1" speedDev="0" laneChangeModel="LC2013"
           lcStrategic="1.0" lcCooperative="0.5" lcSpeedGain="1.0" lcKeepRight="0.5" lcOpposite="0"/>
    <vType id="overtaker" vClass="passenger" length="4.5" width="1.8" minGap="2.0"
           carFollowModel="IDM" accel="2.5" decel="3.0" emergencyDecel="7.5" tau="1.0" delta="4" stepping="0.25"
           speedFactor="1" speedDev="0" laneChangeModel="LC2013" lcOpposite="1.0" lcSpeedGain="2.0" lcAssertive="1.5"/>
    <vType id="ego" vClass="passenger" length="4.5" width="1.8" minGap="2.0" speedFactor="1" speedDev="0"
           carFollowModel="IDM" accel="3.0" decel="6.0" emergencyDecel="8.0" color="1,0,0"/>
    <vType id="bike" vClass="bicycle" length="1.8" width="0.65" minGap="1.0" maxSpeed="7.0"
           carFollowModel="IDM" accel="1.2" decel="3.0" tau="1.0" speedFactor="1" speedDev="0"
           laneChangeModel="LC2013" lcOpposite="0"/>
    <vType id="parked" vClass="passenger" length="4.5" width="1.8" minGap="1.0" speedDev="0"/>
    <vType id="debris" vClass="passenger" length="0.8" width="0.8" minGap="0.5" speedDev="0" color="0.5,0.3,0.1"/>
    <vType id="ped" vClass="pedestrian" length="0.3" width="0.5" minGap="0.25" maxSpeed="1.3"
           speedDev="0" jmTimegapMinor="2.0"/>
    <!-- a scripted cyclist that rides across a pedestrian crossing (the pedestrian_rush family):
         a person, so that SUMO maps it onto walking areas and crossings, never onto a road lane -->
    <vType id="crossing_bike" vClass="pedestrian" length="1.8" width="0.65" minGap="0.5" maxSpeed="7.0"
           speedDev="0"/>
</additional>
