"""Plants: one module each, a frozen params dataclass plus pure batched torch functions, registered by name.

Each plant module (``quadruple_tank.py``, ``psv.py``, ...) ends with one
``register_plant(PlantSpec(...))``; :data:`PLANTS` imports every module of this package on
its first lookup, so a new plant is one new file here and nothing else. A second plant of
the same name raises ``KeyError``. Nothing in this package knows TorchRL (Gymnasium's
``envs/phys2d`` keeps the same split: params plus functions).
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from psvrl.registry import Registry

__all__ = ["PLANTS", "PlantSpec", "get_plant", "register_plant"]


@dataclass(frozen=True)
class PlantSpec:
    """A plant: its parameters and its pure functions (their signatures are the plant's own).

    Attributes:
        name: the registry name.
        params: the frozen parameters dataclass (units in its field comments; defaults cite
            the thesis).
        derivatives: the continuous right-hand side, ``d(state)/dt``.
        step: one sample of the discrete-time plant (the integrator the env uses).
    """

    name: str
    params: type
    derivatives: Callable[..., Any]
    step: Callable[..., Any]


def _import_plant_modules() -> None:
    for module in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{module.name}")


PLANTS: Registry[PlantSpec] = Registry("plant", _import_plant_modules)


def register_plant(spec: PlantSpec) -> None:
    """Add ``spec`` to :data:`PLANTS`; a name already taken raises ``KeyError``."""
    PLANTS.register(spec.name, spec)


def get_plant(name: str) -> PlantSpec:
    return PLANTS.get_entry(name)
