"""The errors of bad input (a dataset, a space), in a module of its own so that every reader and check can import it."""

from __future__ import annotations


class DatasetError(ValueError):
    """
    A dataset that cannot be trained from: wrong type, wrong shapes, empty, or non-finite; or a file that is not a
    dataset or is damaged (the error names the file).
    """


class SpaceError(ValueError, AssertionError):
    """
    An observation or action space that the algorithm or its policy cannot take. A ValueError naming both sides,
    and an AssertionError too, since SB3 asserts its supported spaces and code written for SB3 catches that.
    """
