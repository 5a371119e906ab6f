"""``ppobr train-marl --vector-env async``: the copies of :class:`~ppobr.marl.vecenv.MultiAgentVecEnv`
spread over subprocess workers, so that a Parallel env's own step (most of a simple_spread
iteration's time) runs on every core.

The copies are split into contiguous blocks, one per core. This process steps the first block
itself while a worker process steps each of the others (one process fewer to wake per step,
and the trainer's process, idle otherwise while the envs step, does a share). Every block is a
``MultiAgentVecEnv`` of its own and runs the very code the in-process vectoriser runs: the lean
AEC step, the alive masks over ``possible_agents``, the final observations of truncated agents,
the episode records and the replay of a snapshot. This process keeps what makes the blocks one
vectoriser: the action checks and the seed generator of the resets. Seeds are drawn in copy
order, one per reset, exactly as in-process; so on a step where episodes end, the blocks first
report which copies ended and then reset them with the seeds drawn here (a second round trip,
once per episode length on simple_spread). An async run therefore equals a sync run seed for
seed, and a snapshot of either restores on the other.

A step's arrays (the actions down; observations, alive masks, states, rewards, flags and final
observations up) travel through shared memory, each block writing its own rows; the pipes carry
only the command and the episodes that ended. Pickling them instead cost ~0.1 ms per step on
each side, a tenth of a simple_spread block's step.

Errors: an exception in a worker comes back as one :class:`EnvWorkerError` that names the env
and the copy and carries the worker's traceback (a ``ValueError`` there, such as an env that
breaks the Parallel API, as :class:`EnvWorkerValueError`, which is still a ``ValueError``, as it
is in-process; a :class:`~ppobr.checkpoint.CheckpointError` of a replay is raised as itself).
The vectoriser is closed first.

Shutdown: ``close`` (also at garbage collection and interpreter exit) asks each worker to stop,
then terminates stragglers. Workers ignore SIGINT, so Ctrl-C reaches only the parent's
``KeyboardInterrupt`` and its orderly close; a worker whose parent died (SIGKILL) notices
within a second and exits.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import sys
import traceback
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np

from ppobr.checkpoint import CheckpointError, numpy_rng_from_json, numpy_rng_to_json
from ppobr.marl.envs import EnvSpec
from ppobr.marl.vecenv import MultiAgentVecEnv, VecEnvLayout, VecStep

__all__ = ["AsyncMultiAgentVecEnv", "EnvWorkerError", "EnvWorkerValueError", "VECTORISERS", "auto_vector_env",
           "make_vectoriser"]

_POLL_S = 1.0  # how often an idle worker checks that its parent is alive


class EnvWorkerError(RuntimeError):
    """An env raised in a worker process, or a worker died; the vectoriser is closed."""


class EnvWorkerValueError(EnvWorkerError, ValueError):
    """A ``ValueError`` in a worker (an env that breaks the Parallel API, an agent outside
    ``possible_agents``): bad input, as it is in-process."""


def _env_name(env: Any) -> str:
    return str(getattr(env, "metadata", {}).get("name") or type(env).__name__)


def _error(copy: int, exc: BaseException) -> tuple[Any, ...]:
    try:
        blob = pickle.dumps(exc)
    except Exception:  # an exception that does not pickle still reports its text
        blob = None
    return ("error", (copy, type(exc).__name__, str(exc), traceback.format_exc(), blob))


class _StepBuffers:
    """One step of every copy in shared memory (``RawArray``, so it also travels to a spawned
    worker): the actions the parent writes, and the step's arrays each block writes its rows of."""

    def __init__(self, ctx: Any, num_envs: int, spec: EnvSpec, with_state: bool) -> None:
        E, A, D = num_envs, spec.num_agents, spec.max_obs_dim
        act = ((E, A), np.int64) if spec.discrete else ((E, A, spec.max_action_dim), np.float32)
        self.layout: dict[str, tuple[tuple[int, ...], Any]] = {
            "actions": act, "obs": ((E, A, D), np.dtype(spec.obs_dtype)), "alive": ((E, A), np.bool_),
            "reward": ((E, A), np.float32), "terminated": ((E, A), np.bool_),
            "truncated": ((E, A), np.bool_), "final_obs": ((E, A, D), np.dtype(spec.obs_dtype)),
            "reset_mask": ((E,), np.bool_)}
        if with_state:
            self.layout.update(state=((E, spec.critic_state_dim), np.float32),
                               final_state=((E, spec.critic_state_dim), np.float32))
        self.raw = {k: ctx.RawArray("B", max(1, int(np.prod(shape)) * np.dtype(dt).itemsize))
                    for k, (shape, dt) in self.layout.items()}

    def views(self) -> dict[str, np.ndarray]:
        return {k: np.frombuffer(self.raw[k], dtype=dt, count=int(np.prod(shape))).reshape(shape)
                for k, (shape, dt) in self.layout.items()}


