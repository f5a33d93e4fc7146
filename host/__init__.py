"""quieten: temporal denoiser for ray-traced EXR sequences, on any OpenCL device.

The Python API (docs/api.md): ``denoise`` (files, as ``quieten denoise``), ``Denoiser``
(frames held in memory), ``recognise`` (a shot's layout) and the error classes. The first use
of ``denoise`` or ``Denoiser`` loads them (quieten.api, quieten.arrays), so ``import quieten``
loads no OpenCL binding.
"""
import importlib

from quieten.errors import BadInputError, DeviceError, OutputError, QuietenError
from quieten.version import __version__

# public name -> (the module that defines it, its name there), imported on first use (PEP 562)
_LAZY = {"denoise": ("quieten.api", "denoise"), "DenoiseResult": ("quieten.api", "DenoiseResult"),
         "recognise": ("quieten.recognition", "recognise_shot"),
         "Recognised": ("quieten.recognition", "Recognised"),
         "Denoiser": ("quieten.arrays", "Denoiser"),
         "DenoisedFrame": ("quieten.arrays", "DenoisedFrame")}

__all__ = ["__version__", "denoise", "DenoiseResult", "Denoiser", "DenoisedFrame", "recognise",
           "Recognised", "QuietenError", "BadInputError", "DeviceError", "OutputError"]


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'quieten' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
