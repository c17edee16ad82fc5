"""The error every dataset reader and check raises, in a module of its own so that each reader can import it."""

from __future__ import annotations


class DatasetError(ValueError):
    """
    A dataset that cannot be trained from: wrong type, wrong shapes, empty, or non-finite; or a file that is not a
    dataset or is damaged (the error names the file).
    """
