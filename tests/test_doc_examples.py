"""The Examples sections of the public docstrings run and give what they say."""

from __future__ import annotations

import doctest
import importlib

import pytest

MODULES = [
    "divergence.ground_truth",
    "divergence.detector",
    "divergence.baseline",
    "control.trajectories",
    "experiments.gap_run",
    "robots.capture",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    result = doctest.testmod(importlib.import_module(name), optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0
