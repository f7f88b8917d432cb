"""Epona's own model code (``shared/reference/epona``, MIT) as an oracle for the equivalence tests.

The reference lives beside the checkout (``<checkout>/../shared/reference/epona``) or where
``DISK_EPONA_REFERENCE`` points; where it is absent the tests that need it skip, naming the reason.
It is imported, never copied: its top-level packages ``models`` and ``utils`` are put on
``sys.path`` for the duration of the import only.

To run on a CPU it needs ``einops`` and ``scipy`` (test dependencies), a stand-in for OpenAI's
``triton`` package (imported by its DC-AE for an RMS-norm kernel that CPU torch never calls), and
its ``.cuda()`` calls made no-ops (:func:`no_cuda`).
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
import types
from pathlib import Path

import pytest
import torch

CHECKOUT = Path(__file__).resolve().parent.parent


def reference_dir() -> Path:
    env = os.environ.get("DISK_EPONA_REFERENCE")
    return Path(env) if env else CHECKOUT.parent / "shared" / "reference" / "epona"


def _stub_triton() -> bool:
    """A ``triton`` package with ``jit`` and ``language.constexpr``, enough to import the DC-AE
    module whose fused kernel only runs on CUDA. True where the stub was installed: the caller
    removes it after the import (torch itself probes for ``triton``, e.g. in ``torch._dynamo``, and
    must not find the stub)."""
    try:
        import triton  # noqa: F401  (a real one: keep it)
        return False
    except ImportError:
        pass
    # torch._dynamo inspects a ``triton`` package when first imported (torch imports it lazily,
    # e.g. for random init on the meta device): import it before the stand-in exists
    import torch._dynamo  # noqa: F401
    triton = types.ModuleType("triton")
    language = types.ModuleType("triton.language")
    triton.jit = lambda fn=None, **kw: fn if fn is not None else (lambda f: f)
    triton.cdiv = lambda a, b: -(-a // b)
    language.constexpr = int
    triton.language = language
    sys.modules["triton"] = triton
    sys.modules["triton.language"] = language
    return True


@contextlib.contextmanager
def no_cuda():
    """``Module.cuda()`` and ``Tensor.cuda()`` return their object unchanged (the reference calls
    them while building masks and RoPE tables)."""
    mod_cuda, ten_cuda = torch.nn.Module.cuda, torch.Tensor.cuda
    torch.nn.Module.cuda = lambda self, *a, **k: self
    torch.Tensor.cuda = lambda self, *a, **k: self
    try:
        yield
    finally:
        torch.nn.Module.cuda, torch.Tensor.cuda = mod_cuda, ten_cuda


def reference(module: str) -> types.ModuleType:
    """The reference module ``module`` (e.g. ``"models.stt"``), or skip the test saying why."""
    root = reference_dir()
    if not (root / "models").is_dir():
        pytest.skip(f"Epona reference not found at {root} (set DISK_EPONA_REFERENCE)")
    for dep in ("einops", "scipy"):
        pytest.importorskip(dep, reason=f"the Epona reference needs {dep}")
    stubbed = _stub_triton()
    # the reference's top-level package names are generic: make sure ours are its own
    for name in list(sys.modules):
        if name.split(".")[0] in ("models", "utils"):
            mod = sys.modules[name]
            if not str(getattr(mod, "__file__", "") or "").startswith(str(root)):
                del sys.modules[name]
    sys.path.insert(0, str(root))
    try:
        with no_cuda():
            return importlib.import_module(module)
    except ImportError as e:
        pytest.skip(f"the Epona reference module {module} does not import here: {e}")
    finally:
        sys.path.remove(str(root))
        if stubbed:  # the imported modules keep their reference; nothing else should see it
            sys.modules.pop("triton", None)
            sys.modules.pop("triton.language", None)
