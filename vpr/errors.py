"""User-facing errors: each carries a message that says what is wrong and where."""


class VprError(Exception):
    """Base class of every error the CLI and the service report without a traceback."""


class DatasetError(VprError):
    """A dataset file or folder cannot be read (names the file and, where known, the line/field)."""


class ImageError(VprError):
    """An image cannot be decoded, is too large, or has an unsupported format; `status` is the HTTP code."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


class IndexError_(VprError):
    """An index on disk is missing, corrupt or does not match this version of vpr."""


class ConfigError(VprError):
    """A configuration value or a registry name is invalid."""


class BackendError(VprError):
    """The search backend (e.g. a Milvus server) failed or is unreachable; the service answers 503."""
