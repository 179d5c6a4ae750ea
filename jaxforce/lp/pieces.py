"""The core's one way to cut a batch into pieces: padded host pieces, device pieces streamed
to the host, the CPU worker threads, and fetching outputs by name.

Every piece has one shape (the last is padded with copies of its last LP, which solve a real LP:
no degenerate filler), so one compilation serves every batch size.
"""

from __future__ import annotations

import functools
import math
import os
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["CPU_WORKERS", "fetcher", "in_pieces", "map_on_cpu_workers", "padded_pieces"]


def fetcher(out, to_host):
    """``out`` itself, or with ``to_host`` (field names of the NamedTuple ``out``) a function that
    returns those of its
    arrays as NumPy arrays: the batched solvers' contract, so that a caller dispatches the solve,
    does other host work, and only then waits. One ``jax.device_get`` starts every copy to the
    host before it waits on the first: fetched one by one, each array's host-side copy left the
    GPU idle (trace_kernels.py on an H100: 2.1-2.7 ms gaps between the fetches of a 1,048,576-LP
    call)."""
    if to_host is None:
        return out
    return lambda: tuple(
        np.asarray(o) for o in jax.device_get(tuple(getattr(out, k) for k in to_host))
    )


def padded_pieces(indices, size):
    """``(idx, padded)`` for consecutive pieces of ``indices``: ``padded`` has exactly ``size``
    entries, the piece followed by copies of its last index, so every piece has one shape (one
    compilation) and a padded slot solves a real LP (no degenerate filler)."""
    for start in range(0, len(indices), size):
        idx = indices[start : start + size]
        yield idx, np.concatenate([idx, np.full(size - len(idx), idx[-1])])


# Threads that solve CPU pieces at once. One 64-LP piece keeps about 1.2 of 2 cores busy (XLA's
# intra-op parallelism has little to split in it), so pieces run side by side, one per core, plus
# one whose Python side (gathers, dispatch) overlaps the others' arithmetic. Measured on 2 cores,
# 8,192 LPs: 1.0-1.2e4 LP/s with 1 thread, 2.0-2.3e4 with 2, 2.3-2.5e4 with 3, 2.2-2.3e4 with 4.
CPU_WORKERS = (
    len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
) + 1
_POOL = None


def map_on_cpu_workers(fn, items):
    """``fn`` over ``items`` (a list), in order, on ``CPU_WORKERS`` threads: for independent
    jitted CPU calls, which release the GIL. Each worker takes the caller's x64 and default-device
    settings, which JAX keeps per thread. (The fused kernel's XLA lanes gained nothing from it:
    6.0e3 LP/s with two workers, 6.9e3 with one, 8,192 LPs on 2 cores.)"""
    global _POOL
    # the public probe of the x64 setting in force (context managers included)
    x64 = jax.dtypes.canonicalize_dtype(np.float64) == np.float64
    device = getattr(jax.config, "jax_default_device", None)

    def in_worker(item):
        with jax.enable_x64(x64), jax.default_device(device):
            return fn(item)

    if len(items) < 2 or CPU_WORKERS < 2:
        return map(in_worker, items)
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=CPU_WORKERS, thread_name_prefix="jaxforce-cpu")
    return _POOL.map(in_worker, items)


