"""I/O, configuration and catalog errors, under the project's single root error.

Every message names the file, config key or frame, shows what arrived and says
what was expected.
"""

import os

from stages.errors import InputError, RelumeError

__all__ = [
    "RelumeError", "InputError", "ConfigError", "ImageFileError", "FieldFormatError",
    "CatalogError", "DeviceError", "GraphError", "StackError", "listed", "display_text",
]

#: Items (bad files, names) one message lists before "... and N more".
MAX_LISTED = 10


class ConfigError(RelumeError):
    """A config file is missing, unparsable, or has an unknown/invalid key."""


class ImageFileError(RelumeError):
    """An image file cannot be read or written, or holds the wrong kind of data."""


class FieldFormatError(RelumeError):
    """A reflectance-field store is missing, corrupt, or of an unsupported version."""


class StackError(RelumeError):
    """A training stack (:mod:`pipeline.trainstack`) is missing, corrupt or of another version."""


class CatalogError(RelumeError):
    """The SQLite catalog is locked, corrupt or of an unknown schema version."""


class DeviceError(RelumeError):
    """A capture device cannot be found or stopped answering."""


def display_text(text: str | bytes | os.PathLike) -> str:
    """``text`` (a path, a message, a metadata string, UTF-8 bytes) as text that any log or
    the catalog can hold: bytes that are not UTF-8 (in a ``str`` carried as lone surrogates,
    as Python decodes file names and OpenImageIO metadata) shown escaped, e.g. ``\\x80``."""
    return os.fsencode(text).decode("utf-8", "backslashreplace")


def listed(items: list[str], sep: str = ", ") -> str:
    """The first :data:`MAX_LISTED` items joined by ``sep``, then "... and N more"."""
    head = sep.join(items[:MAX_LISTED])
    return head + (f" ... and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


class GraphError(RelumeError):
    """A stage selection or a stage's reads do not fit the declared graph (:mod:`pipeline.graph`)."""
