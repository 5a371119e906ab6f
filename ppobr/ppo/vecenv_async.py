"""``--vector-env async``: the sync :class:`~ppobr.ppo.vecenv.EnvPool`, its envs spread over
subprocess workers.

Each worker owns a contiguous block of env slots and runs the very functions the sync pool runs
(``step_slot``, ``slot_state``, ``restore_slot``), so env ``i`` is seeded ``seed + i``, autoresets
on the same step and replays the same way on resume: a sync and an async run of one seed give
identical metrics, and a checkpoint of either resumes exactly on the other.

Why our own workers rather than ``gymnasium.vector.AsyncVectorEnv``: its state cannot be saved
or replayed, and we would still have to map its info dicts back to our ``StepResult``. What it
does well we keep: observations travel through shared memory (a Pong step is 8 x 28 KB), only
rewards, flags, final observations and episode stats go through the pipes.

Shutdown: ``close`` (also on ``with`` exit, garbage collection and interpreter exit) asks each
worker to stop, then terminates stragglers. Workers ignore SIGINT, so Ctrl-C reaches only the
parent's ``KeyboardInterrupt`` and its orderly close; a worker whose parent died (SIGKILL)
notices within a second and exits.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import traceback
import weakref
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from ppobr.ppo.vecenv import (
    StepResult,
    VectorEnv,
    _Slot,
    fresh_seed,
    restore_slot,
    slot_state,
    step_slot,
    warn_fresh_episodes,
)

__all__ = ["AsyncEnvPool", "EnvWorkerError"]

_POLL_S = 1.0  # how often an idle worker checks that its parent is alive


class EnvWorkerError(RuntimeError):
    """An env raised in a worker process, or a worker died; the pool is closed."""


def _env_name(env: gym.Env) -> str:
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None else type(env.unwrapped).__name__


def _worker(conn: Any, make_env: Callable[[], gym.Env], first: int, count: int, shared: Any,
            obs_shape: tuple[int, ...], obs_dtype: str, num_envs: int, parent_pid: int) -> None:
    # Ctrl-C goes to the whole process group: the parent handles it and closes us
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    obs_buf = np.frombuffer(shared, dtype=np.dtype(obs_dtype)).reshape(num_envs, *obs_shape)
    slots: list[_Slot] = []
    current = first  # the env a failure is reported against

    def fail(exc: BaseException) -> None:
        conn.send(("error", (current, f"{type(exc).__name__}: {exc}", traceback.format_exc())))

    try:
        try:
            for _ in range(count):
                slots.append(_Slot(make_env()))
        except Exception as exc:
            fail(exc)
            return
        conn.send(("ok", None))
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
                conn.send(("ok", _serve(cmd, arg, slots, first, obs_buf)))
            except Exception as exc:
                current = first + getattr(exc, "_slot", 0)
                fail(exc)
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        for s in slots:
            try:
                s.env.close()
            except Exception:
                pass
        conn.close()


def _serve(cmd: str, arg: Any, slots: list[_Slot], first: int, obs_buf: np.ndarray) -> Any:
    j = 0
    try:
        if cmd == "reset":
            for j, slot in enumerate(slots):
                obs_buf[first + j] = slot.reset(seed=arg + first + j)
            return None
        if cmd == "step":
            rewards, term, trunc = [], [], []
            finals: dict[int, np.ndarray] = {}
            episodes: list[tuple[float, int]] = []
            for j, slot in enumerate(slots):
                obs, r, te, tr, final, ep = step_slot(slot, arg[j])
                obs_buf[first + j] = obs
                rewards.append(r)
                term.append(te)
                trunc.append(tr)
                if final is not None:
                    finals[first + j] = final
                if ep is not None:
                    episodes.append(ep)
            return rewards, term, trunc, finals, episodes
        if cmd == "state":
            return [slot_state(s) for s in slots]
        if cmd == "load":
            saved_slots, saved_obs, seed, steps = arg
            mismatched = []
            for j, (slot, saved) in enumerate(zip(slots, saved_slots)):
                i = first + j
                obs, exact = restore_slot(slot, saved, saved_obs[j],
                                          fresh_seed(seed, i, int(saved["num_actions"]) + steps))
                obs_buf[i] = obs
                if not exact:
                    mismatched.append(i)
            return mismatched
    except Exception as exc:
        exc._slot = j  # type: ignore[attr-defined]
        raise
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
    """fork on Linux (no re-import in each worker); spawn elsewhere (macOS, Windows)."""
    return "fork" if sys.platform.startswith("linux") else "spawn"


class AsyncEnvPool(VectorEnv):
    """``num_envs`` copies of one env in ``num_workers`` subprocesses (default: one per core,
    at most one per env). With a start method other than fork, ``make_env`` must pickle."""

    backend = "async"

    def __init__(self, make_env: Callable[[], gym.Env], num_envs: int, seed: int,
                 num_workers: int | None = None, context: str | None = None) -> None:
        self.seed = int(seed)
        self.num_envs = num_envs
        probe = make_env()  # spaces and the shared buffer's size, before any worker starts
        try:
            self.single_observation_space = probe.observation_space
            self.single_action_space = probe.action_space
            self.env_name = _env_name(probe)
            # the buffer takes what the env returns, which can differ from its space's dtype:
            # sync stacks the returned arrays, and async must hand the trainer the same
            first_obs = np.asarray(probe.reset(seed=self.seed)[0])
        finally:
            probe.close()
        shape, dtype = first_obs.shape, first_obs.dtype
        workers = min(num_envs, num_workers or os.cpu_count() or 1)
        ctx = mp.get_context(context or default_context())
        nbytes = int(np.prod((num_envs, *shape))) * dtype.itemsize
        self._shared = ctx.RawArray("B", max(nbytes, 1))
        self._obs_buf = np.frombuffer(self._shared, dtype=dtype, count=nbytes // dtype.itemsize
                                      ).reshape(num_envs, *shape)
        # contiguous blocks, so concatenating the workers' replies keeps env order
        sizes = [num_envs // workers + (w < num_envs % workers) for w in range(workers)]
        self._blocks: list[tuple[int, int]] = []
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        self._closed = False
        self._finalizer = weakref.finalize(self, _shutdown, self._procs, self._conns)
        first = 0
        try:
            for size in sizes:
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker, name=f"ppobr-env-{first}",
                    args=(child, make_env, first, size, self._shared, shape, dtype.str, num_envs,
                          os.getpid()),
                    daemon=True)
                proc.start()
                child.close()
                self._procs.append(proc)
                self._conns.append(parent)
                self._blocks.append((first, size))
                first += size
            self._gather()  # every worker built its envs
        except BaseException:
            self.close()
            raise
        self._started = False

    @property
    def worker_pids(self) -> list[int]:
        return [p.pid for p in self._procs]

    # ---- the protocol ------------------------------------------------------------------
    def _send(self, cmd: str, args: list[Any]) -> None:
        if self._closed:
            raise EnvWorkerError(f"the async pool of {self.env_name} is closed")
        for w, (conn, arg) in enumerate(zip(self._conns, args)):
            try:
                conn.send((cmd, arg))
            except (OSError, ValueError):
                self._died(w)

    def _gather(self) -> list[Any]:
        out, error = [], None
        for w, conn in enumerate(self._conns):
            try:
                status, payload = conn.recv()
            except (EOFError, OSError):
                self._died(w)
            if status == "error" and error is None:
                error = payload
            out.append(payload)
        if error is not None:
            index, msg, tb = error
            self.close()
            raise EnvWorkerError(f"env {index} ({self.env_name}) raised in its worker process: "
                                 f"{msg}\n--- worker traceback ---\n{tb}")
        return out

    def _died(self, w: int) -> None:
        first, size = self._blocks[w]
        proc = self._procs[w]
        proc.join(timeout=1.0)
        code = proc.exitcode
        self.close()
        raise EnvWorkerError(f"the worker process of envs {first}..{first + size - 1} "
                             f"({self.env_name}) died (exit code {code})")

    def _call(self, cmd: str, args: list[Any] | None = None) -> list[Any]:
        self._send(cmd, args if args is not None else [None] * len(self._conns))
        return self._gather()

    # ---- VectorEnv -----------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        self._call("reset", [self.seed] * len(self._conns))
        self._started = True
        return self._obs_buf.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        self.step_async(actions)
        return self.step_wait()

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        self._send("step", [actions[f:f + n] for f, n in self._blocks])

    def step_wait(self) -> StepResult:
        replies = self._gather()
        rewards, term, trunc, finals, episodes = [], [], [], {}, []
        for r, te, tr, fin, eps in replies:
            rewards += r
            term += te
            trunc += tr
            finals.update(fin)
            episodes += eps
        return StepResult(self._obs_buf.copy(), np.asarray(rewards, np.float64),
                          np.asarray(term, bool), np.asarray(trunc, bool), finals, episodes)

    def state_dict(self) -> dict[str, Any]:
        if not self._started:
            raise RuntimeError("AsyncEnvPool.state_dict() before reset()")
        slots = [s for block in self._call("state") for s in block]
        return {"backend": self.backend, "seed": self.seed, "slots": slots,
                "obs": self._obs_buf.copy()}

    def load_state_dict(self, state: dict[str, Any]) -> np.ndarray:
        """Rebuild every env's current episode, as the sync pool does; return the observations."""
        saved_slots = state["slots"]
        if len(saved_slots) != self.num_envs:
            raise ValueError(f"checkpoint has {len(saved_slots)} envs, this run has {self.num_envs}")
        obs = np.asarray(state["obs"])
        steps = int(state.get("steps", 0))  # set by envpool's checkpoints: nothing to replay
        replies = self._call("load", [(saved_slots[f:f + n], obs[f:f + n], self.seed, steps)
                                      for f, n in self._blocks])
        warn_fresh_episodes([i for block in replies for i in block], state)
        self._started = True
        return self._obs_buf.copy()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._finalizer()
