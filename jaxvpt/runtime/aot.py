"""Executables compiled once, kept on disk: a later process skips tracing too.

JAX's persistent compilation cache (:mod:`jaxvpt.runtime.cache`) spares a new
process the XLA compilation, not the tracing and lowering that compute its key
(seconds for a fit's step: ``experiments/results/bench_e2e.md``).  :func:`compiled` compiles a
function of array pytrees the first time (in this process, or when its file is missing), stores
the serialized executable in the cache directory and later loads it, untraced.
The file name hashes the static structure of the arguments, their shapes and dtypes, all of
jaxvpt's source, the JAX version, the backend and its device count, so a change of any of them
compiles anew.  Without a cache directory (``JAXVPT_CACHE_DIR=off``) the executables are compiled
the same way and kept in memory only.  A serialized executable is code: the files are the
user's alone, in the cache's private directory.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import hashlib
import os
import re
import time
from pathlib import Path
from typing import Callable, Optional

import equinox as eqx
import jax
import jax.monitoring
import jax.numpy as jnp

from . import cache
from .devices import local_copy, place

_SOURCE: str | None = None
_LOADED: dict = {}
_CALLS: dict = {}  # (name, argument treedef) -> _Call


def source_files() -> list:
    """Every module of the jaxvpt package: the stored programs' names hash them all."""
    return sorted(Path(__file__).resolve().parents[1].rglob("*.py"))


def _source_hash() -> str:
    """Hash of jaxvpt's own source (a change of the code exports anew)."""
    global _SOURCE
    if _SOURCE is None:
        root = Path(__file__).resolve().parents[1]
        data = b"".join(p.relative_to(root).as_posix().encode() + p.read_bytes() for p in source_files())
        _SOURCE = hashlib.sha256(data).hexdigest()[:16]
    return _SOURCE


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


def _dynamic(x) -> bool:
    return eqx.is_array(x) or isinstance(x, jax.ShapeDtypeStruct)


def _split(tree):
    """``(arrays, rebuild, structure)``: the array leaves (keys as their raw data;
    ``ShapeDtypeStruct``s stand for arrays), a function that puts arrays of the same
    structure back, and the static rest."""
    tree = jax.tree.map(lambda x: _KeyData(jax.random.key_data(x)) if _is_key(x) else x, tree)
    # Python floats (settings such as a solver's tolerance) become arguments: one program for every value
    tree = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32) if type(x) is float else x, tree)
    is_struct = lambda x: isinstance(x, jax.ShapeDtypeStruct)  # noqa: E731
    dynamic, static = eqx.partition(tree, _dynamic, is_leaf=is_struct)
    leaves, treedef = jax.tree.flatten(dynamic, is_leaf=is_struct)

    def rebuild(arrays):
        t = eqx.combine(jax.tree.unflatten(treedef, arrays), static)
        return jax.tree.map(lambda x: jax.random.wrap_key_data(x.data) if isinstance(x, _KeyData) else x, t,
                            is_leaf=lambda x: isinstance(x, _KeyData))

    return leaves, rebuild, (treedef, static)


class _KeyData(eqx.Module):
    data: jax.Array


def _signature(name: str, leaves, structure) -> str:
    h = hashlib.sha256()
    text = re.sub(r" at 0x[0-9a-f]+", "", repr(structure))  # (function reprs carry addresses)
    for part in (name, text, jax.__version__, _source_hash(), jax.default_backend(), jax.local_device_count()):
        h.update(str(part).encode())
    for x in leaves:
        h.update(f"{x.shape}{x.dtype}".encode())
    return h.hexdigest()[:32]


