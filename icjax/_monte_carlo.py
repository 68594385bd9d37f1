"""Monte Carlo studies: millions of closed loops in bounded memory, on every device and process.

Run ``i`` of a study is ``family(jax.random.fold_in(key, i))``: a user's pure JAX function
that draws ``(x0, reference)``, so any single run can be regenerated. Runs are computed in
chunks; a chunk is sharded over all devices (`jax.sharding` mesh, ``shard_map``), and each
device works through its shard in blocks of 256 runs: the family, the closed loop and its
summary folded in as it runs (`rollout`, nothing of size ``runs x M`` is stored), with the
controller's arrays compiled in as constants. Every block has the same shape whatever the
chunk size, the device count or the number of processes, so the per-run summaries are the
same float64 numbers in every layout (float32 too, on one CPU build; across hardware only
up to rounding).

Several hosts: initialise JAX's multi-process runtime in every process *before* calling
(the library never does it), then call `monte_carlo` with the same arguments everywhere;
``jax.devices()`` then lists the devices of every process, chunks are sharded over all of
them, and every process receives the full result (``process_allgather``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import io
import json
import os
import socket
import threading
import time
import warnings
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._cache import LRU, Same
from ._controllers import HostController, JaxController
from ._online import _CHUNK as BLOCK
from ._online import rollout
from ._plant import check_plant
from ._progress import progress_bar as tqdm
from ._summary import RunSummary, summarize
from ._validate import check_callable

try:
    import fcntl  # POSIX: the lock of a checkpoint's manifest
except ImportError:  # pragma: no cover  (Windows)
    fcntl = None

__all__ = ["monte_carlo", "MonteCarloResult", "CheckpointWarning"]

_FORMAT = 2  # of the checkpoint files; 2: chunk checksums in the manifest (1 had none)


@dataclasses.dataclass(frozen=True)
class MonteCarloResult:
    """Per-run summaries of a study, as NumPy arrays of shape ``(runs,)``.

    Attributes
    ----------
    summary : RunSummary
        Cost (1), largest violations of ``X`` and ``U``, status counts and final error per run.
    extra : dict
        The user's statistics (``summaries=``), ``name -> (runs, ...)``.
    runs : int
    seconds : float
        Wall time of the call (chunks loaded from a checkpoint cost nothing).
    resumed_chunks : int
        Chunks loaded from the checkpoint instead of computed.
    """

    summary: RunSummary
    extra: dict
    runs: int
    seconds: float
    resumed_chunks: int = 0

    def table(self, tol: float = 1e-7) -> dict:
        """Means, quantiles and counts of the study (violations above ``tol``).

        A run that failed with a NaN or inf in its states or inputs (`RunSummary.failed`) is
        counted in "runs violating X or U" and in "runs with non-finite states or inputs"; the
        cost statistics then read nan (they are not computed without it).
        """
        s = self.summary
        J = np.asarray(s.cost)
        q = np.percentile(J, [50, 90, 99])
        return {
            "runs": self.runs,
            "mean J": float(J.mean()),
            "median J": float(q[0]),
            "p90 J": float(q[1]),
            "p99 J": float(q[2]),
            "max J": float(J.max()),
            "runs violating X or U": int(np.sum(s.violating(tol))),
            "runs with non-finite states or inputs": int(np.sum(s.failed())),
            "max violation of X": float(np.max(s.violation_x)),
            "max violation of U": float(np.max(s.violation_u)),
            "runs with infeasible steps": int(np.sum(s.infeasible > 0)),
            "runs with empty S(x)": int(np.sum(s.empty > 0)),
            "runs with QP failures": int(np.sum(s.qp_failed > 0)),
            "runs with filtered steps": int(np.sum(s.filtered > 0)),
            "runs with saturated steps": int(np.sum(s.saturated > 0)),
            "mean final error": float(np.mean(s.final_error)),
        }


def _as_key(key):
    if isinstance(key, (int, np.integer)) and not isinstance(key, (bool, np.bool_)):
        if not -(2**63) <= int(key) < 2**63:
            raise ValueError(f"key must be an int in [-2**63, 2**63) (a 64-bit seed) or a scalar jax.random.key, got {key!r}")
        return jax.random.key(int(key))
    if not (isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ()):
        raise ValueError(f"key must be an int or a scalar jax.random.key, got {key!r}")
    return key


def _check_controller(controller):
    """A JAX or host controller (``TypeError`` naming what it got otherwise)."""
    if not isinstance(controller, (JaxController, HostController)):
        raise TypeError(
            "controller must be a JAX controller (icjax.design_ic, design_eic, design_lqr, decoupled) or a host "
            f"controller (icjax.MPC), got {type(controller).__name__}"
        )


def _check_summaries(summaries, controller, family, key, plant, output) -> dict:
    """``summaries`` a dict ``name -> fn(trajectory, reference)`` whose functions return one
    numeric array per run, checked by ``jax.eval_shape`` on one run's `Trajectory` (traced,
    not run, before anything is compiled)."""
    if summaries is None:
        return {}
    if not isinstance(summaries, dict):
        raise TypeError(f"summaries must be a dict name -> fn(trajectory, reference), got {type(summaries).__name__}")
    for name, fn in summaries.items():
        if not isinstance(name, str):
            raise TypeError(f"summaries: the names must be strings, got {name!r}")
        check_callable(fn, f"summaries[{name!r}]", "fn(trajectory, reference) -> an array per run")
    if not summaries or isinstance(controller, HostController):
        return dict(summaries)

    def one_run(k):
        out = family(k)
        w = out[2][None] if len(out) == 3 else None
        traj = rollout(controller, out[0][None], out[1][None], w, plant=plant, output=output)[0]
        return jax.tree_util.tree_map(lambda a: a[0], traj), out[1]

    traj, ref = jax.eval_shape(one_run, key)
    for name, fn in summaries.items():
        try:
            got = jax.eval_shape(fn, traj, ref)
        except Exception as err:  # noqa: BLE001  (report any failure of the user's function)
            raise ValueError(f"summaries[{name!r}](trajectory, reference) failed on one run's Trajectory: {err}") from err
        if not isinstance(got, jax.ShapeDtypeStruct) or not jnp.issubdtype(got.dtype, jnp.number):
            what = type(got).__name__ if not isinstance(got, jax.ShapeDtypeStruct) else f"an array of dtype {got.dtype}"
            raise ValueError(
                f"summaries[{name!r}](trajectory, reference) must return one numeric array per run (any shape), got {what}"
            )
    return dict(summaries)


def _count(name: str, value) -> int:
    """``value`` as an int ``>= 1`` (an integral float too, not a bool)."""
    number = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if not number or not float(value).is_integer() or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_family(family, key, n: int, m: int = 1, plant=None, output=None):
    """The family's shapes by ``jax.eval_shape``: ``x0 (n,)``, a reference ``(M+1, n)`` and
    optionally ``w (M, n)``; with a ``plant``, ``x0`` is the plant's state and ``w`` has one
    sample per step of any shape, both checked against ``plant`` and ``output``
    (`check_plant`). Returns ``(x0's ShapeDtypeStruct, whether it returns w)``."""
    try:
        out = jax.eval_shape(family, key)
    except Exception as err:  # noqa: BLE001  (report any failure of the user's function)
        raise ValueError(f"family(key) failed: {err}") from err
    shapes = tuple(getattr(a, "shape", None) for a in out) if isinstance(out, tuple) else (None,)
    ok = len(shapes) in (2, 3) and None not in shapes and len(shapes[1]) == 2 and shapes[1][1] == n and shapes[1][0] >= 2
    if plant is None and output is None:
        ok = ok and shapes[0] == (n,) and (len(shapes) == 2 or shapes[2] == (shapes[1][0] - 1, n))
        if not ok:
            raise ValueError(
                f"family(key) must return x0 of shape ({n},) and a reference (M+1, {n}), M >= 1 (and optionally "
                f"disturbances (M, {n})); got shapes {shapes}"
            )
        return out[0], len(shapes) == 3
    ok = ok and (len(shapes) == 2 or shapes[2][:1] == (shapes[1][0] - 1,))
    if not ok:
        raise ValueError(
            f"family(key) must return x0 (the plant's state), a reference (M+1, {n}), M >= 1 (and optionally "
            f"disturbances (M, ...), one sample per step of the plant's shape); got shapes {shapes}"
        )
    check_plant(plant, output, shapes[0], out[0].dtype, n, m, shapes[2][1:] if len(shapes) == 3 else None, "the family's x0")
    return out[0], len(shapes) == 3


def _family_block(family, key):
    """``(x0, refs, w, finite)`` of the runs ``idx (BLOCK,)`` (``w`` None for a nominal family);
    non-finite draws are zeroed and flagged."""

    def block(idx):
        out = jax.vmap(lambda i: family(jax.random.fold_in(key, i)))(idx)
        finite = jnp.ones(idx.shape, bool)
        for a in out:
            finite = finite & jnp.all(jnp.isfinite(a).reshape(a.shape[0], -1), axis=1)
        clean = [jnp.where(finite.reshape((-1,) + (1,) * (a.ndim - 1)), a, 0.0) for a in out]
        return clean[0], clean[1], (clean[2] if len(clean) == 3 else None), finite

    return block


_COMPILED = LRU(4)  # a few compiled studies, so that a repeated or resumed study does not recompile
_PROBES = LRU(4)  # a resumed study does not recompile its family's draws


def _cached_device_chunk(controller, family, key, chunk: int, mesh: Mesh, hooks: dict, dtype, plant=None, output=None):
    """`_device_chunk`, kept for the last few (controller, family, plant, ...): the objects by
    identity (`icjax._cache.Same`), the key's data, sizes and devices by value."""
    ident = (
        Same(controller),
        Same(family),
        np.asarray(jax.random.key_data(key)).tobytes(),
        chunk,
        tuple(d.id for d in mesh.devices.flat),
        tuple((k, Same(f)) for k, f in hooks.items()),
        str(dtype),
        Same(plant),
        Same(output),
    )
    return _COMPILED.get(ident, lambda: _device_chunk(controller, family, key, chunk, mesh, hooks, dtype, plant, output))


def _probe(family):
    """Jitted ``(key, idx) -> family(fold_in(key, i)) for i in idx``, for the fingerprint."""
    return _PROBES.get(Same(family), lambda: jax.jit(jax.vmap(lambda k, i: family(jax.random.fold_in(k, i)), in_axes=(None, 0))))


def _device_chunk(controller, family, key, chunk: int, mesh: Mesh, hooks: dict, dtype, plant=None, output=None):
    """A jitted ``start -> {summary, extra, finite}`` for the runs ``start .. start + chunk - 1``."""
    # the controller is compiled in (its numbers become constants of the loop); rollout casts it to
    # the runs' dtype after the feedforwards, which it computes from the designed law
    draw = _family_block(family, key)

    def block(idx):
        x0, refs, w, finite = draw(idx)
        traj, summary = rollout(controller, x0, refs, w, trajectory=bool(hooks), summary=True, plant=plant, output=output)
        extra = {name: jax.vmap(fn)(traj, refs) for name, fn in hooks.items()}
        return {"summary": summary._asdict(), "extra": extra, "finite": finite}

    def local(idx):  # one device's shard, in blocks of the same shape
        out = jax.lax.map(block, idx.reshape(-1, BLOCK))
        return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), out)

    spec = PartitionSpec("runs")
    # check_vma=False: scan carries start from constants (replicated) and become per-device
    sharded = jax.shard_map(local, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)

    @jax.jit
    def run(start):
        idx = jax.lax.with_sharding_constraint(start + jnp.arange(chunk, dtype=jnp.int32), NamedSharding(mesh, spec))
        return sharded(idx)

    def compute(start: int, stop: int) -> dict:
        out = run(np.int32(start))
        if jax.process_count() > 1:
            return multihost_utils.process_allgather(out, tiled=True)
        return jax.device_get(out)

    return compute


