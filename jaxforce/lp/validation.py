"""Validation on the host, before jit: shapes, finiteness, unit normals and signs, each failure
a ``ValueError`` naming the culprit; and the inputs brought to the kernels' form
(:class:`~jaxforce.lp.types.LPArrays`)."""

from __future__ import annotations

import functools
import numbers
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..contacts import generators_per_contact
from .types import UNIT_TOL, LPArrays

__all__ = [
    "DEVICE_CHECK_MIN_SIZE",
    "Prepared",
    "arrays_to_check_on_device",
    "device_facts",
    "dispatch_facts",
    "facts_on_device",
    "fetch_facts",
    "is_concrete",
    "is_point_contact",
    "prepare",
    "prepare_deferred",
]


class Prepared(NamedTuple):
    """:func:`prepare`'s result.

    Attributes:
      lp: the LPs as the kernels take them, with the batch's rank on every field.
      edges: pyramid edges; soft: whether the contacts are soft fingers (torsion columns).
      batch: the broadcast batch shape; dtype: the solve's floating dtype.
      check_values: runs the value checks (raises as :func:`prepare` would); call it before
        using any output.
    """

    lp: LPArrays
    edges: int
    soft: bool
    batch: tuple
    dtype: np.dtype
    check_values: Callable[[], None]

    @property
    def static(self):
        """The kernels' static arguments, ``dict(edges=..., soft=...)``."""
        return dict(edges=self.edges, soft=self.soft)


def _checked():
    """:attr:`Prepared.check_values` once the checks have run."""


try:  # jax.core.Tracer moved in newer JAX releases
    from jax.core import Tracer as _Tracer
except ImportError:  # pragma: no cover
    from jax._src.core import Tracer as _Tracer


def is_concrete(x):
    return not isinstance(x, _Tracer)


# A call whose inputs live on an accelerator is checked there, all its arrays together: one fused
# reduction, and one transfer of a few scalars back. Checked one by one, each array below the
# size rule was copied to the host and each above it cost a synchronizing reduction: on two H200
# hosts that took 10-17 ms for 131,072 LPs already on the device, against
# 2 ms for their pivots; fused, 4 ms. A call whose accelerator arrays all hold fewer entries than
# this is checked in NumPy, which needs no compilation per shape.
DEVICE_CHECK_MIN_SIZE = 1 << 18


def arrays_to_check_on_device(named):
    """The concrete, non-empty accelerator arrays among ``named`` (name -> array), if one of them
    holds at least :data:`DEVICE_CHECK_MIN_SIZE` entries; else none."""
    on_device = {
        k: v
        for k, v in named.items()
        if isinstance(v, jax.Array)
        and is_concrete(v)
        and v.size
        and any(d.platform != "cpu" for d in v.devices())
    }
    if not on_device or max(v.size for v in on_device.values()) < DEVICE_CHECK_MIN_SIZE:
        return {}
    return on_device


def _fact_layout(names, unit):
    """The ``(name, fact)`` pairs that :func:`facts_on_device` stacks, in its order."""
    norms = ("smallest squared norm", "largest squared norm")
    return tuple(
        (name, fact)
        for name in names
        for fact in ("finite", "min") + (norms if name in unit else ())
    )


@functools.partial(jax.jit, static_argnames="unit")
def facts_on_device(arrays, unit):
    """:func:`_fact_layout`'s facts of ``arrays`` (name -> array) as one vector: per array whether
    all entries are finite (1 or 0) and its smallest entry, and for the names in ``unit`` the
    smallest and largest squared norm over the last axis. One vector, so that fetching it is one
    transfer (a tree of scalars was one transfer each, 17 on the benchmark's calls)."""

    def facts(name, a):
        out = [jnp.all(jnp.isfinite(a)), jnp.min(a)]
        if name in unit:
            squared = jnp.sum(a * a, axis=-1)
            out += [jnp.min(squared), jnp.max(squared)]
        return out

    values = [v for name in sorted(arrays) for v in facts(name, arrays[name])]
    # the widest dtype among them: a float32 or float64 entry, and 0 or 1, convert exactly
    dtype = jnp.result_type(*(v.dtype for v in values), jnp.float32)
    return jnp.stack([v.astype(dtype) for v in values])


def dispatch_facts(named, unit=("normals",)):
    """:func:`facts_on_device` of :func:`arrays_to_check_on_device`'s arrays, dispatched but not
    fetched: ``(layout, vector)`` for :func:`fetch_facts`, or ``None`` where none are checked
    there."""
    arrays = arrays_to_check_on_device(named)
    if not arrays:
        return None
    unit = tuple(k for k in unit if k in arrays)
    return _fact_layout(sorted(arrays), unit), facts_on_device(arrays, unit=unit)


