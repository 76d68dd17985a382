"""covpr_sim: headless multi-robot simulator and dataset generator for collaborative VPR.

Conventions (frames, poses, units, image formats) are defined once in :mod:`covpr_sim.records`.
``from covpr_sim import Simulator`` gives the simulator's Python API (:mod:`covpr_sim.sim`); it is loaded
on first use, so ``import covpr_sim.records`` stays free of OpenGL.
"""

__version__ = "0.1.0"

_SIM_NAMES = ("Observation", "Simulator", "SimulatorError", "StepResult")
__all__ = ["__version__", *_SIM_NAMES]


def __getattr__(name: str):
    if name in _SIM_NAMES:
        from . import sim

        return getattr(sim, name)
    raise AttributeError(f"module 'covpr_sim' has no attribute {name!r}")
