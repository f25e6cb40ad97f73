"""psvrl.registry: the one registry class (tasks, plants): lazy loading, duplicates refused, unknown names named."""

from __future__ import annotations

import pytest

from psvrl.registry import Registry


def test_a_registry_loads_its_modules_once_on_first_lookup_and_refuses_a_duplicate():
    calls = []
    reg: Registry[int] = Registry("widget", loader=lambda: calls.append(1) or reg.register("a", 1))
    assert calls == []  # nothing is loaded before the first lookup
    assert dict(reg) == {"a": 1} and len(reg) == 1 and "a" in reg
    assert reg.get_entry("a") == 1 and calls == [1]
    with pytest.raises(KeyError, match="widget 'a' is already registered"):
        reg.register("a", 2)
    assert reg["a"] == 1  # the first entry stays
    with pytest.raises(ValueError, match=r"widget 'b' is not known; registered widgets: \['a'\]"):
        reg.get_entry("b")
