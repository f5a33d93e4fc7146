"""quieten: temporal denoiser for ray-traced EXR sequences, on any OpenCL device.

The Python API (docs/api.md): ``denoise`` (files, as ``quieten denoise``), ``Denoiser``
(frames held in memory), ``recognise`` (a shot's layout) and the error classes. The first use
of ``denoise`` or ``Denoiser`` loads them (quieten.api, quieten.arrays), so ``import quieten``
loads no OpenCL binding.
"""
import importlib

from quieten.errors import BadInputError, DeviceError, OutputError, QuietenError
from quieten.version import __version__

# public name -> the module that defines it, imported on first use (PEP 562)
_LAZY = {"denoise": "quieten.api", "DenoiseResult": "quieten.api",
         "Denoiser": "quieten.arrays", "DenoisedFrame": "quieten.arrays"}

__all__ = ["__version__", "denoise", "DenoiseResult", "Denoiser", "DenoisedFrame", "recognise",
           "QuietenError", "BadInputError", "DeviceError", "OutputError"]


def __getattr__(name: str):
    if name == "recognise":  # the module, called: quieten.recognise(path)
        return importlib.import_module("quieten.recognise")
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'quieten' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
