"""spacejax: a differentiable JAX simulator of a free-floating space robot with
joint-actuator gain faults and the adaptive sliding-mode fault-tolerant controller
(SMFTC) of Lei & Chen."""

# Re-exports only: importing spacejax changes no global state (XLA_FLAGS included; the
# command-line tools call spacejax.xla.configure() themselves, see spacejax/xla.py), except
# under ``python -m spacejax.X`` / ``tuning.X``: there Ctrl-C becomes a flag before JAX is
# imported (spacejax/_interrupt.py), so an interrupted start-up exits 130 in one line.
from ._interrupt import _install_if_command_line

_install_if_command_line()
del _install_if_command_line
from .dynamics import (angular_momentum, coriolis_matrix, energy, forward_dynamics,
                       inertia_coefficients, kinetic_energy, mass_matrix)
from .joint import JointModel, base_rate, joint_accelerations, joint_inertia, joint_model
from .params import RobotParams, paper_robot

__version__ = "0.1.0"

__all__ = [
    "RobotParams", "paper_robot",
    "mass_matrix", "coriolis_matrix", "forward_dynamics", "kinetic_energy", "energy",
    "angular_momentum", "inertia_coefficients",
    "JointModel", "joint_model", "joint_inertia", "base_rate", "joint_accelerations",
]

from .controllers import (CTC, DEFAULT_LAM_BOUNDS, DEFAULT_LAM_HAT0, DEFAULT_V0, SMFTC,
                          ControlInfo, HardSignGradientWarning, Observation, RefSample, SMFTCGains, SMFTCState, ctc,
                          paper_gains, smftc, with_initial_state)
from .faults import FaultScenario, fault_gains, no_fault, paper_fault, step_fault
from .reference import SineReference, paper_reference, sine_reference
from .rollout import Metrics, PlantState, Trajectory, initial_state, simulate

__all__ += [
    "SMFTCGains", "paper_gains", "smftc", "ctc", "SMFTC", "CTC", "SMFTCState", "Observation",
    "RefSample", "ControlInfo", "DEFAULT_V0", "DEFAULT_LAM_HAT0", "DEFAULT_LAM_BOUNDS",
    "with_initial_state", "HardSignGradientWarning",
    "FaultScenario", "step_fault", "paper_fault", "no_fault", "fault_gains",
    "SineReference", "sine_reference", "paper_reference",
    "simulate", "initial_state", "PlantState", "Trajectory", "Metrics",
]

from . import xla
from .io import load_gains
from .metrics import STATUS_NAMES, SUCCESS_TOL
from .scenarios import ScenarioDistribution, Scenarios, sample_scenarios

# spacejax.sweep and spacejax.envelope load on first use of their names: imported here,
# ``python -m spacejax.sweep`` would find its module already loaded and run it twice
_LAZY = {"run_sweep": "sweep", "SweepResult": "sweep", "resimulate": "sweep",
         "make_controller": "sweep", "envelope_grid": "envelope", "EnvelopeGrid": "envelope"}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ += [
    "xla", "ScenarioDistribution", "Scenarios", "sample_scenarios", "run_sweep", "SweepResult",
    "resimulate", "make_controller", "envelope_grid", "EnvelopeGrid", "load_gains",
    "SUCCESS_TOL", "STATUS_NAMES",
]