def compiled(name: str, fn: Callable, args: tuple, out_like, sharding=None):
    """``fn(*args)``, its executable taken from disk when it was compiled before.

    ``fn`` must be a pure function of pytrees whose non-array parts are hashable
    structure (they are fixed in the program); ``out_like``: a pytree with the
    structure, shapes and dtypes of its outputs (so that a stored executable is
    used without tracing ``fn``).  ``sharding``: where the program takes its
    arguments (default: the first device; a program spread over several devices,
    :mod:`jaxvpt.runtime.devices`, takes them replicated on all of them), and they are
    moved there.
    """
    flat, treedef = jax.tree.flatten(args)
    call = _CALLS.get((name, treedef))
    if call is not None and call.matches(flat):
        return call(flat)
    leaves, rebuild, structure = _split(args)
    sig = _signature(name, leaves, structure)
    run = _LOADED.get(sig)
    if run is None:
        run = _load_or_compile(_path(name, sig), fn, rebuild, leaves, len(_leaves_of(out_like)), sharding)
        _LOADED[sig] = run
    _CALLS[(name, treedef)] = _Call(flat, run, out_like)
    return _rebuild_like(out_like, list(run(*leaves)))


def _kind(x) -> int:
    """How :func:`_split` treats a leaf: 0 static, 1 array, 2 PRNG key, 3 Python float."""
    if type(x) is float:
        return 3
    if _dynamic(x):
        return 2 if _is_key(x) else 1
    return 0


class _Call:
    """A later call with arguments of the same structure: the executable's arrays picked
    from the flat leaves directly (the general split and rebuild would cost every call)."""

    def __init__(self, flat, run, out_like):
        self.kinds = tuple(map(_kind, flat))
        self.static = [x for x, k in zip(flat, self.kinds) if k == 0]
        self.specs = self._specs(flat)
        self.run, self.out_like = run, out_like

    def _specs(self, flat):
        return [(x.shape, x.dtype) for x, k in zip(flat, self.kinds) if k in (1, 2)]

    def matches(self, flat) -> bool:
        """Same kinds of leaves, equal static ones, and arrays of the same shapes and dtypes."""
        if tuple(map(_kind, flat)) != self.kinds or self._specs(flat) != self.specs:
            return False
        static = (x for x, k in zip(flat, self.kinds) if k == 0)
        return all(a is b or (type(a) is type(b) and a == b) for a, b in zip(static, self.static))

    def __call__(self, flat):
        conv = (None, lambda x: x, jax.random.key_data, lambda x: jnp.asarray(x, jnp.float32))
        leaves = [conv[k](x) for x, k in zip(flat, self.kinds) if k]
        return _rebuild_like(self.out_like, list(self.run(*leaves)))


def _leaves_of(like):
    is_struct = lambda x: isinstance(x, jax.ShapeDtypeStruct)  # noqa: E731
    return jax.tree.leaves(eqx.filter(like, _dynamic, is_leaf=is_struct), is_leaf=is_struct)


def _rebuild_like(like, arrays):
    """A pytree with the structure of ``like`` (arrays or ``ShapeDtypeStruct``s) from its
    array leaves."""
    is_struct = lambda x: isinstance(x, jax.ShapeDtypeStruct)  # noqa: E731
    dynamic, static = eqx.partition(like, _dynamic, is_leaf=is_struct)
    treedef = jax.tree.structure(dynamic, is_leaf=is_struct)
    return eqx.combine(jax.tree.unflatten(treedef, arrays), static)


def _load(path: Path, leaves, n_out: int, sharding=None):
    from jax.experimental import serialize_executable

    cache.lapack_ready()
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    devices = list(sharding.mesh.devices.flat) if hasattr(sharding, "mesh") else list(sharding.device_set)
    try:
        run = serialize_executable.deserialize_and_load(path.read_bytes(), jax.tree.structure((tuple(leaves), {})),
                                                        jax.tree.structure([0] * n_out), execution_devices=devices)
    except Exception:  # (an executable of another build: compile anew)
        return None
    return _placed(run)


def _placed(run):
    """``run`` with its arguments first moved where its program takes them (an executable
    does not move them itself): a program spread over several devices
    (:mod:`jaxvpt.runtime.devices`) takes them on all, a one-device program on its device."""
    shardings = list(run.input_shardings[0])
    spread = [s for s in shardings if s is not None and len(s.device_set) > 1]
    if spread:
        shardings = [spread[0] if s is None else s for s in shardings]  # (unset: replicated as well)
        return lambda *a: run(*[place(x, s) for x, s in zip(a, shardings)])
    home = next((s for s in shardings if s is not None), None)
    if home is None:
        return run

    def call(*a):  # only the arguments that live on several devices move (outputs of a spread program)
        return run(*[jax.device_put(local_copy(x), home) if len(getattr(x, "sharding", home).device_set) > 1 else x
                     for x in a])

    return call


