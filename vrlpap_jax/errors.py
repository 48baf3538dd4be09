"""Errors for bad input. The CLI prints their message without a traceback and exits non-zero."""


class VrlpapError(Exception):
    """Bad input from a user: the message names the file, the field and the expected form."""


class CalibrationError(VrlpapError):
    """A calibration file or camera model that cannot be used."""


class DemoFormatError(VrlpapError):
    """A demonstration directory that does not follow the on-disk demo format."""


class ConfigError(VrlpapError):
    """A config file or a command-line override that cannot be applied."""
