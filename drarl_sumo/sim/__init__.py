"""Everything that talks to SUMO: the session, nets, spawning, log replay, release, the ego, geometry.

This package is the only place that imports libsumo, traci or sumolib; importing it starts nothing.
"""
