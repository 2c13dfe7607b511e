"""The examples in the docstrings of the three functions a researcher calls first run as written."""

from __future__ import annotations

import doctest

import pytest

from lerobot_class.loss import soft_info_nce
from lerobot_class.pairs import find_positive_pairs
from lerobot_class.retrieval import knn_action_chunk


@pytest.mark.parametrize(
    "func", [find_positive_pairs, soft_info_nce, knn_action_chunk], ids=lambda f: f.__name__
)
def test_docstring_example(func):
    (test,) = doctest.DocTestFinder().find(func, globs={func.__name__: func})
    assert test.examples, f"{func.__name__} has no example"
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    runner.run(test)
    assert runner.summarize(verbose=False).failed == 0
