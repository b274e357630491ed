"""The exception type of the synthetic-data generator."""


from dbenet_core.errors import InputError


class SyntheticError(InputError):
    """Invalid input to the synthetic-data generator (options, arrays, paths)."""
