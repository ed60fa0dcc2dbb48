"""Input checks shared by the losses: hyper-parameters at construction, batches at each call.

A bad hyper-parameter raises a ``ValueError`` naming the argument and the value; unless
``check_finite`` is ``False``, a batch with a non-finite floating-point entry in a key the loss
reads is refused (one ``isfinite`` per key, one device synchronisation per call)::

    DOILoss: batch key ('next', 'observation') has 3 non-finite rows of 512 (NaN/inf)
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey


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
    """``int(value)`` if it is an integer ≥ 1 (``3.0`` is, ``True`` is not); else ``ValueError``."""
    ok = _is_number(value) and math.isfinite(float(value)) and float(value) == int(value)
    if not ok or int(value) < 1:
        raise ValueError(f"{who}: {name} must be an integer >= 1, got {value!r}")
    return int(value)


def per_skill_values(
    who: str, name: str, value, num_skills: int, *, low: float, high: float | None = None
) -> torch.Tensor:
    """A float or ``[num_skills]`` values as a ``[num_skills]`` tensor, each finite and in
    ``[low, high]``; otherwise a ``ValueError`` naming the argument."""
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

    Only floating-point tensors present in ``tensordict`` are checked. In ``log_keys``
    (log-weights) ``-inf`` is allowed and only NaN/+inf are refused. A row is a leading-dimension
    slice. One reduction per key and one read-back decide a clean batch: a sum is finite
    unless an entry is NaN/inf (an overflowing sum of finite entries only sends the batch on to
    the exact per-row counts, which find nothing to refuse); the counts are read only then.
    Under ``torch.compile`` the check is one assertion per key in the graph (no read-back):
    a ``RuntimeError`` with the same message, without the counts.
    """
    log_keys = {prefixed((), k) for k in log_keys}
    tensors = []
    for key in keys:
        x = tensordict.get(key, None)
        if not isinstance(x, torch.Tensor) or not x.is_floating_point() or x.numel() == 0:
            continue
        tensors.append((key, x, prefixed((), key) in log_keys))
    if not tensors:
        return
    if torch.compiler.is_compiling():  # no read-back inside a compiled graph: an assert per key
        for key, x, is_log in tensors:
            ok = (x < math.inf).all() if is_log else torch.isfinite(x).all()
            what = "NaN/+inf" if is_log else "NaN/inf"
            torch._assert_async(ok, f"{who}: batch key {key!r} has non-finite rows ({what})")
        return
    # x < inf is False for NaN and +inf and True for -inf (a log-weight of weight 0)
    flags = [
        torch.where((x < math.inf).all(), 0.0, math.nan) if is_log else x.sum()
        for _, x, is_log in tensors
    ]
    if bool(torch.isfinite(torch.stack(flags)).all()):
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
    """Warn (``UserWarning``) when the KL budget ε exceeds ``log(batch)``, the most a KL estimate
    over that many rows reaches (docs/algorithm.md, "Pitfalls")."""
    eps = float(epsilon.max())
    if batch >= 1 and eps > math.log(batch):
        warnings.warn(
            f"{who}: epsilon={eps:g} exceeds log(batch size)=log({batch})={math.log(batch):.3f}, "
            "the most a KL estimate over that many rows can reach without collapsing onto one "
            "row; the KL constraint will effectively never bind",
            UserWarning,
            stacklevel=3,
        )


def prefixed(prefix: NestedKey, key: NestedKey) -> tuple[str, ...]:
    """``key`` under ``prefix`` as a tuple (``prefix=()`` only makes ``key`` a tuple)."""
    head = (prefix,) if isinstance(prefix, str) else tuple(prefix)
    return (*head, *((key,) if isinstance(key, str) else key))


def require(who: str, td: TensorDictBase, key: NestedKey, what: str = "") -> torch.Tensor:
    """``td[key]``, or a ``KeyError`` naming the key, ``what`` it holds and the keys present."""
    value = td.get(key, None)
    if value is None:
        raise KeyError(
            f"{who}: batch is missing key {key!r}{what}; "
            f"present: {sorted(map(str, td.keys(True, True)))}"
        )
    return value


def column(who: str, td: TensorDictBase, key: NestedKey, what: str = "") -> torch.Tensor:
    """``td[key]`` (see :func:`require`), refused unless it is ``[B, 1]``."""
    x = require(who, td, key, what)
    b = td.shape[0]
    if x.shape != (b, 1):
        raise ValueError(f"{who}: {key!r} must have shape [B, 1] = [{b}, 1], got {list(x.shape)}")
    return x


class CachedKeys:
    """TorchRL's key idiom, written once: ``in_keys`` / ``out_keys`` computed on first use
    (``_set_in_keys()`` stores ``self._in_keys``, ``_default_out_keys()`` returns the list),
    recomputed on ``set_keys``, stored as given when assigned; :meth:`_check` applies
    ``check_finite``. Put it first among the bases: ``class MyLoss(CachedKeys, LossModule)``.
    """

    _in_keys = None
    _out_keys = None

    def _check(self, td: TensorDictBase, keys, log_keys: Sequence[NestedKey] = ()) -> None:
        if self.check_finite:
            check_finite_batch(type(self).__name__, td, keys, log_keys=log_keys)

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
