"""The error of the models layer."""

from btfrig.core.errors import InputError


class ModelError(InputError):
    """A model that cannot be fitted to the given data, or a model folder that cannot be read."""
