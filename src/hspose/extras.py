"""Optional dependencies: import one, or fail with the ``pip install 'hspose[extra]'`` that brings it.

The extras of ``pyproject.toml``: ``export`` (onnx, onnxruntime, onnxscript), ``detect``
(torchvision, for the COCO Mask R-CNN detector) and ``camera`` (pyrealsense2).
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["MissingExtra", "require"]


class MissingExtra(ImportError):
    """An optional dependency is missing or does not load; the message holds the install command."""


def require(module: str, extra: str, feature: str) -> ModuleType:
    """``import module``, or raise :class:`MissingExtra` naming ``feature`` and the extra to install.

    A package that is installed but fails while loading (for example a torchvision wheel built for
    another torch) is reported the same way, with the underlying error, since the fix is the same
    reinstall.
    """
    package = module.split(".")[0]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        if error.name is None or error.name.split(".")[0] == package:
            raise MissingExtra(f"{feature} needs the Python package {package}, which is not installed; "
                               f"install it with: pip install 'hspose[{extra}]'") from None
        failure = error
    except (ImportError, OSError, RuntimeError) as error:
        failure = error
    raise MissingExtra(f"{feature} needs {package}, which is installed but does not load "
                       f"({type(failure).__name__}: {failure}); install the build made for your torch, from "
                       f"the same wheel index as torch (pip install 'hspose[{extra}]' pins the versions)")
