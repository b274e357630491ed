"""The error type of the sparse-convolution engine."""


class SparseTensorError(ValueError):
    """Bad input to the sparse engine: empty or malformed tensors, wrong channels, stride mismatch."""
