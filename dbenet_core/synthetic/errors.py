"""The exception type of the synthetic-data generator."""


class SyntheticError(ValueError):
    """Invalid input to the synthetic-data generator (options, arrays, paths)."""