STEP_FIELDS = ("obs", "alive", "state", "reward", "terminated", "truncated", "final_obs", "final_state",
               "reset_mask")


def _step_block(vec: MultiAgentVecEnv, bufs: dict[str, np.ndarray], first: int) -> list[Any]:
    """Step one block with its rows of the shared actions, write its rows of the step's arrays;
    the episodes that ended."""
    rows = slice(first, first + vec.num_envs)
    # a copy: the block keeps each copy's actions for replay, and the parent rewrites the buffer
    out = vec.step_sent(bufs["actions"][rows].copy(), defer_resets=True)
    for name in STEP_FIELDS:
        if name in bufs:
            bufs[name][rows] = getattr(out, name)
    return out.episodes


def _worker(conn: Any, make_env: Callable[[], Any], first: int, count: int, spec: EnvSpec,
            options: dict[str, bool], buffers: _StepBuffers, parent_pid: int) -> None:
    # Ctrl-C goes to the whole process group: the parent handles it and closes us
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    vec: MultiAgentVecEnv | None = None
    bufs = buffers.views()
    try:
        try:
            # seed 0: this block's own generator is never drawn from, the parent sends every seed
            vec = MultiAgentVecEnv(make_env, count, spec, seed=0, first_copy=first, **options)
        except Exception as exc:
            conn.send(_error(first, exc))
            return
        conn.send(("ok", _env_name(vec.envs[0])))
        while True:
            if not conn.poll(_POLL_S):
                if os.getppid() != parent_pid:
                    return  # orphaned: the parent was killed without closing us
                continue
            try:
                cmd, arg = conn.recv()
            except (EOFError, OSError):
                return
            if cmd == "close":
                return
            try:
                conn.send(("ok", _serve(vec, cmd, arg, bufs, first)))
            except Exception as exc:
                conn.send(_error(first + vec.current_copy, exc))
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        for env in vec.envs if vec is not None else ():
            try:
                env.close()
            except Exception:
                pass
        conn.close()


def _serve(vec: MultiAgentVecEnv, cmd: str, arg: Any, bufs: dict[str, np.ndarray], first: int) -> Any:
    if cmd == "step":
        return _step_block(vec, bufs, first)
    if cmd == "reset_copies":
        return vec.reset_copies(*arg)
    if cmd == "reset":
        start = vec.reset(arg)
        return start.obs, start.alive, start.state
    if cmd == "snapshot":
        return vec.copy_snapshots()
    if cmd == "restore":
        return vec.restore_copies(arg)
    raise ValueError(f"unknown worker command {cmd!r}")


def _shutdown(procs: list[Any], conns: list[Any]) -> None:
    for c in conns:
        try:
            c.send(("close", None))
        except (OSError, ValueError):
            pass
    for p in procs:
        p.join(timeout=2.0)
        if p.is_alive():
            p.terminate()
            p.join(timeout=2.0)
        if p.is_alive():  # pragma: no cover - an env stuck in C code that ignores SIGTERM
            p.kill()
            p.join()
    for c in conns:
        try:
            c.close()
        except OSError:
            pass


def default_context() -> str:
    """fork on Linux (no re-import in each worker, and any ``make_env`` works); spawn elsewhere,
    where ``make_env`` must pickle."""
    return "fork" if sys.platform.startswith("linux") else "spawn"


