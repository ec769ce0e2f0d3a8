"""BoundedParameter validation and the scaled DesignSpace (Table 3 of the paper)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from tsopt.params import BoundedParameter, DesignSpace, design_parameters, parameter_values
from tsopt.systems.pendulum import ElasticPendulum

# The unit-box maps are one multiply-add each way on O(1..40) numbers: round trips are exact
# to a few ulps, so 1e-12 (absolute, on [0, 1]) leaves ~4 orders of magnitude of margin.
ROUND_TRIP_ATOL = 1e-12

TABLE3 = {"c": (20.0, 10.0, 40.0), "d": (1.0, 0.1, 10.0), "k": (1.0, -4.0, 4.0)}


# -- BoundedParameter -------------------------------------------------------------------------


@pytest.mark.parametrize("lower, upper", [(2.0, 1.0), (1.0, 1.0)])
def test_bounded_parameter_rejects_empty_interval_and_names_it(lower, upper):
    with pytest.raises(ValueError, match="stiffness") as err:
        BoundedParameter(1.0, lower, upper, name="stiffness")
    assert "lower" in str(err.value)


@pytest.mark.parametrize("value", [-0.5, 3.5])
def test_bounded_parameter_rejects_nominal_outside_bounds_and_names_it(value):
    with pytest.raises(ValueError, match="damper") as err:
        BoundedParameter(value, 0.0, 3.0, name="damper")
    assert "outside" in str(err.value)


def test_bounded_parameter_rejects_unknown_group():
    with pytest.raises(ValueError, match="gain") as err:
        BoundedParameter(1.0, 0.0, 2.0, group="aerodynamic", name="gain")
    assert "aerodynamic" in str(err.value)


@pytest.mark.parametrize("bad", [dict(value=float("nan")), dict(lower=-float("inf"))])
def test_bounded_parameter_rejects_non_finite(bad):
    kwargs = dict(value=1.0, lower=0.0, upper=2.0, name="p")
    kwargs.update(bad)
    with pytest.raises(ValueError, match="'p'"):
        BoundedParameter(**kwargs)


def test_bounded_parameter_accepts_value_on_a_bound_and_stores_float64():
    p = BoundedParameter(0.0, 0.0, 2.0, unit="m", group="control", name="x")
    assert p.value.dtype == torch.float64 and p.nominal.dtype == torch.float64
    assert (p.value.item(), p.lower.item(), p.upper.item()) == (0.0, 0.0, 2.0)
    assert isinstance(p.value, nn.Parameter)
    assert p.group == "control" and p.unit == "m"


def test_pendulum_parameter_errors_name_the_parameter():
    # the pendulum builds its BoundedParameters from numbers or {value, lower, upper}
    with pytest.raises(ValueError, match="'d'"):
        ElasticPendulum(d={"value": 20.0})  # outside Table 3's [0.1, 10]
    with pytest.raises(ValueError, match="'c'"):
        ElasticPendulum(c={"value": 20.0, "lower": 30.0, "upper": 30.0})
    with pytest.raises(ValueError, match="'k'.*unknown key"):
        ElasticPendulum(k={"value": 1.0, "low": -1.0})


# -- DesignSpace: concepts --------------------------------------------------------------------


@pytest.mark.parametrize(
    "concept, free",
    [("controller", ["k"]), ("structural", ["c", "d"]), ("global", ["c", "d", "k"])],
)
def test_concepts_free_exactly_their_parameters(concept, free):
    system = ElasticPendulum()
    # move every value off its nominal first, so that freezing has something to undo
    with torch.no_grad():
        system.c.value.fill_(33.0)
        system.d.value.fill_(5.0)
        system.k.value.fill_(-2.0)
    space = DesignSpace.for_concept(system, concept)
    assert space.names == free
    assert space.dim == len(free)
    assert sorted(space.frozen) == sorted(set("cdk") - set(free))
    for name, p in space.all.items():
        if name in free:
            assert p.value.requires_grad, name
        else:
            assert not p.value.requires_grad, name
            assert p.value.item() == TABLE3[name][0], name  # reset to nominal, exactly


def test_later_space_refreezes_parameters_freed_by_an_earlier_one():
    system = ElasticPendulum()
    DesignSpace.for_concept(system, "global")
    assert all(p.value.requires_grad for p in design_parameters(system).values())
    DesignSpace.for_concept(system, "controller")
    assert system.k.value.requires_grad
    assert not system.c.value.requires_grad and not system.d.value.requires_grad


def test_unknown_concept_raises():
    with pytest.raises(ValueError, match="hybrid"):
        DesignSpace.for_concept(ElasticPendulum(), "hybrid")


def test_unknown_group_raises():
    with pytest.raises(ValueError, match="aerodynamic"):
        DesignSpace(ElasticPendulum(), ["structural", "aerodynamic"])


def test_concept_that_frees_nothing_raises():
    module = nn.Module()
    module.gain = BoundedParameter(0.0, -1.0, 1.0, group="control")
    with pytest.raises(ValueError, match="frees no parameter"):
        DesignSpace.for_concept(module, "structural")


def test_parameter_values_rejects_unknown_override():
    with pytest.raises(KeyError, match="mass"):
        parameter_values(ElasticPendulum(), {"mass": torch.tensor(1.0)})


# -- DesignSpace: Table 3 bounds and scaling --------------------------------------------------


def test_bounds_unit_bounds_scale_and_start_match_table3():
    space = DesignSpace.for_concept(ElasticPendulum(), "global")
    assert space.bounds() == [(10.0, 40.0), (0.1, 10.0), (-4.0, 4.0)]
    assert space.unit_bounds() == [(0.0, 1.0)] * 3
    scale = space.scale()
    assert scale.dtype == np.float64 and scale.shape == (3,)
    np.testing.assert_allclose(scale, [30.0, 9.9, 8.0], rtol=0, atol=1e-14)  # exact up to ulps
    np.testing.assert_allclose(
        space.start(), [10.0 / 30.0, 0.9 / 9.9, 5.0 / 8.0], rtol=0, atol=ROUND_TRIP_ATOL
    )


def test_controller_space_bounds_are_k_only():
    space = DesignSpace.for_concept(ElasticPendulum(), "controller")
    assert space.bounds() == [(-4.0, 4.0)]
    np.testing.assert_array_equal(space.scale(), [8.0])


def test_from_unit_maps_corners_to_bounds():
    space = DesignSpace.for_concept(ElasticPendulum(), "global")
    lo = space.from_unit([0.0, 0.0, 0.0])
    hi = space.from_unit(np.ones(3))
    mid = space.from_unit(torch.tensor([0.5, 0.5, 0.5]))
    for name, (_, lower, upper) in TABLE3.items():
        assert lo[name].item() == pytest.approx(lower, abs=1e-14)
        assert hi[name].item() == pytest.approx(upper, abs=1e-14)
        assert mid[name].item() == pytest.approx(0.5 * (lower + upper), abs=1e-14)
        assert lo[name].dtype == torch.float64 and lo[name].shape == ()


# -- DesignSpace: round trips -----------------------------------------------------------------


@pytest.mark.parametrize("concept", ["controller", "structural", "global"])
def test_round_trip_single_and_batched(concept):
    space = DesignSpace.for_concept(ElasticPendulum(), concept)
    rng = np.random.default_rng(0)
    h = space.dim

    u = rng.uniform(size=h)
    phys = space.from_unit(u)
    assert all(v.shape == () for v in phys.values())
    back = space.to_unit(phys)
    assert back.shape == (h,) and back.dtype == np.float64
    np.testing.assert_allclose(back, u, rtol=0, atol=ROUND_TRIP_ATOL)

    U = rng.uniform(size=(7, h))
    phys = space.from_unit(U)
    assert all(v.shape == (7,) for v in phys.values())
    back = space.to_unit(phys)
    assert back.shape == (7, h)
    np.testing.assert_allclose(back, U, rtol=0, atol=ROUND_TRIP_ATOL)

    # plain floats in, too
    single = space.to_unit({k: v.item() for k, v in space.from_unit(u).items()})
    np.testing.assert_allclose(single, u, rtol=0, atol=ROUND_TRIP_ATOL)


def test_to_unit_of_physical_values():
    space = DesignSpace.for_concept(ElasticPendulum(), "global")
    u = space.to_unit({"c": 25.0, "d": 0.1, "k": 4.0})
    np.testing.assert_allclose(u, [0.5, 0.0, 1.0], rtol=0, atol=ROUND_TRIP_ATOL)


def test_physical_lists_all_parameters_with_frozen_at_nominal():
    system = ElasticPendulum()
    space = DesignSpace.for_concept(system, "controller")
    phys = space.physical([0.25])
    assert set(phys) == {"c", "d", "k"}
    assert all(isinstance(v, float) for v in phys.values())
    assert phys["c"] == 20.0 and phys["d"] == 1.0
    assert phys["k"] == pytest.approx(-2.0, abs=1e-14)  # -4 + 0.25 * 8

    space = DesignSpace.for_concept(system, "structural")
    phys = space.physical(np.array([1.0, 0.0]))
    assert phys == pytest.approx({"c": 40.0, "d": 0.1, "k": 1.0}, abs=1e-14)


@pytest.mark.parametrize("shape", [(2,), (4,), (5, 2), (5, 4)])
def test_from_unit_with_wrong_last_dimension_raises(shape):
    space = DesignSpace.for_concept(ElasticPendulum(), "global")
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        space.from_unit(np.zeros(shape))


def test_load_writes_the_design_into_the_module():
    system = ElasticPendulum()
    space = DesignSpace.for_concept(system, "global")
    space.load([0.0, 1.0, 0.5])
    assert system.c.value.item() == pytest.approx(10.0, abs=1e-14)
    assert system.d.value.item() == pytest.approx(10.0, abs=1e-14)
    assert system.k.value.item() == pytest.approx(0.0, abs=1e-14)
    # the nominal (the optimization start) is not touched
    np.testing.assert_allclose(space.start(), [1 / 3, 0.9 / 9.9, 0.625], rtol=0, atol=ROUND_TRIP_ATOL)


@pytest.mark.parametrize("shapes", [(), ((),), ((), ()), ((1,),), ((), (1,)), ((3,),), ((), (3,), (1,)),
                                    ((3,), (3,), ()), ((2, 3),), ((3,), (2, 3))])
def test_batch_shape_is_torchs_broadcast_of_the_tensors(shapes):
    from tsopt.dynamics.base import batch_shape

    p = {f"v{i}": torch.zeros(s) for i, s in enumerate(shapes)}
    p["not a tensor"] = 2.0  # ignored, as the models' calls filtered them
    assert batch_shape(p) == tuple(torch.broadcast_shapes(*(torch.zeros(s).shape for s in shapes)))


def test_batch_shape_refuses_sizes_that_do_not_broadcast_as_torch_does():
    from tsopt.dynamics.base import batch_shape

    with pytest.raises(RuntimeError):
        batch_shape({"a": torch.zeros(3), "b": torch.zeros(2)})
