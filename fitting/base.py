"""What every material model shares, whichever data it fits (see :mod:`fitting.registry`).

The vocabulary is scikit-learn's:

- hyper-parameters are the constructor's keyword arguments (``get_params()`` reads the
  signature); ``max_iter`` caps the iterations, ``tol`` stops them, ``seed`` fixes the
  random choices;
- learnt state ends in an underscore; ``n_iter_`` is the number of iterations run;
- a model that is asked for its state before ``fit`` raises :class:`NotFittedError`;
- ``to_arrays()`` and ``cls.from_arrays(arrays, params)`` store and rebuild a fitted
  model (``params`` as ``get_params()`` gave them);
- ``check_params()`` raises :class:`InvalidParams` (naming the parameter) for values
  ``fit`` would refuse, so a request can be refused before anything runs;
- ``callback(iteration, info)`` runs during ``fit`` and may return True to stop. Where
  the fit was given held-out data (``eval_set``) ``info`` has its error (``eval_ser``,
  ``eval_rms``); where the state is an iterate worth keeping, ``info["snapshot"]`` is a
  zero-argument function returning it as ``to_arrays()`` does, so a caller can stop when
  the held-out error rises and rebuild the best iterate with ``from_arrays``.
"""

from __future__ import annotations

import copy
import inspect
from collections.abc import Callable
from typing import Any

Callback = Callable[[int, dict[str, Any]], "bool | None"]


class NotFittedError(RuntimeError):
    """The model has no learnt state yet (call ``fit`` or ``from_arrays`` first)."""


class InvalidParams(ValueError):
    """A hyper-parameter value the model cannot fit with; ``param`` names it when known."""

    def __init__(self, reason: str, param: str | None = None) -> None:
        super().__init__(reason)
        self.param = param


def param_names(cls: type) -> list[str]:
    """The hyper-parameters of a model class: its constructor's arguments."""
    sig = inspect.signature(cls.__init__)  # type: ignore[misc]
    return [k for k, p in sig.parameters.items()
            if k != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)]


def get_params(model: Any) -> dict[str, Any]:
    """``{name: value}`` of ``model``'s constructor arguments, deep-copied."""
    return {k: copy.deepcopy(getattr(model, k)) for k in param_names(type(model))}
