"""The error type of the KPConv branch's geometry (subsampling, neighbours, pyramids)."""


from dbenet_core.errors import InputError


class KPConvError(InputError):
    """Bad input to KPConv geometry: wrong array shape, non-finite points, bad radius or limits."""
