"""Lazy attribute access for package namespaces (keeps ``import bayesrisk`` free of torch)."""
from importlib import import_module


def lazy_exports(package: str, exports: dict):
    """``__getattr__`` and ``__dir__`` for a package whose names live in submodules.

    ``exports`` maps a public name to the module that defines it.
    """

    def __getattr__(name):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        return getattr(import_module(module), name)

    def __dir__():
        return sorted(exports)

    return __getattr__, __dir__
