"""fleet: decentralized goal assignment for drone fleets (DGNN-GA).

The core package is pure computation: instances, the model, training, decoding and conflict
resolution, the baselines, the motion simulation and the wire format. It never imports `agent`
or `groundstation`.
"""

__version__ = "0.1.0"