def in_pieces(flat, lead, piece, block, solve_piece, to_host=None):
    """``solve_piece`` (arrays of ``piece`` LPs -> a tuple of per-LP outputs) over a flat batch in
    padded pieces (the last repeats its last LP), the outputs reshaped to the batch ``lead``.
    ``piece``: a multiple of ``block``; ``None``, the whole batch rounded up to a whole block.
    ``solve_piece`` returns a NamedTuple; so does this, its fields the joined outputs.
    ``to_host``: field names; then a function that returns those outputs as NumPy arrays, each
    piece's copies to the host started as soon as the piece is dispatched, so that they run
    while the device solves the pieces after it (the function waits only for the last)."""
    n_lps = math.prod(lead)
    if piece is None:
        piece = -(-max(n_lps, 1) // block) * block
    if piece % block:
        raise ValueError(f"block ({block}) must divide piece ({piece})")
    if to_host is not None:
        return _on_host(flat, lead, piece, solve_piece, to_host)
    parts = _pieces(flat, n_lps, piece, solve_piece)
    return type(parts[0])(*_join_pieces(parts, lead=lead))


def _pieces(flat, n_lps, piece, solve_piece, started=lambda out: out):
    """``solve_piece``'s outputs per piece of ``piece`` LPs, each passed through ``started`` as
    soon as it is dispatched."""
    if n_lps == piece:
        return [started(solve_piece(list(flat)))]
    n_pieces = -(-n_lps // piece)
    flat = tuple(flat)
    if n_lps != n_pieces * piece:
        flat = tuple(_padded_to(flat, n=n_pieces * piece))
    # Each piece's LPs are sliced by a program of its own, dispatched just before the piece, so
    # that pieces come one by one for _on_host (one program cutting every piece at once was no
    # faster: 193 copies for 4,194,304 LPs, busy 2.3 ms on an H100). The start indices are device
    # scalars: as Python ints each was a copy from the host, and the device idled between pieces.
    firsts = _piece_firsts(n_pieces=n_pieces, piece=piece)
    return [started(solve_piece(_piece_of(flat, first, piece=piece))) for first in firsts]


def _on_host(flat, lead, piece, solve_piece, to_host):
    """The outputs ``to_host`` (field names of a piece's outputs) of :func:`in_pieces`, as NumPy
    arrays shaped to the batch ``lead``, returned by a function: each piece's copies to the host
    start as soon as the piece is dispatched, so they run while the device solves the pieces after
    it, and the function only waits for the last. Joined on the device and fetched after, the
    copies waited for the whole batch, and the host's copy out of the transfer's staging buffer
    (~6 GB/s) left the device idle: on an H100, 7-8 ms of a 4,194,304-LP call that solves in
    ~80. The function blocks until the last piece's copies have arrived."""
    n_lps = math.prod(lead)

    def started(out):
        kept = tuple(getattr(out, k) for k in to_host)
        for array in kept:
            array.copy_to_host_async()
        return kept

    parts = _pieces(flat, n_lps, piece, solve_piece, started)

    def fetch():
        host = [np.empty((len(parts) * piece,) + a.shape[1:], a.dtype) for a in parts[0]]
        for i, part in enumerate(parts):  # in order: each piece's copy has likely arrived
            for joined, array in zip(host, part):
                joined[i * piece : (i + 1) * piece] = np.asarray(array)
        return tuple(joined[:n_lps].reshape(lead + joined.shape[1:]) for joined in host)

    return fetch


@functools.partial(jax.jit, static_argnames="n")
def _padded_to(flat, n):
    """The flat arrays padded to ``n`` LPs with copies of their last LP."""
    return [
        jnp.concatenate([a, jnp.broadcast_to(a[-1:], (n - a.shape[0],) + a.shape[1:])])
        for a in flat
    ]


@functools.partial(jax.jit, static_argnames=("n_pieces", "piece"))
def _piece_firsts(n_pieces, piece):
    """Each piece's first LP, as device scalars from one program."""
    return tuple(jnp.int32(k * piece) for k in range(n_pieces))


@functools.partial(jax.jit, static_argnames="piece")
def _piece_of(flat, first, piece):
    """The ``piece`` LPs of the flat arrays from LP ``first`` (a device scalar)."""
    return [jax.lax.dynamic_slice_in_dim(a, first, piece) for a in flat]


@functools.partial(jax.jit, static_argnames="lead")
def _join_pieces(parts, lead):
    """The pieces' outputs (per piece a tuple) joined, cut to the batch and reshaped to ``lead``."""
    n_lps = math.prod(lead)
    return tuple(jnp.concatenate(p)[:n_lps].reshape(lead + p[0].shape[1:]) for p in zip(*parts))
