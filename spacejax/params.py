"""Physical parameters of the planar free-floating space robot (Section 2, Figure 1)."""

from __future__ import annotations

import numpy as np

from ._pytree import check_field, is_concrete, positive_finite, pytree_dataclass, repr_with_units

_UNITS = {"m0": "kg", "m1": "kg", "m2": "kg", "J0": "kg m^2", "J1": "kg m^2", "J2": "kg m^2",
          "l0": "m", "l1": "m", "l2": "m", "a1": "m", "a2": "m"}


@pytree_dataclass
class RobotParams:
    """Base B0 plus two links B1, B2 (Figure 1 of the paper). Every field is a leaf.

    Attributes:
      m0, m1, m2: masses of base, link 1, link 2 [kg].
      J0, J1, J2: moments of inertia about each body's mass centre [kg m^2].
      l0: distance from the base mass centre O0 to joint 1 [m].
      l1, l2: link lengths [m] (l2 does not enter the dynamics; it sets the end point).
      a1, a2: distance from joint i to the mass centre of link i [m], eq. (1).

    Leaves may be arrays with a leading batch axis (e.g. perturbed masses); construction
    checks every element: masses and inertias finite and > 0, lengths finite and > 0,
    0 <= a_i <= l_i.
    """

    m0: object
    m1: object
    m2: object
    J0: object
    J1: object
    J2: object
    l0: object
    l1: object
    l2: object
    a1: object
    a2: object

    def __post_init__(self):
        for name in ("m0", "m1", "m2", "J0", "J1", "J2", "l0", "l1", "l2"):
            positive_finite("RobotParams", name, getattr(self, name))
        for i in (1, 2):
            a, l = getattr(self, f"a{i}"), getattr(self, f"l{i}")
            check_field("RobotParams", f"a{i}", a, "finite and >= 0",
                        lambda x: np.isfinite(x) & (x >= 0))
            if not (is_concrete(a) and is_concrete(l)):
                continue  # traced values (built inside jit): nothing to check here
            la = np.broadcast_to(np.asarray(l, float), np.broadcast_shapes(np.shape(a), np.shape(l)))
            check_field("RobotParams", f"a{i}", a, f"<= l{i} (the mass centre lies on the link)",
                        lambda x: x <= la)

    def __repr__(self):
        return repr_with_units(self, _UNITS)


def paper_robot() -> RobotParams:
    """Section 5's robot: l0 = 1 m, l1 = l2 = 3 m, m0 = 40 kg, m1 = m2 = 3 kg,
    J0 = 40 kg m^2, J1 = J2 = 1 kg m^2.

    The paper never gives the mass-centre offsets a1, a2; we take uniform links,
    a_i = l_i / 2 = 1.5 m (see docs/model.md).
    """
    return RobotParams(m0=40.0, m1=3.0, m2=3.0, J0=40.0, J1=1.0, J2=1.0,
                       l0=1.0, l1=3.0, l2=3.0, a1=1.5, a2=1.5)