def _host_chunk(controller: HostController, family, key, plant=None, output=None):
    """The same runs for a host controller (MPC): families drawn in blocks of the same shape
    (the same references as the device path), only the runs asked for simulated."""
    draw = jax.jit(lambda idx: jax.lax.map(_family_block(family, key), idx.reshape(-1, BLOCK)))
    options = {} if plant is None and output is None else dict(plant=plant, output=output)

    def compute(start: int, stop: int) -> dict:
        idx = start + jnp.arange(-(-(stop - start) // BLOCK) * BLOCK, dtype=jnp.int32)
        x0, refs, w, finite = (
            None if a is None else np.asarray(a).reshape((-1,) + a.shape[2:])[: stop - start] for a in draw(idx)
        )
        summary = jax.device_get(summarize(controller.simulate_batch(x0, refs, w=w, **options), refs, controller.problem))
        return {"summary": summary._asdict(), "extra": {}, "finite": finite}

    return compute


# ---------------------------------------------------------------------------- checkpoints
def _plant_digest(plant, output, probe, m: int) -> str:
    """A fingerprint of ``plant`` and ``output`` for a checkpoint: their values at the probe's
    starts (and first disturbance samples) for a fixed input pattern. Functions cannot be
    hashed across processes; their outputs can, and a changed model changes them."""
    x0s, w = probe[0], (probe[2][:, 0] if len(probe) == 3 else None)
    u = jnp.broadcast_to(jnp.linspace(-0.5, 0.5, m, dtype=x0s.dtype), (x0s.shape[0], m))
    if w is None:
        w = jnp.zeros((x0s.shape[0], probe[1].shape[-1]), x0s.dtype)
    nxt = jax.vmap(plant)(x0s, u, w)
    y = x0s if output is None else jax.vmap(output)(x0s)
    return _digest((nxt, y))


def _digest(tree) -> str:
    h = hashlib.sha256(str(jax.tree_util.tree_structure(tree)).encode())
    for leaf in jax.tree_util.tree_leaves(tree):
        a = np.asarray(leaf)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


class CheckpointWarning(RuntimeWarning):
    """A chunk file of a `monte_carlo` checkpoint failed verification; it is recomputed."""


@contextlib.contextmanager
def _locked(path: Path):
    """An exclusive ``flock`` on ``path`` for the block, where the platform and the file system
    have one; otherwise none (see `_Checkpoint` for why that stays correct)."""
    if fcntl is None:
        yield
        return
    with open(path, "ab") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX)
        except OSError:  # a file system without locks
            pass
        yield  # closing the file releases the lock


def _checksum(data: bytes) -> dict:
    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def _damage(data: bytes, want: dict) -> str:
    """What is wrong with a chunk file's bytes against its recorded checksum ('' if nothing)."""
    got = _checksum(data)
    if got == want:
        return ""
    if got["bytes"] < want["bytes"]:
        return f"truncated ({got['bytes']} of {want['bytes']} bytes)"
    return f"altered (sha256 {got['sha256'][:12]}..., manifest.json records {want['sha256'][:12]}...)"


class _Checkpoint:
    """Finished chunks as ``chunk_NNNNNN.npz`` under ``manifest.json``: the study's fingerprint,
    and the size and sha256 of every chunk file's bytes.

    Every file is written atomically (a temporary file, fsync, ``os.replace``). A chunk's
    checksum is recorded *before* its file is written: a kill between the two leaves a checksum
    without its file, an ordinary unfinished chunk. So a chunk file without a recorded checksum,
    of another size or hash, or unreadable, was damaged or altered: `load` names it in a
    `CheckpointWarning`, and the study recomputes it.

    Several processes (``jax.distributed``) run a study into one directory, each computing and
    writing every chunk, bitwise the same (same numbers; ``np.savez`` writes no timestamps). The
    manifest is rewritten as read, merge (this process's entries win), write, under an exclusive
    ``flock`` of ``.manifest.lock``, so no process drops an entry another added. Without flock
    (no ``fcntl``, a file system without locks) a race can drop another process's newest entry
    until that process writes again; each process's writes carry all its own entries, and
    every process records every chunk, so the manifest ends complete, and an entry missing
    after a kill costs a warning and a recomputation, never a wrong number.
    """

    def __init__(self, path, fingerprint: dict):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.fingerprint = fingerprint
        self.own = {}  # file name -> checksum, recorded by this process
        self.recorded = self._record({})  # and by every process, as found on disk now

    def _file(self, c: int) -> Path:
        return self.path / f"chunk_{c:06d}.npz"

    def _write(self, target: Path, data: bytes):
        # named by host, process and thread: writers of several hosts may share the directory (and a pid)
        tmp = target.with_name(f".{target.name}.{socket.gethostname()}.{os.getpid()}.{threading.get_ident()}.tmp")
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)  # atomic: a kill at any moment leaves the old state or the new one

    def _read_manifest(self) -> Optional[dict]:
        """The manifest on disk (None if there is none), refused if it is of another format or study."""
        manifest = self.path / "manifest.json"
        if not manifest.exists():
            return None
        try:
            old = json.loads(manifest.read_text())
        except (OSError, ValueError) as err:
            raise ValueError(
                f"checkpoint {str(self.path)!r}: manifest.json is unreadable ({err}); pass another path or delete it"
            ) from err
        if not isinstance(old, dict) or old.get("format") != _FORMAT:
            raise ValueError(
                f"checkpoint {str(self.path)!r} has format {old.get('format') if isinstance(old, dict) else None!r}, "
                f"this icjax reads format {_FORMAT} (chunk checksums): pass another path or delete it"
            )
        study = old.get("study", {})
        differ = sorted(k for k in set(study) | set(self.fingerprint) if study.get(k) != self.fingerprint.get(k))
        if differ:
            raise ValueError(
                f"checkpoint {str(self.path)!r} belongs to another study (it differs in {', '.join(differ)}); "
                "pass another path or delete it"
            )
        return old

    def _record(self, entries: dict) -> dict:
        """Add ``entries`` (file name -> checksum) to the manifest, merged with what is on disk."""
        self.own.update(entries)
        with _locked(self.path / ".manifest.lock"):
            on_disk = self._read_manifest()
            chunks = {**(on_disk or {}).get("chunks", {}), **self.own}
            if on_disk is None or chunks != on_disk.get("chunks"):
                text = json.dumps({"format": _FORMAT, "study": self.fingerprint, "chunks": chunks}, indent=1)
                self._write(self.path / "manifest.json", text.encode())
        return chunks

    def load(self, c: int, keys: set, length: int) -> Optional[dict]:
        """Chunk ``c`` if its file is present and intact (arrays ``keys``, at least ``length``
        runs each); None if it is absent or, with a `CheckpointWarning`, damaged."""
        f = self._file(c)
        if not f.exists():
            return None
        problem, out = self._verify(f, keys, length)
        if problem:
            warnings.warn(f"checkpoint chunk {f}: {problem}; recomputing it", CheckpointWarning, stacklevel=3)
            return None
        return out

    def _verify(self, f: Path, keys: set, length: int):
        want = self.recorded.get(f.name)
        if want is None:
            return "no checksum recorded in manifest.json (its entry was lost, or another writer made it)", None
        try:
            data = f.read_bytes()
        except OSError as err:
            return f"unreadable ({err})", None
        problem = _damage(data, want)
        if problem:
            return problem, None
        try:
            with np.load(io.BytesIO(data)) as z:
                flat = {k: z[k] for k in z.files}
        except Exception as err:  # noqa: BLE001  (any failure to parse is damage)
            return f"unreadable ({type(err).__name__}: {err})", None
        if set(flat) | {"summary.non_finite"} == keys and "summary.non_finite" not in flat:
            # written before RunSummary counted non-finite steps: the count cannot be recovered
            return "written by an icjax that did not count non-finite steps (no summary.non_finite)", None
        if set(flat) != keys or any(np.shape(a)[:1] < (length,) for a in flat.values()):
            return f"unreadable (holds arrays {sorted(flat)}, expected {sorted(keys)} of {length} runs or more)", None
        return "", _unflatten(flat)

    def save(self, c: int, out: dict):
        buffer = io.BytesIO()
        np.savez(buffer, **_flatten(out))
        data = buffer.getvalue()
        self._record({self._file(c).name: _checksum(data)})  # first: see the class docstring
        self._write(self._file(c), data)


