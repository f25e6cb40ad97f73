"""psvrl.files: metrics JSON that any parser reads."""

from __future__ import annotations

import json

from psvrl.files import metrics_json


def test_non_finite_numbers_become_null_and_are_listed():
    """Bare ``NaN`` or ``Infinity`` is not JSON (a strict parser refuses the whole file): each becomes
    ``null`` and ``non_finite`` names where it was; finite numbers and the rest are untouched."""
    text = metrics_json({"h1": {"mse": float("nan"), "iae": 2.5}, "rows": [1.0, float("inf")], "name": "pi"})
    data = json.loads(text, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))  # strict: no NaN
    assert data == {
        "h1": {"mse": None, "iae": 2.5},
        "rows": [1.0, None],
        "name": "pi",
        "non_finite": ["h1.mse", "rows[1]"],
    }
    assert "non_finite" not in json.loads(metrics_json({"h1": {"mse": 0.1}}))