def fetch_facts(pending):
    """:func:`dispatch_facts`'s facts on the host: name -> {fact: float} with
    :func:`_fact_layout`'s facts ("finite" is 1.0 or 0.0); ``{}`` for ``None``."""
    if pending is None:
        return {}
    layout, vector = pending
    facts = {}
    for (name, fact), value in zip(layout, np.asarray(jax.device_get(vector)).tolist()):
        facts.setdefault(name, {})[fact] = value
    return facts


def device_facts(named, unit=("normals",)):
    """:func:`dispatch_facts`, fetched (:func:`fetch_facts`)."""
    return fetch_facts(dispatch_facts(named, unit))


def _check_finite(name, value, facts=None):
    """A concrete array with a NaN or inf raises, naming the first. ``facts``: those of
    :func:`device_facts`, used where they hold ``name``; otherwise the check runs in NumPy."""
    if not is_concrete(value):
        return
    fact = (facts or {}).get(name)
    ok = bool(fact["finite"]) if fact else bool(np.all(np.isfinite(value)))
    if not ok:
        arr = np.asarray(value)
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValueError(
            f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})"
        )


def _check_unit(name, vectors, facts=None):
    """Concrete vectors ``(..., 3)`` whose norm is off 1 by more than ``UNIT_TOL`` raise, naming
    the first. Compared as squared norms against the squared bounds (the same test, monotone in
    the norm, without a square root per vector: 4x faster on 1M LPs' normals)."""
    if not is_concrete(vectors) or np.size(vectors) == 0:
        return
    low, high = (1.0 - UNIT_TOL) ** 2, (1.0 + UNIT_TOL) ** 2
    fact = (facts or {}).get(name)
    if fact:
        smallest, largest = fact["smallest squared norm"], fact["largest squared norm"]
    else:
        squared = np.einsum("...i,...i->...", *(np.asarray(vectors),) * 2)
        smallest, largest = squared.min(), squared.max()
    if low <= smallest and largest <= high:
        return
    norms = np.linalg.norm(np.asarray(vectors, dtype=float), axis=-1)  # the exact test, to name one
    bad = np.argwhere(np.abs(norms - 1.0) > UNIT_TOL)
    if not len(bad):  # within the bounds but for the squares' rounding
        return
    bad = bad[0]
    raise ValueError(
        f"{name} must be unit vectors; {name}{tuple(int(i) for i in bad)} has norm "
        f"{norms[tuple(bad)]:.6g}"
    )


def _as_per_contact(name, value, C):
    """Scalar or ``(..., C)`` per-contact parameter -> array with a trailing contact axis."""
    arr = value if isinstance(value, jax.Array) else np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.shape[-1] not in (1, C):
        raise ValueError(f"{name} must be a scalar or (..., C={C}); got shape {arr.shape}")
    return arr


def _check_sign(name, arr, *, positive, facts=None):
    """A per-contact parameter with a NaN or inf, or whose smallest entry is <= 0 (``positive``)
    or < 0, raises."""
    _check_finite(name, arr, facts)
    if is_concrete(arr) and np.size(arr):
        fact = (facts or {}).get(name)
        smallest = fact["min"] if fact else float(np.min(arr))
        if positive and smallest <= 0:
            raise ValueError(f"{name} must be > 0; got min {smallest:.6g}")
        if not positive and smallest < 0:
            raise ValueError(f"{name} must be >= 0; got min {smallest:.6g}")


def is_point_contact(torsion):
    return torsion is None or (isinstance(torsion, numbers.Real) and float(torsion) == 0.0)


def prepare(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype):
    """Validate on the host and bring every argument to (batch..., per-problem...) form."""
    prepared = prepare_deferred(
        points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype
    )
    prepared.check_values()
    return prepared._replace(check_values=_checked)