def _chunk_keys(hooks: dict) -> set:
    """The arrays of a chunk file."""
    return {"finite"} | {f"summary.{k}" for k in RunSummary._fields} | {f"extra.{k}" for k in hooks}


def _flatten(out: dict) -> dict:
    flat = {f"summary.{k}": v for k, v in out["summary"].items()}
    flat.update({f"extra.{k}": out["extra"][k] for k in sorted(out["extra"])})  # the same bytes for any order of summaries=
    flat["finite"] = out["finite"]
    return flat


def _unflatten(flat: dict) -> dict:
    out = {"summary": {}, "extra": {}, "finite": flat["finite"]}
    for k, v in flat.items():
        if "." in k:
            group, name = k.split(".", 1)
            out[group][name] = v
    return out


# ---------------------------------------------------------------------------- the study
def monte_carlo(
    controller,
    family: Callable,
    runs: int,
    key=0,
    chunk: Optional[int] = None,
    devices=None,
    checkpoint=None,
    progress: bool = True,
    summaries: Optional[dict] = None,
    plant: Optional[Callable] = None,
    output: Optional[Callable] = None,
) -> MonteCarloResult:
    """Closed loops of ``runs`` random draws of ``family``, summarised per run, in bounded memory.

    Each run is `icjax.simulate`'s closed loop (the law of `icjax.step`); its summary
    (`RunSummary`: cost (1), the largest violations of ``X`` and ``U``, the status counts, the
    final error) is folded in as the loop runs.

    Parameters
    ----------
    controller : Controller
        A JAX controller (compiled in, sharded over ``devices``), or a host controller such as
        `MPC` (its own loop, same runs and keys: for the J / J_MPC columns of a subset).
    family : callable
        Pure JAX ``family(key) -> (x0 (n,), reference (M+1, n))``, or ``(x0, reference, w
        (M, n))`` with additive disturbances, e.g. `icjax.references.paper_family`. Run ``i``
        is ``family(jax.random.fold_in(k, i))`` with ``k = jax.random.key(key)``. With
        ``plant``: ``x0`` is the plant's state and ``w (M, ...)`` one sample per step of the
        shape the plant takes (e.g. `icjax.references.waypoint_family` with ``x0="plant"``).
    runs : int
        Number of closed loops, ``>= 1``.
    key : int or jax.random.key
    chunk : int, optional
        Runs per chunk, an integer ``>= 1`` (rounded up to a multiple of 256 times the device
        count): the unit of memory (``O(chunk x M)``), of progress and of checkpoints. Default:
        8 blocks per device (16 runs per chunk for host controllers).
    devices : list of jax.Device, optional
        Default ``jax.devices()``: every local device, and with ``jax.distributed``
        initialised, every device of every process (each process gets the full result).
    checkpoint : str or Path, optional
        A directory: finished chunks are saved as they complete, with their sha256 in its
        ``manifest.json``; a study killed at any moment and started again with the same
        arguments resumes without recomputing them and returns the same result. A chunk file
        that is truncated, altered, unreadable or has no recorded checksum is named in a
        `CheckpointWarning` and recomputed. A checkpoint of other arguments, or of an older
        format (without checksums), is refused.
    progress : bool
        A tqdm bar with runs/s (process 0 only).
    summaries : dict, optional
        ``name -> fn(trajectory, reference)`` of one run (JAX), computed inside the loop.
    plant, output : callable, optional
        A plant model of your own, as in `icjax.simulate`: ``plant(x, u, w) -> x_next`` and
        ``output(x) -> (n,)`` of one run, pure JAX, called inside the loop. The summaries are
        computed on the outputs (the controller's coordinates), as `summarize` does on
        ``Trajectory.x``. With a checkpoint, the fingerprint holds the plant's and the
        output's values at a few probe points, so a changed model is not resumed.

    Returns
    -------
    MonteCarloResult

    Raises
    ------
    ValueError
        Checked before anything is compiled: ``runs`` or ``chunk`` not an integer ``>= 1``,
        an int ``key`` outside ``[-2**63, 2**63)``, a family of the wrong shape (or not fitting
        ``plant``/``output``), a ``summaries`` function that fails on one run's `Trajectory` or
        does not return one numeric array, or a checkpoint of another study or format; while
        running, a family that returns NaN or inf (naming the run).
    TypeError
        ``controller`` not a controller, ``family`` or a ``summaries`` entry not callable.

    A plant that returns NaN or inf does not raise: its runs are flagged
    (`Status.NON_FINITE`), counted in ``summary.non_finite`` and as failed (violating) in
    `MonteCarloResult.table`.

    Warns
    -----
    CheckpointWarning
        A damaged chunk file of the checkpoint, named with what is wrong (it is recomputed).

    Examples
    --------
    >>> problem = icjax.paper_problem()
    >>> safe_ic = icjax.design_ic(problem, safe=True)
    >>> family = icjax.references.paper_family(safe_ic.domain)
    >>> study = icjax.monte_carlo(safe_ic, family, 512, key=0, progress=False)
    >>> study.summary.cost.shape, study.table()["runs violating X or U"]
    ((512,), 0)

    Run ``i`` is ``family(fold_in(key, i))``, so any run can be regenerated:

    >>> x0, r = family(jax.random.fold_in(jax.random.key(0), 7))
    >>> tr = icjax.simulate(safe_ic, x0, r)
    >>> bool(np.isclose(icjax.tracking_cost(tr.x, tr.u, r, problem.Q, problem.R), study.summary.cost[7]))
    True
    """
    t_start = time.perf_counter()
    _check_controller(controller)
    check_callable(family, "family", "family(key) -> (x0, reference) or (x0, reference, w)")
    runs = _count("runs", runs)
    chunk = None if chunk is None else _count("chunk", chunk)
    k = _as_key(key)
    host = isinstance(controller, HostController)
    n = controller.problem.n if host else np.shape(controller.A)[-1]
    m = controller.problem.m if host else np.shape(controller.B)[-1]
    x0_spec, _ = _check_family(family, k, n, m, plant, output)  # (with disturbances when it returns three arrays)
    if host and summaries:
        raise ValueError("summaries: user statistics need a JAX controller")
    hooks = _check_summaries(summaries, controller, family, k, plant, output)
    if host:
        chunk = int(chunk or 16)
        compute = _host_chunk(controller, family, k, plant, output)
    else:
        devices = list(jax.devices() if devices is None else devices)
        quantum = BLOCK * len(devices)
        chunk = quantum * max(1, -(-(chunk or 8 * quantum) // quantum))
        mesh = Mesh(np.array(devices), ("runs",))
        compute = _cached_device_chunk(controller, family, k, chunk, mesh, hooks, x0_spec.dtype, plant, output)
    n_chunks = -(-runs // chunk)
    store = None
    if checkpoint is not None:
        probe = _probe(family)(k, jnp.asarray([0, 1, runs - 1], jnp.int32))
        fingerprint = {
            "runs": runs,
            "chunk": chunk,
            "key": np.asarray(jax.random.key_data(k)).tolist(),
            "controller": type(controller).__name__ + ":" + (_digest(controller) if not host else repr(controller)),
            "family": _digest(probe),
            "summaries": sorted(hooks),
            "dtype": str(x0_spec.dtype),
        }
        if plant is not None:  # only then: checkpoints of studies without a plant keep their fingerprint
            fingerprint["plant"] = _plant_digest(plant, output, probe, m)
        store = _Checkpoint(checkpoint, fingerprint)
    loaded = {}  # verified chunks from the checkpoint, read once
    for c in range(n_chunks if store is not None else 0):
        out = store.load(c, _chunk_keys(hooks), min(runs, (c + 1) * chunk) - c * chunk)
        if out is not None:
            loaded[c] = out
    done = np.isin(np.arange(n_chunks), list(loaded))
    if jax.process_count() > 1:  # processes resume only the chunks all of them have
        done = np.all(multihost_utils.process_allgather(done), axis=0)
    parts = [None] * n_chunks
    bar = tqdm(
        total=runs,
        unit="run",
        unit_scale=True,
        desc=f"monte_carlo {type(controller).__name__}",
        disable=not progress or jax.process_index() != 0,
    )
    for c in range(n_chunks):
        lo, hi = c * chunk, min(runs, (c + 1) * chunk)
        out = loaded.pop(c) if done[c] else compute(lo, hi)
        bad = np.flatnonzero(~np.asarray(out["finite"])[: hi - lo])
        if bad.size:
            i = lo + int(bad[0])
            raise ValueError(
                f"family returned NaN or inf in x0 or the reference of run {i} "
                f"(regenerate it with family(jax.random.fold_in(jax.random.key(key), {i})))"
            )
        if not done[c] and store is not None:
            store.save(c, out)
        parts[c] = jax.tree_util.tree_map(lambda a, m=hi - lo: np.asarray(a)[:m], out)
        bar.update(hi - lo)
    bar.close()
    joined = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
    return MonteCarloResult(
        summary=RunSummary(**joined["summary"]),
        extra=joined["extra"],
        runs=runs,
        seconds=time.perf_counter() - t_start,
        resumed_chunks=int(done.sum()),
    )
