"""The examples in the pure modules' docstrings are run (they are the hand-computed reference of each function)."""

import doctest
import importlib

import pytest

PURE = ["selection", "schedule", "mining", "correction", "review", "mutual", "refine", "noise_report", "class_rates", "ignore_band", "missing"]


@pytest.mark.parametrize("name", PURE)
def test_docstring_examples(name):
    res = doctest.testmod(importlib.import_module(f"yolov5_coteach.{name}"), optionflags=doctest.NORMALIZE_WHITESPACE)
    assert res.attempted > 0 and res.failed == 0