def prepare_deferred(points, normals, wrench, mu, fmax, edges, torsion, s_max, limits, dtype):
    """:func:`prepare`'s outputs, its shape checks done, and a function that runs its value checks
    (NaN or inf, unit normals, signs), raising as :func:`prepare` would. For a large call on an
    accelerator the checks' one reduction is dispatched here, before the solve, and fetched when the
    function is called: called after the solve is dispatched, the fetch waits only for that
    reduction, and the device runs on instead of idling through the host's round trip (an H100's
    trace of 1,048,576 LPs: 3.0 ms idle after the facts' transfer, before the
    casts). Call it before using any output."""
    if dtype is None:
        dtype = np.float64
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype must be float32 or float64; got {dtype}")
    if not isinstance(edges, numbers.Integral) or isinstance(edges, bool) or edges < 3:
        raise ValueError(f"edges must be an integer >= 3; got {edges!r}")
    edges = int(edges)
    if not isinstance(s_max, numbers.Real) or not np.isfinite(s_max) or s_max <= 0:
        raise ValueError(f"s_max must be a finite number > 0; got {s_max!r}")

    def as_array(value):
        return value if isinstance(value, jax.Array) else np.asarray(value, dtype=float)

    soft = not is_point_contact(torsion)
    if limits is not None and (not isinstance(limits, (tuple, list)) or len(limits) != 2):
        raise ValueError("limits must be a pair (H, h) or None")
    named = dict(points=points, normals=normals, wrench=wrench, mu=mu, fmax=fmax)
    if soft:
        named["torsion"] = torsion
    if limits is not None:
        named["limits H"], named["limits h"] = limits
    named = {k: as_array(v) for k, v in named.items()}
    pending = dispatch_facts(
        named
    )  # every accelerator array's checks in one reduction and transfer

    points, normals, wrench = named["points"], named["normals"], named["wrench"]
    if points.ndim < 2 or points.shape[-1] != 3 or points.shape[-2] < 1:
        raise ValueError(f"points must be (..., C, 3) with C >= 1; got shape {points.shape}")
    C = points.shape[-2]
    if normals.ndim < 2 or normals.shape[-2:] != (C, 3):
        raise ValueError(f"normals must be (..., C={C}, 3) like points; got shape {normals.shape}")
    if wrench.ndim < 1 or wrench.shape[-1] != 6:
        raise ValueError(f"wrench must be (..., 6) [force; torque]; got shape {wrench.shape}")
    signs = {"mu": True, "fmax": True, "torsion": False}  # name -> must be > 0 (else >= 0)
    per_contact = {name: _as_per_contact(name, named[name], C) for name in signs if name in named}
    mu, fmax = per_contact["mu"], per_contact["fmax"]
    torsion = per_contact["torsion"] if soft else np.zeros((1,))
    K = generators_per_contact(edges, soft)
    if limits is None:
        H = np.zeros((0, C * K))
        h = np.zeros((0,))
    else:
        H, h = named["limits H"], named["limits h"]
        if H.ndim < 2 or H.shape[-1] != C * K:
            raise ValueError(f"limits H must be (..., m, C*K={C * K}); got shape {H.shape}")
        if h.ndim < 1 or h.shape[-1] != H.shape[-2]:
            raise ValueError(f"limits h must be (..., m={H.shape[-2]}); got shape {h.shape}")

    def check_values():
        facts = fetch_facts(pending)
        for name in ("points", "normals", "wrench"):
            _check_finite(name, named[name], facts)
        _check_unit("normals", normals, facts)
        for name, array in per_contact.items():
            _check_sign(name, array, positive=signs[name], facts=facts)
        if limits is not None:
            _check_finite("limits H", H, facts)
            _check_finite("limits h", h, facts)
            smallest_h = (
                facts["limits h"]["min"]
                if "limits h" in facts
                else (float(np.min(np.asarray(h))) if is_concrete(h) and np.size(h) else 0.0)
            )
            if smallest_h < 0:
                raise ValueError("limits h must be >= 0, so that lam = 0 (no load) stays feasible")

    core = {
        "points": 2,
        "normals": 2,
        "wrench": 1,
        "mu": 1,
        "fmax": 1,
        "torsion": 1,
        "H": 2,
        "h": 1,
    }
    arrays = {
        "points": points,
        "normals": normals,
        "wrench": wrench,
        "mu": mu,
        "fmax": fmax,
        "torsion": torsion,
        "H": H,
        "h": h,
    }
    leads = {k: arrays[k].shape[: arrays[k].ndim - core[k]] for k in arrays}
    try:
        batch = np.broadcast_shapes(*leads.values())
    except ValueError:
        raise ValueError(
            "leading (batch) axes do not broadcast: "
            + ", ".join(f"{k} {v}" for k, v in leads.items())
        ) from None
    n_lead = len(batch)
    shapes = []  # per array: its shape with the batch's rank, and that with C contacts per contact
    for k, a in arrays.items():
        lead = leads[k]
        shape = (1,) * (n_lead - len(lead)) + tuple(lead) + tuple(a.shape[a.ndim - core[k] :])
        shapes.append((shape, shape[:-1] + (C,) if k in ("mu", "fmax", "torsion") else shape))
    values = [a if isinstance(a, jax.Array) else np.asarray(a, dtype) for a in arrays.values()]
    if (
        pending is not None
    ):  # a large call on an accelerator: its casts, reshapes and broadcasts as one program
        out = list(_cast_and_shape(values, shapes=tuple(shapes), dtype=dtype))
    else:  # one small op each, compiled once per shape and shared across calls
        out = [
            jnp.broadcast_to(jnp.reshape(jnp.asarray(a, dtype), shape), final)
            for a, (shape, final) in zip(values, shapes)
        ]
    return Prepared(LPArrays(*out), edges, soft, batch, dtype, check_values)


@functools.partial(jax.jit, static_argnames=("shapes", "dtype"))
def _cast_and_shape(arrays, shapes, dtype):
    """``arrays`` cast to ``dtype``, reshaped and broadcast: ``shapes`` holds (reshape, broadcast)
    pairs. One dispatch for what were ~20 eager ops on accelerator inputs."""
    return [
        jnp.broadcast_to(jnp.reshape(jnp.asarray(a, dtype), shape), final)
        for a, (shape, final) in zip(arrays, shapes)
    ]
