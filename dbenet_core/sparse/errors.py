"""The error type of the sparse-convolution engine."""


from dbenet_core.errors import InputError


class SparseTensorError(InputError):
    """Bad input to the sparse engine: empty or malformed tensors, wrong channels, stride mismatch."""
