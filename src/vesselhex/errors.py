"""User-facing errors: the CLI prints these as one line and exits non-zero (no traceback)."""


class VesselhexError(Exception):
    """A problem with the user's input or options (bad file, invalid skeleton, unsupported option)."""


class InputError(VesselhexError):
    """An input file is missing, unreadable, garbled, or describes an invalid geometry."""


class OptionError(VesselhexError):
    """An unsupported or inconsistent option."""


class MeshingError(VesselhexError):
    """The geometry could not be meshed (e.g. projection failed, invalid block)."""
