"""Importing a module of ``disk.triton`` outside Triton: its ``triton_python_backend_utils`` stood in
for by a stub for the time of a ``with`` block, and every module imported over the stub dropped
afterwards (so later imports get the real one, or fail as they should)."""

import contextlib
import importlib
import sys
import types


@contextlib.contextmanager
def over_stub(module: str, **stub):
    """``importlib.import_module(module)`` with ``triton_python_backend_utils`` a module holding
    ``stub``'s attributes; yields the imported module."""
    before = set(sys.modules)
    had = sys.modules.get("triton_python_backend_utils")
    fake = types.ModuleType("triton_python_backend_utils")
    fake.__dict__.update(stub)
    sys.modules["triton_python_backend_utils"] = fake
    try:
        yield importlib.import_module(module)
    finally:
        for name in set(sys.modules) - before:  # the modules imported over the stub go with it
            sys.modules.pop(name, None)
        if had is None:
            sys.modules.pop("triton_python_backend_utils", None)
        else:
            sys.modules["triton_python_backend_utils"] = had
        package, _, leaf = module.rpartition(".")
        pkg = sys.modules.get(package)
        if pkg is not None and module not in sys.modules and hasattr(pkg, leaf):
            delattr(pkg, leaf)
