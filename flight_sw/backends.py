"""The registry of control-law backends: name → the module that implements the law.

Modelled on python-can's ``BACKENDS``: an entry names a module, imported on first use. A backend
module provides the law behind one small protocol (:class:`LawBackend`): ``design(tables, T)`` →
coefficients for a batch of parameter tables, ``initial_state(coeffs)`` → the law state, and
``step(state, inputs, coeffs)`` → ``(state, outputs)``, pure and batched. The in-process evaluator,
the flight-software process and the frequency-domain model all choose the law by this name.

A backend may also have a compiled implementation (:data:`COMPILED`, :func:`get_compiled_backend`)
behind the same protocol, held to its module bit for bit: the flight-software process steps it.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from types import ModuleType
from typing import Any, Protocol, runtime_checkable

from .params import ParamError, ParamTable

#: name → module implementing :class:`LawBackend`
BACKENDS: dict[str, str] = {
    "float64": "flight_sw.law",
    "fixed": "flight_sw.law_fixed",
}

DEFAULT_BACKEND = "float64"

#: name → the compiled implementation of a backend (``module:attribute``, imported on first use): the
#: same protocol and, bit for bit, the same coefficients, outputs and state words as the backend's
#: module, which stays the readable reference. The flight-software process runs it.
COMPILED: dict[str, str] = {
    "fixed": "flight_sw.kernel:FIXED_KERNEL",
}


@runtime_checkable
class LawBackend(Protocol):
    """What a backend module provides (see :mod:`flight_sw.law`, the float64 reference)."""

    def design(self, tables: ParamTable | Sequence[ParamTable], T: float) -> Any:
        """The law's coefficients for one table or a batch of tables at the cycle ``T`` (s)."""

    def initial_state(self, coeffs: Any) -> Any:
        """The law's state at the start of a transient (every filter at rest)."""

    def step(self, state: Any, inputs: Any, coeffs: Any) -> tuple[Any, Any]:
        """One control cycle: (new state, outputs) of ``state`` and ``inputs``; pure."""


def backend_names() -> tuple[str, ...]:
    """The names of the registered law backends."""
    return tuple(BACKENDS)


def check_backend(name: str) -> str:
    """``name`` if it is a registered backend; a :class:`ParamError` naming the choices otherwise."""
    if name not in BACKENDS:
        raise ParamError(f"unknown control-law backend {name!r}; available: {', '.join(BACKENDS)}")
    return name


def get_backend(name: str = DEFAULT_BACKEND) -> ModuleType:
    """The module of backend ``name`` (imported on first use)."""
    return importlib.import_module(BACKENDS[check_backend(name)])


def get_compiled_backend(name: str = DEFAULT_BACKEND) -> Any:
    """The compiled implementation of backend ``name``, loaded (or compiled) and warmed up; the
    backend's module itself when it has none (``float64``: the flight software steps numpy)."""
    check_backend(name)
    if name not in COMPILED:
        return get_backend(name)
    module, attr = COMPILED[name].split(":")
    impl = getattr(importlib.import_module(module), attr)
    impl.warm_up()  # not in the first 10 ms cycle of a run
    return impl