class AsyncMultiAgentVecEnv(VecEnvLayout):
    """``num_envs`` copies of a Parallel env in ``num_workers`` blocks (default: one per core,
    at most one per copy): the first in this process, each other one in a subprocess. The same
    arguments, results and snapshots as :class:`~ppobr.marl.vecenv.MultiAgentVecEnv`.
    ``env_name`` names the env in errors (default: the env's ``metadata["name"]``)."""

    backend = "async"

    def __init__(self, make_env: Callable[[], Any], num_envs: int, spec: EnvSpec, seed: int,
                 with_state: bool = False, fresh_env_per_episode: bool = True,
                 lean_aec_step: bool = True, *, num_workers: int | None = None,
                 context: str | None = None, env_name: str | None = None) -> None:
        super().__init__(spec, num_envs, seed, with_state, fresh_env_per_episode, lean_aec_step)
        if num_workers is not None and (not isinstance(num_workers, int) or num_workers < 1):
            raise ValueError(f"num_workers={num_workers!r}: use an integer >= 1 (or None: one per core)")
        self.env_name = env_name or "the env"
        E = self.num_envs
        workers = min(E, num_workers or os.cpu_count() or 1)
        ctx = mp.get_context(context or default_context())
        options = dict(with_state=with_state, fresh_env_per_episode=fresh_env_per_episode,
                       lean_aec_step=lean_aec_step)
        # contiguous blocks, so the episodes of the blocks' replies, concatenated, are in copy order
        sizes = [E // workers + (w < E % workers) for w in range(workers)]
        self._blocks: list[tuple[int, int]] = []
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        self._closed = False
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns)
        buffers = _StepBuffers(ctx, E, spec, with_state)
        self._bufs = buffers.views()
        self._blocks.append((0, sizes[0]))
        first = sizes[0]
        try:
            for size in sizes[1:]:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, name=f"ppobr-marl-env-{first}",
                                   args=(child, make_env, first, size, spec, options, buffers, os.getpid()),
                                   daemon=True)
                proc.start()
                child.close()
                self._procs.append(proc)
                self._conns.append(parent)
                self._blocks.append((first, size))
                first += size
            # this process's block, built while the workers build theirs
            self._local = MultiAgentVecEnv(make_env, sizes[0], spec, seed=0, **options)
            if env_name is None:
                self.env_name = _env_name(self._local.envs[0])
            self._gather(range(1, workers))  # every worker built its copies
        except BaseException:
            self.close()
            raise

    @property
    def worker_pids(self) -> list[int]:
        """The worker processes (one per block after the first)."""
        return [p.pid for p in self._procs]

    # ---- the protocol ------------------------------------------------------------------
    def _send(self, cmd: str, args: dict[int, Any]) -> None:
        if self._closed:
            raise EnvWorkerError(f"the async vectoriser of {self.env_name} is closed")
        for w, arg in args.items():
            try:
                self._conns[w - 1].send((cmd, arg))
            except (OSError, ValueError):
                self._died(w)

    def _gather(self, workers: Any) -> list[Any]:
        out, error = [], None
        for w in workers:
            try:
                status, payload = self._conns[w - 1].recv()
            except (EOFError, OSError):
                self._died(w)
            if status == "error" and error is None:
                error = payload
            out.append(payload)
        if error is not None:
            self._raise(error)
        return out

    def _call(self, cmd: str, args: dict[int, Any]) -> list[Any]:
        """``cmd`` on the blocks ``args`` names (block: its argument); their replies in block
        order. Block 0 is this process's: it is served while the workers serve theirs."""
        remote = {w: a for w, a in args.items() if w > 0}
        self._send(cmd, remote)
        out = []
        if 0 in args:
            try:
                out.append(_serve(self._local, cmd, args[0], self._bufs, 0))
            except BaseException:
                self.close()  # the workers' replies are left unread: the vectoriser is done
                raise
        return out + self._gather(remote)

    def _split(self, items: Any) -> dict[int, Any]:
        return {w: items[f:f + n] for w, (f, n) in enumerate(self._blocks)}

    def _raise(self, error: tuple[Any, ...]) -> None:
        copy, kind, msg, tb, blob = error
        self.close()
        original = None
        if blob is not None:
            try:
                original = pickle.loads(blob)
            except Exception:
                pass
        if isinstance(original, CheckpointError):  # a replay that does not match: it names the copy
            original.add_note(f"--- worker traceback ---\n{tb}")
            raise original
        cls = EnvWorkerValueError if isinstance(original, ValueError) else EnvWorkerError
        raise cls(f"env copy {copy} ({self.env_name}) raised {kind} in its worker process: {msg}\n"
                  f"--- worker traceback ---\n{tb}") from original

    def _died(self, w: int) -> None:
        first, size = self._blocks[w]
        proc = self._procs[w - 1]
        proc.join(timeout=1.0)
        code = proc.exitcode
        self.close()
        raise EnvWorkerError(f"the worker process of env copies {first}..{first + size - 1} "
                             f"({self.env_name}) died (exit code {code})")

    def _set_rows(self, rows: Any, obs: np.ndarray, alive: np.ndarray, state: np.ndarray | None) -> None:
        self._obs[rows], self._alive[rows] = obs, alive
        if self._state is not None:
            self._state[rows] = state

    # ---- the vectoriser ----------------------------------------------------------------
    def reset(self) -> VecStep:
        seeds = [self.draw_seed() for _ in range(self.num_envs)]  # copy order, as in-process
        for (f, n), (obs, alive, state) in zip(self._blocks, self._call("reset", self._split(seeds))):
            self._set_rows(slice(f, f + n), obs, alive, state)
        return self._first_step()

    def step(self, actions: np.ndarray) -> VecStep:
        """As :meth:`MultiAgentVecEnv.step`, the blocks stepped at once."""
        bufs = self._bufs
        bufs["actions"][:] = self._sent_actions(actions)
        episodes = self._call("step", dict.fromkeys(range(len(self._blocks))))
        self._set_rows(slice(None), bufs["obs"], bufs["alive"], bufs.get("state"))
        ended = []
        for w, (f, n) in enumerate(self._blocks):
            js = [int(j) for j in np.flatnonzero(bufs["reset_mask"][f:f + n])]
            if js:
                ended.append((w, js))
        if ended:
            # seeds in copy order, one per reset, as the in-process vectoriser draws them
            args = {w: (js, [self.draw_seed() for _ in js]) for w, js in ended}
            for (w, js), rows in zip(ended, self._call("reset_copies", args)):
                self._set_rows([self._blocks[w][0] + j for j in js], *rows)
        final_state = bufs.get("final_state")
        return VecStep(self._obs.copy(), self._alive.copy(),
                       None if self._state is None else self._state.copy(),
                       bufs["reward"].copy(), bufs["terminated"].copy(), bufs["truncated"].copy(),
                       bufs["final_obs"].copy(), None if final_state is None else final_state.copy(),
                       [ep for block in episodes for ep in block], bufs["reset_mask"].copy())

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._finalizer()
        for env in self._local.envs if hasattr(self, "_local") else ():
            env.close()

    # ---- exact resume ------------------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """The same snapshot as :meth:`MultiAgentVecEnv.snapshot` (either restores the other)."""
        blocks = self._call("snapshot", {w: None for w in range(len(self._blocks))})
        return {"rng": numpy_rng_to_json(self.rng), "copies": [c for b in blocks for c in b]}

    def restore(self, snap: dict[str, Any]) -> VecStep:
        copies = snap["copies"]
        if len(copies) != self.num_envs:
            raise CheckpointError(f"checkpoint has {len(copies)} env copies, this run {self.num_envs}")
        for (f, n), rows in zip(self._blocks, self._call("restore", self._split(copies))):
            self._set_rows(slice(f, f + n), *rows)
        self.rng = numpy_rng_from_json(snap["rng"])
        return self._first_step()


VECTORISERS: dict[str, type[VecEnvLayout]] = {"sync": MultiAgentVecEnv, "async": AsyncMultiAgentVecEnv}
"""``--vector-env`` by name: how the env copies are stepped (the same results either way)."""


def auto_vector_env(num_envs: int) -> str:
    """``--vector-env auto``: async where there is more than one core and more than one copy."""
    return "async" if (os.cpu_count() or 1) > 1 and num_envs >= 2 else "sync"


def make_vectoriser(kind: str, make_env: Callable[[], Any], num_envs: int, spec: EnvSpec, seed: int,
                    **options: Any) -> VecEnvLayout:
    """The ``--vector-env`` backend ``kind`` (auto: :func:`auto_vector_env`; its ``backend``
    says which it is) over ``num_envs`` copies; ``options`` as for ``MultiAgentVecEnv``."""
    if kind == "auto":
        kind = auto_vector_env(num_envs)
    if kind not in VECTORISERS:
        raise ValueError(f"vector_env={kind!r} is invalid: choose one of {', '.join(VECTORISERS)}, auto")
    return VECTORISERS[kind](make_env, num_envs, spec, seed, **options)
