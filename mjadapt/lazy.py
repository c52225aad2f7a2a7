"""A module imported on first use, so that light commands never pay for it.

``torch`` takes seconds to import; the scenario modules need it only for their analytic
training models, while ``mjadapt list``, ``describe`` and every one-line input error need
the scenarios' tables and, for a model check, their MuJoCo parts. ``torch = lazy.module("torch")``
at the top of such a module keeps the code as written (``torch.tan(...)``) and imports torch
at the first attribute read.

Unlike :class:`importlib.util.LazyLoader` it puts nothing into ``sys.modules``: a library
that checks ``"torch" in sys.modules`` (to decide whether an array might be a tensor)
does not trigger the import. After the first read the module's namespace is copied into
the handle, so later reads are plain attribute lookups.
"""
from __future__ import annotations

import importlib
from typing import Any


class _Module:
    def __init__(self, name: str):
        self.__dict__["_lazy_name"] = name

    def __getattr__(self, attr: str) -> Any:   # only for names not (yet) in the handle
        real = importlib.import_module(self.__dict__["_lazy_name"])
        if "_lazy_loaded" not in self.__dict__:
            self.__dict__.update(vars(real))
            self.__dict__["_lazy_loaded"] = True
        value = getattr(real, attr)            # AttributeError as the module raises it
        self.__dict__[attr] = value
        return value

    def __repr__(self) -> str:
        return f"<lazy module {self.__dict__['_lazy_name']!r}>"


def module(name: str) -> Any:
    """A handle on module ``name`` that imports it at the first attribute read."""
    return _Module(name)
