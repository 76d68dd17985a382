"""covpr_sim: headless multi-robot simulator and dataset generator for collaborative VPR.

Conventions (frames, poses, units, image formats) are defined once in :mod:`covpr_sim.records`.
"""

__version__ = "0.1.0"
