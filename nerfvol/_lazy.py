"""Re-exports loaded on first use (PEP 562), for packages that must import without jax."""

import importlib


def getattr_for(package: str, namespace: dict, exports: dict[str, str]):
    """A module ``__getattr__`` for ``package``: ``exports`` maps a name to the module that
    defines it; the first access imports it and stores it in ``namespace``."""

    def __getattr__(name):
        if name in exports:
            value = getattr(importlib.import_module(exports[name]), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__
