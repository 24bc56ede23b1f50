"""RobotParams: validation on construction, pytree behaviour, repr with units."""

from __future__ import annotations

import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from spacejax import RobotParams, forward_dynamics, mass_matrix, paper_robot

POSITIVE = ("m0", "m1", "m2", "J0", "J1", "J2", "l0", "l1", "l2")
OFFSETS = ("a1", "a2")
UNITS = {"m0": "kg", "m1": "kg", "m2": "kg", "J0": "kg m^2", "J1": "kg m^2", "J2": "kg m^2",
         "l0": "m", "l1": "m", "l2": "m", "a1": "m", "a2": "m"}


def valid_kwargs(**changes):
    kw = {f.name: getattr(paper_robot(), f.name) for f in dataclasses.fields(RobotParams)}
    kw.update(changes)
    return kw


def invalid(name, value, rule):
    """Regex for the message: it names the field, the offending value and the rule."""
    return (rf"^RobotParams\.{name} = {re.escape(repr(float(value)))} is invalid: "
            rf"must be {re.escape(rule)}$")


# ----------------------------------------------------------------- scalar error paths

@pytest.mark.parametrize("value", [0.0, -1.5, math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", POSITIVE)
def test_positive_fields_reject_non_positive_and_non_finite(name, value):
    with pytest.raises(ValueError, match=invalid(name, value, "finite and > 0")):
        RobotParams(**valid_kwargs(**{name: value}))


@pytest.mark.parametrize("value", [-1e-9, -2.0, math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("name", OFFSETS)
def test_offsets_reject_negative_and_non_finite(name, value):
    with pytest.raises(ValueError, match=invalid(name, value, "finite and >= 0")):
        RobotParams(**valid_kwargs(**{name: value}))


@pytest.mark.parametrize("i", [1, 2])
def test_offset_longer_than_link_rejected(i):
    value = 3.0 + 1e-9  # l_i = 3 m for the paper's robot
    rule = f"<= l{i} (the mass centre lies on the link)"
    with pytest.raises(ValueError, match=invalid(f"a{i}", value, rule)):
        RobotParams(**valid_kwargs(**{f"a{i}": value}))


@pytest.mark.parametrize("i", [1, 2])
def test_offset_checked_against_its_own_link(i):
    """a_i is compared with l_i, not with the other link's length."""
    other = 3 - i
    kw = valid_kwargs(**{f"l{i}": 1.0, f"l{other}": 5.0, f"a{i}": 2.0, f"a{other}": 0.5})
    with pytest.raises(ValueError, match=rf"^RobotParams\.a{i} = 2\.0 .*<= l{i} "):
        RobotParams(**kw)


@pytest.mark.parametrize("i", [1, 2])
def test_offset_boundaries_accepted(i):
    """a_i = 0 and a_i = l_i are admissible (point mass at the joint / at the tip)."""
    for a in (0.0, 3.0):
        r = RobotParams(**valid_kwargs(**{f"a{i}": a}))
        assert float(getattr(r, f"a{i}")) == a
        assert np.all(np.linalg.eigvalsh(np.asarray(mass_matrix(r, jnp.zeros(3)))) > 0), a


@pytest.mark.parametrize("value", ["abc", 1j, [1.0, "x"], {}, object()])
@pytest.mark.parametrize("name", POSITIVE + OFFSETS)
def test_non_numeric_rejected(name, value):
    pattern = rf"^RobotParams\.{name} must be a real number or array, got {re.escape(repr(value))}$"
    with pytest.raises(ValueError, match=pattern):
        RobotParams(**valid_kwargs(**{name: value}))


@pytest.mark.parametrize("name", POSITIVE + OFFSETS)
def test_none_rejected_naming_the_field(name):
    # None becomes nan under np.asarray(..., float), so it is rejected (as non-finite)
    with pytest.raises(ValueError, match=rf"^RobotParams\.{name} "):
        RobotParams(**valid_kwargs(**{name: None}))


def test_all_fields_required():
    kw = valid_kwargs()
    del kw["J1"]
    with pytest.raises(TypeError, match="J1"):
        RobotParams(**kw)


# ---------------------------------------------------------------- batched leaves

@pytest.mark.parametrize("name", POSITIVE)
def test_batched_positive_field_checked_elementwise(name):
    good = np.array([1.0, 2.0, 3.0, 4.0])
    RobotParams(**valid_kwargs(**{name: good, "a1": 0.5, "a2": 0.5}))  # fine
    bad = good.copy()
    bad[2] = -7.0
    with pytest.raises(ValueError, match=invalid(name, -7.0, "finite and > 0")):
        RobotParams(**valid_kwargs(**{name: bad, "a1": 0.5, "a2": 0.5}))
    bad[2] = np.nan
    with pytest.raises(ValueError, match=invalid(name, np.nan, "finite and > 0")):
        RobotParams(**valid_kwargs(**{name: bad, "a1": 0.5, "a2": 0.5}))


def test_batched_jax_array_checked_elementwise():
    with pytest.raises(ValueError, match=invalid("m1", 0.0, "finite and > 0")):
        RobotParams(**valid_kwargs(m1=jnp.array([[3.0, 3.0], [3.0, 0.0]])))


@pytest.mark.parametrize("i", [1, 2])
def test_batched_offsets_checked_elementwise_against_batched_lengths(i):
    l = np.array([1.0, 2.0, 3.0])
    RobotParams(**valid_kwargs(**{f"l{i}": l, f"a{i}": np.array([0.0, 2.0, 1.5])}))  # fine
    # a_i <= l_i per element: 1.5 <= 3 would pass against max(l), fails against l[0] = 1
    with pytest.raises(ValueError, match=invalid(f"a{i}", 1.5, f"<= l{i} (the mass centre "
                                                                 "lies on the link)")):
        RobotParams(**valid_kwargs(**{f"l{i}": l, f"a{i}": np.array([1.5, 0.5, 0.5])}))
    # a scalar offset against batched lengths (broadcast)
    with pytest.raises(ValueError, match=invalid(f"a{i}", 2.5, f"<= l{i} (the mass centre "
                                                                 "lies on the link)")):
        RobotParams(**valid_kwargs(**{f"l{i}": l, f"a{i}": 2.5}))
    with pytest.raises(ValueError, match=invalid(f"a{i}", -0.5, "finite and >= 0")):
        RobotParams(**valid_kwargs(**{f"l{i}": l, f"a{i}": np.array([0.5, -0.5, 0.5])}))


# --------------------------------------------------- pytree operations do not validate

def test_tree_map_to_placeholders_does_not_raise():
    robot = paper_robot()
    zeros = jax.tree_util.tree_map(lambda x: 0, robot)
    assert isinstance(zeros, RobotParams)
    assert all(v == 0 for v in jax.tree_util.tree_leaves(zeros))
    nones = jax.tree_util.tree_map(lambda x: None, robot)  # None is an empty subtree
    assert isinstance(nones, RobotParams) and nones.m0 is None
    neg = jax.tree_util.tree_map(lambda x: -x, robot)
    assert float(neg.m0) == -40.0
    assert len(jax.tree_util.tree_leaves(robot)) == 11
    # but building one by hand still validates
    with pytest.raises(ValueError, match=r"^RobotParams\.m0 = 0\.0"):
        dataclasses.replace(robot, m0=0.0)


def test_vmap_with_in_axes_from_the_pytree_does_not_raise():
    robot = paper_robot()
    masses = np.array([30.0, 40.0, 50.0])
    batched = dataclasses.replace(robot, m0=masses)
    in_axes = jax.tree_util.tree_map_with_path(
        lambda path, _: 0 if path[0].name == "m0" else None, robot)
    assert isinstance(in_axes, RobotParams) and in_axes.m0 == 0 and in_axes.m1 is None
    q, qd, tau = jnp.array([0.1, 0.2, 0.3]), jnp.array([0.3, -0.2, 0.1]), jnp.array([1.0, 2.0])
    out = jax.vmap(forward_dynamics, in_axes=(in_axes, None, None, None))(batched, q, qd, tau)
    loop = [forward_dynamics(dataclasses.replace(robot, m0=m), q, qd, tau) for m in masses]
    np.testing.assert_allclose(out, np.stack(loop), rtol=1e-13)
    # in_axes=0 over a fully batched robot, and grad w.r.t. the robot (cotangent pytree)
    full = jax.tree_util.tree_map(lambda x: np.full(3, x), batched)
    full = dataclasses.replace(full, m0=masses)
    np.testing.assert_allclose(jax.vmap(forward_dynamics, in_axes=(0, None, None, None))(
        full, q, qd, tau), out, rtol=1e-13)
    g = jax.grad(lambda r: forward_dynamics(r, q, qd, tau)[1])(robot)
    assert isinstance(g, RobotParams) and np.isfinite(float(g.m0))


def test_construction_inside_jit_skips_checks_on_tracers():
    def build(m0):
        return forward_dynamics(dataclasses.replace(paper_robot(), m0=m0), jnp.zeros(3),
                                jnp.zeros(3), jnp.array([1.0, 0.0]))

    np.testing.assert_allclose(jax.jit(build)(40.0), build(40.0), rtol=1e-13)


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper_robot().m0 = 1.0


# --------------------------------------------------------------------------- repr

def test_repr_shows_units():
    text = repr(paper_robot())
    assert text.startswith("RobotParams(") and text.endswith(")")
    expected = {"m0": "40", "m1": "3", "m2": "3", "J0": "40", "J1": "1", "J2": "1",
                "l0": "1", "l1": "3", "l2": "3", "a1": "1.5", "a2": "1.5"}
    for name, value in expected.items():
        assert re.search(rf"\b{name}={re.escape(value)} {re.escape(UNITS[name])}(,|\))", text), \
            (name, text)


def test_repr_of_batched_and_placeholder_params():
    batched = dataclasses.replace(paper_robot(), m1=np.array([1.0, 2.5]),
                                  J0=np.linspace(1.0, 2.0, 10))
    text = repr(batched)
    assert "m1=[1, 2.5] kg" in text
    assert "J0=array(10,) kg m^2" in text  # large leaves show their shape
    assert "m0=0 kg" in repr(jax.tree_util.tree_map(lambda x: 0, paper_robot()))
    assert "nan" in repr(jax.tree_util.tree_map(lambda x: math.nan, paper_robot()))
