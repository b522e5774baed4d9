"""Lazy exports for package ``__init__`` files (PEP 562), so that ``import torchhand`` stays cheap.

A package lists which submodule defines each public name; the submodule is imported on first access of the
name. ``import torchhand`` therefore costs little more than ``import torch``, and the command line's
``--help`` imports none of h5py, kornia, matplotlib or pytorch-kinematics.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

__all__ = ["lazy_exports"]


def lazy_exports(package: str, names: dict[str, str]) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for ``package`` whose public ``names`` map to their defining modules.

    A name that maps to its own module path (``"motions": "torchhand.hand.motions"``) exports the module.
    """

    def __getattr__(name: str) -> object:
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        mod = importlib.import_module(module)
        value = mod if module.rsplit(".", 1)[-1] == name and not hasattr(mod, name) else getattr(mod, name)
        globals_of(package)[name] = value  # cache: the next access is a plain attribute
        return value

    def __dir__() -> list[str]:
        return sorted(set(globals_of(package)) | set(names))

    return __getattr__, __dir__


def globals_of(package: str) -> dict:
    """The namespace of the (already imported) module ``package``."""
    import sys

    return vars(sys.modules[package])
