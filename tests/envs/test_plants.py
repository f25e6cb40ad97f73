"""The plant registry (psvrl.envs.plants): every plant module registers a frozen params dataclass and its pure functions."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from psvrl.envs.plants import PLANTS, PlantSpec, get_plant, register_plant


def test_every_plant_module_registers_its_plant():
    assert {"quadruple_tank", "psv"} <= set(PLANTS)
    for name, spec in PLANTS.items():
        assert spec.name == name
        assert dataclasses.is_dataclass(spec.params) and spec.params.__dataclass_params__.frozen
        assert callable(spec.derivatives) and callable(spec.step)
        spec.params()  # the defaults are a valid plant (each params class checks itself)


def test_a_duplicate_plant_name_is_an_error():
    qt = get_plant("quadruple_tank")
    with pytest.raises(KeyError, match="plant 'quadruple_tank' is already registered"):
        register_plant(PlantSpec("quadruple_tank", qt.params, qt.derivatives, qt.step))
    assert get_plant("quadruple_tank") is qt
    with pytest.raises(ValueError, match="plant 'no_such_plant' is not known; registered plants: "):
        get_plant("no_such_plant")


def test_the_quadruple_tank_functions_are_the_registered_ones():
    from psvrl.envs.plants.quadruple_tank import QuadrupleTankParams

    spec = get_plant("quadruple_tank")
    params = QuadrupleTankParams().to_tensordict(batch_size=(3,))
    h, v = torch.full((3, 4), 10.0), torch.full((3, 2), 3.0)
    # one Euler step of the registered functions: h + dt * dh/dt
    torch.testing.assert_close(spec.step(h, v, params, 5.0), h + 5.0 * spec.derivatives(h, v, params))
