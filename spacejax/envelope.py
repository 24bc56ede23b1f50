"""Fault-tolerance envelopes: success of each controller on a grid of fault parameters,
(lam1, lam2) or (lam, onset), each grid a batch run with :func:`spacejax.sweep.run_sweep`."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from .controllers import SMFTCGains
from .faults import FaultScenario
from .io import to_jsonable
from .params import RobotParams, paper_robot
from .reference import SineReference, paper_reference
from .rollout import PlantState, initial_state
from .scenarios import Scenarios
from .sweep import CONTROLLERS, make_controller, run_sweep

__all__ = ["EnvelopeGrid", "envelope_grid"]


@dataclasses.dataclass
class EnvelopeGrid:
    """Outcome per grid cell: ``results[name]`` is a :class:`SweepResult` of the
    ``len(y) * len(x)`` cells (row-major, y slow); :meth:`grid` reshapes a metric."""

    kind: str
    x: np.ndarray
    y: np.ndarray
    x_name: str
    y_name: str
    results: dict
    info: dict = dataclasses.field(default_factory=dict)

    def grid(self, controller: str, key: str = "success") -> np.ndarray:
        """(len(y), len(x)) array of ``key`` ("success", "status" or a metric, max over
        joints) for ``controller``."""
        r = self.results[controller]
        if key == "success":
            v = r.success
        elif key == "status":
            v = r.status
        else:
            v = r.scalar(key)
        return np.asarray(v).reshape(len(self.y), len(self.x))

    def success_rate(self) -> dict:
        return {name: float(r.success.mean()) for name, r in self.results.items()}

    def to_dict(self) -> dict:
        return {"kind": self.kind, **to_jsonable(self.info), "x_name": self.x_name,
                "y_name": self.y_name,
                "x": [float(v) for v in self.x], "y": [float(v) for v in self.y],
                "success_rate": self.success_rate(),
                "success": {n: self.grid(n).astype(int).tolist() for n in self.results}}


def envelope_grid(kind: str = "lam", x=None, y=None, *, t_fault=(10.0, 15.0), joint: int = 1,
                  ramp: float = 0.0, controllers=CONTROLLERS, gains: SMFTCGains | None = None,
                  reference: SineReference | None = None, nominal: RobotParams | None = None,
                  t_final: float = 30.0, dt: float = 1e-3, chunk_size: int = 256,
                  progress=False, devices=None, dtype=None) -> EnvelopeGrid:
    """Fault-tolerance envelope on a grid, for each controller.

    * ``kind="lam"``: x = lam1, y = lam2 (default linspace(0.1, 1, 10) each); both joints
      fail at ``t_fault`` = (t1, t2) [s] (ramp ``ramp`` s).
    * ``kind="onset"``: x = lam (default linspace(0.1, 1, 10)), y = onset time [s] (default
      linspace(2, t_final - 10, 10)) of a fault on ``joint`` (1 or 2); the other stays healthy.

    The plant is ``nominal`` (default paper_robot()) and so is the controller's model; the
    initial state is on the reference (default paper_reference()) with zero momentum.
    Success per cell: not diverged and RMS error over the last min(5, t_final) s < 1e-2 rad.
    """
    nominal = paper_robot() if nominal is None else nominal
    reference = paper_reference() if reference is None else reference
    if kind == "lam":
        x = np.linspace(0.1, 1.0, 10) if x is None else np.asarray(x, float)
        y = np.linspace(0.1, 1.0, 10) if y is None else np.asarray(y, float)
        X, Y = np.meshgrid(x, y)
        lam = np.stack([X.ravel(), Y.ravel()], axis=1)
        tf = np.broadcast_to(np.asarray(t_fault, float), lam.shape)
        names = ("lam1", "lam2")
        info = {"t_fault": [float(v) for v in np.broadcast_to(np.asarray(t_fault, float), (2,))],
                "ramp": float(ramp)}
    elif kind == "onset":
        if joint not in (1, 2):
            raise ValueError(f"joint = {joint!r} is invalid: must be 1 or 2")
        x = np.linspace(0.1, 1.0, 10) if x is None else np.asarray(x, float)
        y = (np.linspace(2.0, max(2.0, t_final - 10.0), 10) if y is None
             else np.asarray(y, float))
        X, Y = np.meshgrid(x, y)
        lam = np.ones((X.size, 2))
        tf = np.zeros((X.size, 2))
        lam[:, joint - 1] = X.ravel()
        tf[:, joint - 1] = Y.ravel()
        names = (f"lam{joint}", f"t_fault{joint} [s]")
        info = {"joint": int(joint), "ramp": float(ramp)}
    else:
        raise ValueError(f"kind = {kind!r} is invalid: must be 'lam' or 'onset'")
    if x.ndim != 1 or y.ndim != 1 or not x.size or not y.size:
        raise ValueError("x and y must be non-empty 1-D arrays")
    n = lam.shape[0]
    fault = FaultScenario(t_fault=np.array(tf), lam=lam, ramp=np.where(lam < 1, float(ramp), 0.0))
    bcast = lambda t: jax.tree_util.tree_map(
        lambda a: np.broadcast_to(np.asarray(a, float), (n,) + np.shape(a)).copy(), t)
    x0 = initial_state(nominal, reference)
    sc = Scenarios(robot=bcast(nominal), fault=fault, reference=bcast(reference),
                   x0=PlantState(*bcast(tuple(x0))))
    results = {}
    for name in controllers:
        ctrl = make_controller(name, gains if name.startswith("smftc") else None)
        results[name] = run_sweep(sc, ctrl, t_final=t_final, dt=dt, chunk_size=chunk_size,
                                  nominal=nominal, progress=progress, devices=devices, dtype=dtype)
    return EnvelopeGrid(kind=kind, x=x, y=y, x_name=names[0], y_name=names[1], results=results,
                        info=info)
