"""Importing lerobot beside this project's torch (the optional lerobot route: ``make setup EXTRAS=dev,lerobot``).

lerobot 0.4.4 is the newest release for Python 3.11. It asks for torch < 2.11 and torchvision < 0.26, and this
project runs torch 2.13.0 (a CPU build). The set-up route therefore installs lerobot and torchvision 0.28.0 with
``--no-deps``, and beside them the dependencies they need that fit (pyproject's ``lerobot`` extra).

PyPI's torchvision 0.28.0 is built against the CUDA torch. Its compiled operators (``torchvision/_C.so``) link
``libtorch_cuda.so`` and do not load beside the CPU build, and then ``import torchvision`` fails: it registers fake
kernels for ``torchvision::nms`` and ``torchvision::qnms``, which that library would have defined. So
:func:`import_lerobot` defines the two schemas first, only when the compiled operators do not load. Calling them
raises; nothing of lerobot that this project uses (datasets of state and image features, ACT, Diffusion Policy
without pretrained backbones) calls them.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

#: How to install the route (the README's "lerobot" section).
INSTALL_HINT = "make setup EXTRAS=dev,lerobot (installs lerobot 0.4.4 beside the project's torch)"
#: The lerobot release the route installs and the tests run against.
LEROBOT_VERSION = "0.4.4"

_STUB_SCHEMAS = {
    "nms": "nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
    "qnms": "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
}
_stub_library: Any = None


def _compiled_ops_load() -> bool:
    """Whether torchvision's compiled operators load beside this torch (True when there is no torchvision)."""
    import torch

    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.origin is None:
        return True
    library = next(Path(spec.origin).parent.glob("_C*.so"), None)
    if library is None:
        return False
    try:
        torch.ops.load_library(str(library))
    except (OSError, RuntimeError):
        return False
    return True


def prepare_torchvision() -> bool:
    """Define the two operator schemas torchvision needs at import when its compiled ones cannot load.

    Returns True when it defined them (now or earlier). Does nothing once torchvision is imported.
    """
    global _stub_library
    if _stub_library is not None:
        return True
    if "torchvision" in sys.modules or _compiled_ops_load():
        return False
    import torch

    _stub_library = torch.library.Library("torchvision", "DEF")
    for schema in _STUB_SCHEMAS.values():
        _stub_library.define(schema)
    return True


def import_lerobot(module: str = "lerobot") -> ModuleType:
    """Import ``module`` of lerobot (after :func:`prepare_torchvision`); an ImportError says how to install it."""
    if importlib.util.find_spec("lerobot") is None:
        raise ImportError(f"lerobot is not installed: {INSTALL_HINT}")
    prepare_torchvision()
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"lerobot is installed but {module} does not import ({err}): {INSTALL_HINT}") from err
