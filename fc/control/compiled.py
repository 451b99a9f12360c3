"""Compile a module's pure-Python kernel with numba once per process, when numba is there.

The vector roads (:mod:`fc.control.vector_compiled`, :mod:`fc.control.px4.vector_compiled`)
write each kernel as plain Python over arrays and floats; :class:`LazyKernel` compiles it and
the helpers it calls in place on first use (cached on disk), with the same options as
``sitl/batch.py``'s kernel. ``SITL_BATCH_NUMBA=0`` in the environment turns compilation off.
"""

from __future__ import annotations

import os
import threading
from collections.abc import MutableMapping
from typing import Any


class LazyKernel:
    """The kernel ``kernel`` of a module's ``namespace`` (its ``globals()``), compiled with the
    helpers ``helpers`` (names in the same namespace, replaced there by their compiled
    versions, so the kernel calls them compiled)."""

    def __init__(self, namespace: MutableMapping[str, Any], helpers: tuple[str, ...],
                 kernel: str) -> None:
        self._ns = namespace
        self._helpers = helpers
        self._kernel_name = kernel
        self._kernel: Any = None
        self._lock = threading.Lock()

    def get(self) -> Any:
        """The compiled kernel, or ``None`` without numba (or with ``SITL_BATCH_NUMBA=0``)."""
        if self._kernel is not None:
            return self._kernel
        with self._lock:
            if self._kernel is None:
                if os.environ.get("SITL_BATCH_NUMBA", "1") == "0":
                    return None
                try:
                    import numba  # type: ignore[import-not-found, import-untyped, unused-ignore]
                except ImportError:
                    return None
                jit = numba.njit(nogil=True, cache=True, error_model="numpy")
                for name in self._helpers:
                    self._ns[name] = jit(self._ns[name])
                self._kernel = jit(self._ns[self._kernel_name])
        return self._kernel
