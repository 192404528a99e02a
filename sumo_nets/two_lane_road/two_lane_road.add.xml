<?xml version="1.0" encoding="UTF-8"?>
<!-- Roadside parking along the eastbound edge AB. The areas are off-road (onRoad=false, the
     default): a car parked in them leaves the driving lane AB_2 and stands centred on the
     parking strip AB_1 (y = -4.45), so through traffic on AB_2 passes it without stopping.
     width = the strip's width (2.5 m); 10 spaces of 6 m per 60 m area.
     Park a car with  <stop parkingArea="pa_AB_0" parking="true" duration="..."/>  and
     departPos="stop" departSpeed="0" (it is parked from the second step on). -->
<additional xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://sumo.dlr.de/xsd/additional_file.xsd">
    <parkingArea id="pa_AB_0" lane="AB_2" startPos="100.0" endPos="160.0" roadsideCapacity="10" width="2.5"/>
    <parkingArea id="pa_AB_1" lane="AB_2" startPos="260.0" endPos="320.0" roadsideCapacity="10" width="2.5"/>
    <parkingArea id="pa_AB_2" lane="AB_2" startPos="420.0" endPos="480.0" roadsideCapacity="10" width="2.5"/>
</additional>
