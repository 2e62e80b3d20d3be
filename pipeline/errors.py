"""I/O, configuration and catalog errors, under the project's single root error.

Every message names the file, config key or frame, shows what arrived and says
what was expected.
"""

from stages.errors import InputError, RelumeError

__all__ = [
    "RelumeError", "InputError", "ConfigError", "ImageFileError", "FieldFormatError",
    "CatalogError", "DeviceError",
]


class ConfigError(RelumeError):
    """A config file is missing, unparsable, or has an unknown/invalid key."""


class ImageFileError(RelumeError):
    """An image file cannot be read or written, or holds the wrong kind of data."""


class FieldFormatError(RelumeError):
    """A reflectance-field store is missing, corrupt, or of an unsupported version."""


class CatalogError(RelumeError):
    """The SQLite catalog is locked, corrupt or of an unknown schema version."""


class DeviceError(RelumeError):
    """A capture device cannot be found or stopped answering."""
