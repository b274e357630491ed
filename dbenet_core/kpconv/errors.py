"""The error type of the KPConv branch's geometry (subsampling, neighbours, pyramids)."""


class KPConvError(ValueError):
    """Bad input to KPConv geometry: wrong array shape, non-finite points, bad radius or limits."""