def _lower(fn, rebuild, leaves, sharding=None):
    """Lowered for inputs placed by ``sharding`` (default: the first device; explicit,
    so that a stored executable runs there in a process with several devices)."""
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    flat = jax.jit(lambda *a: _split(fn(*rebuild(list(a))))[0])
    return flat.lower(*[jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding) for x in leaves])


def _store(path: Path, run) -> None:
    from jax.experimental import serialize_executable

    blob, _, _ = serialize_executable.serialize(run)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(blob)
    os.replace(tmp, path)


_HITS: list = []


def _count_hits(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _HITS.append(1)


jax.monitoring.register_event_listener(_count_hits)


@contextlib.contextmanager
def _fresh_compiles():
    """Compile without JAX's persistent cache: an executable JAX loaded from its
    cache serializes into a file that fails when run ("Function ... not found"
    on the CPU), so these programs are neither written to it nor stored from a
    hit (yields a callable that says whether one happened)."""
    key = "jax_persistent_cache_min_compile_time_secs"
    old = getattr(jax.config, key)
    jax.config.update(key, float("inf"))  # (read when JAX decides to write an entry)
    n = len(_HITS)
    try:
        yield lambda: len(_HITS) > n
    finally:
        jax.config.update(key, old)


def _path(name: str, sig: str) -> Optional[Path]:
    """Where the executable is stored (None: the cache is off, it stays in memory)."""
    d = cache.current()
    if d is None or jax.process_count() > 1:  # (a program over several processes is not stored)
        return None
    return d / f"{name}-{sig}.xla"


def _load_or_compile(path: Optional[Path], fn, rebuild, leaves, n_out: int, sharding=None):
    run = _load(path, leaves, n_out, sharding) if path is not None and path.exists() else None
    if run is None:
        with _fresh_compiles() as hit:
            run = _lower(fn, rebuild, leaves, sharding).compile()
        if path is not None and not hit():
            _store(path, run)
        run = _placed(run)
    return run


def prepare(jobs) -> dict:
    """Have the executables of ``jobs`` (``(name, fn, args, out_like[, sharding])`` as for
    :func:`compiled`; ``ShapeDtypeStruct``s may stand for arrays) ready: loaded from
    disk, or traced one after the other and compiled concurrently (XLA compiles
    outside Python's lock, so two programs take about the longer one's time on two
    cores).  Returns wall seconds: ``trace`` (tracing and lowering), ``compile``,
    ``cache_load``."""
    out = dict(trace=0.0, compile=0.0, cache_load=0.0)
    todo = []
    for name, fn, args, out_like, *sharding in jobs:
        leaves, rebuild, structure = _split(args)
        sig = _signature(name, leaves, structure)
        if sig in _LOADED:
            continue
        path, n_out = _path(name, sig), len(_leaves_of(out_like))
        t0 = time.perf_counter()
        run = _load(path, leaves, n_out, *sharding) if path is not None and path.exists() else None
        if run is not None:
            _LOADED[sig] = run
            out["cache_load"] += time.perf_counter() - t0
            continue
        t0 = time.perf_counter()
        todo.append((sig, path, _lower(fn, rebuild, leaves, *sharding)))
        out["trace"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    with _fresh_compiles() as hit, concurrent.futures.ThreadPoolExecutor(max_workers=max(len(todo), 1)) as pool:
        runs = list(pool.map(lambda job: job[2].compile(), todo))
    for (sig, path, _), run in zip(todo, runs):
        if path is not None and not hit():
            _store(path, run)
        _LOADED[sig] = _placed(run)
    out["compile"] = time.perf_counter() - t0 if todo else 0.0
    return out
