"""The SUMO layer: network build, demand, and the libsumo bridge.

This is the only package of cavmerge that imports ``libsumo``/``traci``/``sumolib``.
Importing it starts nothing; SUMO runs only inside :class:`SumoBridge.start`.
"""
