"""User-facing errors: each carries a message that says what is wrong and where; the checks that raise them."""

import math
import sys


class VprError(Exception):
    """Base class of every error the CLI and the service report without a traceback."""


class DatasetError(VprError):
    """A dataset file or folder cannot be read (names the file and, where known, the line/field)."""


class ImageError(VprError):
    """An image cannot be decoded, is too large, or has an unsupported format; `status` is the HTTP code."""

    def __init__(self, message: str, status: int = 400):
        super().__init__(message)
        self.status = status


class VprIndexError(VprError):
    """An index on disk is missing, corrupt or does not match this version of vpr."""


class StorageError(VprIndexError):
    """Writing the index failed (the disk is full, a quota, permissions): names the file; nothing that
    was acknowledged before is lost, and what was half written is removed."""

    @classmethod
    def of(cls, path, exc: OSError) -> "StorageError":
        return cls(f"{path}: cannot write ({exc.strerror or exc}); the index is unchanged")


class ConfigError(VprError):
    """A configuration value or a registry name is invalid."""


def is_int(v, lo: int, hi: int | None = None) -> bool:
    """v is an integer (not a bool) >= lo (and <= hi when given)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= lo and (hi is None or v <= hi)


def is_number(v, lo: float) -> bool:
    """v is a finite number (not a bool) >= lo. An integer of any size is compared exactly, never turned
    into a float (a 401-digit one overflowed math.isfinite), and must be one a float can hold."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    if isinstance(v, int):
        return lo <= v <= sys.float_info.max
    return math.isfinite(v) and v >= lo


def shown(value, limit: int = 60) -> str:
    """repr(value), cut to limit characters (an error message names a value, never pastes a huge one)."""
    try:
        text = repr(value)
    except ValueError:  # an integer past Python's digit limit for str()
        return f"an integer of over {sys.get_int_max_str_digits()} digits"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def require(ok: bool, key: str, value, what: str) -> None:
    """ConfigError `key must be what, got value` unless ok."""
    if not ok:
        raise ConfigError(f"{key} must be {what}, got {shown(value)}")


def int_rule(lo: int, hi: int | None = None):
    """A check_rules rule: an integer >= lo (and <= hi when hi is given: a bound on what it costs)."""
    what = f"an integer >= {lo}" if hi is None else f"an integer from {lo} to {hi}"
    return lambda v: is_int(v, lo) and (hi is None or v <= hi), what


def number_rule(lo: float, hi: float | None = None, open_lo: bool = False, closed_hi: bool = False):
    """A check_rules rule: a number >= lo (> lo with open_lo), < hi when hi is given (<= with closed_hi)."""
    what = f"a number {'>' if open_lo else '>='} {lo}"
    what += f" and {'<=' if closed_hi else '<'} {hi}" if hi is not None else ""
    return (
        lambda v: (
            is_number(v, lo) and (v > lo or not open_lo) and (hi is None or v < hi or (closed_hi and v == hi))
        ),
        what,
    )


def one_of_rule(names) -> tuple:
    """A check_rules rule: one of the strings names."""
    names = tuple(names)
    return lambda v: isinstance(v, str) and v in names, f"one of {{{','.join(names)}}}"


FLAG_RULE = (lambda v: isinstance(v, bool), "true or false")


def check_rules(conf: dict, rules: dict) -> None:
    """ConfigError for the first value that breaks its rule; rules: dotted key -> (test, what it must be)."""
    for key, (ok, what) in rules.items():
        value, parts = conf, key.split(".")
        for i, part in enumerate(parts):
            require(isinstance(value, dict), ".".join(parts[:i]), value, "an object")
            value = value[part]
        require(ok(value), key, value, what)


def require_folder(path, flag: str) -> None:
    """ConfigError unless path is a folder or does not exist yet (flag: the option that named it)."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{path}: exists and is not a folder ({flag} names a folder to write into)")


class BackendError(VprError):
    """The search backend (e.g. a Milvus server) failed or is unreachable; the service answers 503."""
