"""Errors users can act on, each with the process exit status the CLI gives it.

The codes are part of the farm interface (listed in ``quieten denoise --help``).
"""
import re

EXIT_OK = 0
EXIT_INTERNAL = 1      # a bug: please report it with the log
EXIT_BAD_INPUT = 2     # bad option, missing/corrupt frame, absent pass, mismatched sizes
EXIT_DEVICE = 3        # no OpenCL device, kernel build or launch failure, out of device memory
EXIT_IO = 4            # cannot write output (permissions, disk full) or read a file that exists
EXIT_INTERRUPTED = 130


class QuietenError(Exception):
    """Base of errors reported as one line, without a traceback."""
    exit_code = EXIT_INTERNAL


class BadInputError(QuietenError):
    exit_code = EXIT_BAD_INPUT


class DeviceError(QuietenError):
    exit_code = EXIT_DEVICE


class OutputError(QuietenError):
    exit_code = EXIT_IO


_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


def printable(text) -> str:
    """``text`` (a path, or a name read from a file) with control characters shown as escapes
    (``\\n``, ``\\x07``): the one helper for every name in a log line or an error message, so
    a name never breaks or forges a line of the log."""
    return _CONTROL.sub(lambda m: repr(m.group())[1:-1], str(text))
