"""Input checks shared by the losses: hyper-parameters at construction, batches at each call.

Every loss refuses a non-finite hyper-parameter (or one outside its range) in its constructor
with a ``ValueError`` naming the argument and the value, and, unless it was built with
``check_finite=False`` (or its ``check_finite`` attribute was set to ``False``), refuses a batch
whose floating-point entries are not finite::

    DOILoss: batch key ('next', 'observation') has 3 non-finite rows of 512 (NaN/inf)

The batch check costs one ``isfinite`` per key the loss reads and one device synchronisation per
call; a tuned loop whose data is known to be clean can switch it off (docs/algorithm.md,
"Loss API").
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

__all__ = [
    "CachedKeys",
    "check_finite_batch",
    "finite_float",
    "per_skill_values",
    "positive_int",
    "warn_epsilon_beyond_batch",
]


def _is_number(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def finite_float(
    who: str,
    name: str,
    value,
    *,
    low: float | None = None,
    high: float | None = None,
    high_open: bool = False,
) -> float:
    """``float(value)`` if it is a finite real in ``[low, high]`` (``[low, high)`` with
    ``high_open``); otherwise a ``ValueError`` naming ``who``, ``name`` and the value."""
    if isinstance(value, torch.Tensor) and value.numel() == 1:
        value = value.item()
    if low is None and high is None:
        what = "a finite number"
    else:
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        what = f"a finite number in [{lo}, {hi}{')' if high_open or high is None else ']'}"
    bad = not _is_number(value) or not math.isfinite(float(value))
    if not bad:
        v = float(value)
        bad = (low is not None and v < low) or (
            high is not None and (v >= high if high_open else v > high)
        )
    if bad:
        raise ValueError(f"{who}: {name} must be {what}, got {value!r}")
    return float(value)


def positive_int(who: str, name: str, value) -> int:
    """``int(value)`` if it is an integer ≥ 1 (an integral float such as ``3.0`` is accepted;
    ``True``/``False`` are not); otherwise a ``ValueError`` naming the argument."""
    ok = _is_number(value) and math.isfinite(float(value)) and float(value) == int(value)
    if not ok or int(value) < 1:
        raise ValueError(f"{who}: {name} must be an integer >= 1, got {value!r}")
    return int(value)


def per_skill_values(
    who: str, name: str, value, num_skills: int, *, low: float, high: float | None = None
) -> torch.Tensor:
    """A float or ``[num_skills]`` values as a ``[num_skills]`` tensor (default dtype), each
    finite and in ``[low, high]``; otherwise a ``ValueError`` naming the argument."""
    try:
        t = torch.as_tensor(value, dtype=torch.get_default_dtype())
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(
            f"{who}: {name} must be a float or [{num_skills}] floats, got {value!r}"
        ) from err
    if t.ndim == 0:
        t = t.expand(num_skills).clone()
    if t.shape != (num_skills,):
        raise ValueError(
            f"{who}: {name} must be a float or have shape [{num_skills}], got {tuple(t.shape)}"
        )
    if not torch.isfinite(t).all():
        raise ValueError(f"{who}: {name} must be finite, got {t.tolist()}")
    if (t < low).any() or (high is not None and (t > high).any()):
        rng = f">= {low:g}" if high is None else f"in [{low:g}, {high:g}]"
        raise ValueError(f"{who}: {name} must lie {rng}, got {t.tolist()}")
    return t


def check_finite_batch(
    who: str,
    tensordict: TensorDictBase,
    keys: Iterable[NestedKey],
    *,
    log_keys: Sequence[NestedKey] = (),
) -> None:
    """Raise a ``ValueError`` naming the first key of ``keys`` with a non-finite row.

    Only floating-point tensors are checked (flags and indices are skipped); keys absent from
    ``tensordict`` are skipped too (each loss reports a missing key with its own context). Keys
    in ``log_keys`` hold log-weights, where ``-inf`` (weight 0) is allowed and only NaN/+inf are
    refused. A row is a leading-dimension slice (``[B, ...]``; a 0-d tensor is one row). All
    keys are read back together (one device synchronisation): first one flag per key (a finite
    batch costs two small operations per key), then, only for a batch that fails, the counts.
    """
    log_keys = {_as_tuple(k) for k in log_keys}
    tensors = []
    for key in keys:
        x = tensordict.get(key, None)
        if not isinstance(x, torch.Tensor) or not x.is_floating_point() or x.numel() == 0:
            continue
        tensors.append((key, x, _as_tuple(key) in log_keys))
    if not tensors:
        return
    # x < inf is False for NaN and +inf and True for -inf (a log-weight of weight 0)
    flags = [
        (x < math.inf).all() if is_log else torch.isfinite(x).all() for _, x, is_log in tensors
    ]
    if bool(torch.stack(flags).all()):
        return
    checked: list[tuple[NestedKey, int, bool]] = []
    counts: list[torch.Tensor] = []
    for key, x, is_log in tensors:
        bad = (torch.isnan(x) | (x == math.inf)) if is_log else ~torch.isfinite(x)
        rows = bad.reshape(x.shape[0], -1).any(-1) if x.ndim else bad.reshape(1)
        counts.append(rows.sum())
        checked.append((key, rows.shape[0], is_log))
    for (key, total, is_log), n in zip(checked, torch.stack(counts).tolist(), strict=True):
        if n:
            what = "NaN/+inf" if is_log else "NaN/inf"
            raise ValueError(
                f"{who}: batch key {key!r} has {n} non-finite rows of {total} ({what})"
            )


def warn_epsilon_beyond_batch(who: str, epsilon: torch.Tensor, batch: int) -> None:
    """Warn (``UserWarning``) when the KL budget ε exceeds ``log(batch)``.

    With η_z self-normalised over N rows, ``p_z = η_z / N`` is a distribution on those rows and
    the entropy part of the estimate, ``mean[η_z log η_z] = KL(p_z ‖ uniform) = log N − H(p_z)``,
    is at most ``log N`` (all weight on one row). A budget above ``log N`` is only reached by a
    skill that has collapsed onto a single row of the batch (or sits where η_Ẽ < 1), far beyond
    what N samples can estimate: the constraint effectively never binds.
    """
    eps = float(epsilon.max())
    if batch >= 1 and eps > math.log(batch):
        warnings.warn(
            f"{who}: epsilon={eps:g} exceeds log(batch size)=log({batch})={math.log(batch):.3f}, "
            "the most a KL estimate over that many rows can reach without collapsing onto one "
            "row; the KL constraint will effectively never bind",
            UserWarning,
            stacklevel=3,
        )


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return (key,) if isinstance(key, str) else tuple(key)


class CachedKeys:
    """TorchRL's key idiom for a loss, written once: ``in_keys`` / ``out_keys`` are computed on
    first use (``_set_in_keys()`` stores ``self._in_keys``; ``_default_out_keys()`` returns the
    list), recomputed when ``set_keys`` remaps a key (TorchRL calls
    ``_forward_value_estimator_keys``), and stored as given when assigned.

    Put it first among the bases: ``class MyLoss(CachedKeys, LossModule)``.
    """

    _in_keys = None
    _out_keys = None

    def _set_in_keys(self) -> None:  # pragma: no cover - every loss defines it
        raise NotImplementedError

    def _default_out_keys(self) -> list[str]:  # pragma: no cover - every loss defines it
        raise NotImplementedError

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._set_in_keys()

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            self._out_keys = self._default_out_keys()
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values
