"""The multi-robot simulator as a Python API: ``from covpr_sim import Simulator`` (docs/simulator.md).

Modules: :mod:`.simulator` (Simulator, Observation, StepResult), :mod:`.scene` (what ``scene=`` accepts),
:mod:`.motion` (collision-checked moves and geodesic paths on the free-space grid).
"""

from .simulator import ACTIONS, Observation, Robot, Simulator, SimulatorError, StepResult

__all__ = ["ACTIONS", "Observation", "Robot", "Simulator", "SimulatorError", "StepResult"]
