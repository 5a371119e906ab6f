"""The multi-agent trainer on any spaces (issue 52 items 6 and 7): Dict observations, MultiDiscrete
actions, per-agent action masks, heterogeneous agents in space groups, images (pistonball) and
``--policy lstm`` with exact resume."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv

from ppobr.marl import MARLConfig, MARLTrainer
from ppobr.spaces import NoLegalActionError

TIME_KEYS = ("time_s", "steps_per_second", "schedule_time_s")


class MaskedEnv(ParallelEnv):
    """Two walkers (Dict observation: a phase and a target as Discrete entries, a Box of noise,
    an action mask; MultiDiscrete([3, 4]) actions) and, with ``scout``, a third agent of other
    spaces (a Box observation, Discrete(2)). A walker earns 1 for its first sub-action equal to
    the phase and 1 for its second equal to the target; both are always legal, and each other
    value is legal with probability 1/2. An illegal action raises: the trainer must never take one.
    ``empty_mask_at``: at that step walker_1's first sub-action has no legal value.
    ``image``: the walkers also see a 6x6 image of their phase. ``die_at``: walker_1 leaves the
    episode at that step. ``has_state``: ``state()`` is the walkers' phases and targets."""

    metadata = {"name": "masked_v0", "render_modes": []}
    NVEC = (3, 4)

    def __init__(self, scout: bool = False, max_cycles: int = 8, empty_mask_at: int | None = None,
                 die_at: int | None = None, has_state: bool = False, image: bool = False) -> None:
        self.has_state, self.image = has_state, image
        self.possible_agents = ["walker_0", "walker_1"] + (["scout"] if scout else [])
        self.max_cycles, self.empty_mask_at, self.die_at = max_cycles, empty_mask_at, die_at
        self._walker_obs = spaces.Dict({"phase": spaces.Discrete(3), "target": spaces.Discrete(4),
                                        "noise": spaces.Box(0.0, 1.0, (2,), np.float32),
                                        "action_mask": spaces.MultiBinary(sum(self.NVEC)),
                                        **({"view": spaces.Box(0, 255, (6, 6, 1), np.uint8)} if image else {})})
        self._walker_act = spaces.MultiDiscrete(list(self.NVEC))
        self._scout_obs = spaces.Box(-1.0, 1.0, (3,), np.float32)
        self._scout_act = spaces.Discrete(2)
        self.rng = np.random.default_rng()
        self.illegal = 0

    def observation_space(self, agent):
        return self._scout_obs if agent == "scout" else self._walker_obs

    def action_space(self, agent):
        return self._scout_act if agent == "scout" else self._walker_act

    def _observe(self):
        out = {}
        self.masks = {}
        for a in self.agents:
            if a == "scout":
                self.sign = self.rng.uniform(-1, 1, 3).astype(np.float32)
                out[a] = self.sign
                continue
            phase, target = int(self.rng.integers(3)), int(self.rng.integers(4))
            mask = (self.rng.random(7) < 0.5).astype(np.int8)
            mask[phase] = mask[3 + target] = 1
            if a == "walker_1" and self.t == self.empty_mask_at:
                mask[:3] = 0
            self.masks[a] = (phase, target, mask)
            out[a] = {"phase": phase, "target": target, "noise": self.rng.random(2).astype(np.float32),
                      "action_mask": mask}
            if self.image:
                out[a]["view"] = np.full((6, 6, 1), 40 * phase, np.uint8)
        return out

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents, self.t = list(self.possible_agents), 0
        return self._observe(), {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        rew, term, trunc = {}, {}, {}
        for a in self.agents:
            act = actions[a]
            if a == "scout":
                rew[a] = float(int(act) == int(self.sign[0] > 0))
            else:
                phase, target, mask = self.masks[a]
                a0, a1 = (int(x) for x in np.asarray(act).reshape(-1))
                if not (mask[a0] and mask[3 + a1]):
                    self.illegal += 1
                    raise AssertionError(f"{a} took illegal action {(a0, a1)} under mask {mask}")
                rew[a] = float(a0 == phase) + float(a1 == target)
            term[a] = a == "walker_1" and self.t == self.die_at
            trunc[a] = self.t >= self.max_cycles and not term[a]
        self.agents = [a for a in self.agents if not (term[a] or trunc[a])]
        obs = self._observe()
        return obs, rew, term, trunc, {a: {} for a in rew}

    def state(self):
        if not self.has_state:
            raise NotImplementedError
        return np.array([v for a in ("walker_0", "walker_1") if a in self.masks for v in self.masks[a][:2]]
                        + [0.0] * (4 - 2 * sum(a in self.masks for a in ("walker_0", "walker_1"))), np.float32)

    def close(self):
        pass


def _cfg(tmp_path=None, **kw) -> MARLConfig:
    base = dict(env="unused", seed=3, run_dir=None if tmp_path is None else str(tmp_path), progress=False,
                tensorboard=False, num_envs=2, num_steps=32, num_minibatches=2, total_timesteps=2 * 32 * 4)
    return MARLConfig(**{**base, **kw})


def _train(cfg: MARLConfig, env_fn=MaskedEnv, **kw):
    trainer = MARLTrainer(cfg, env_fn=env_fn, **kw)
    try:
        rows = trainer.train()
    finally:
        trainer.close()
    return trainer, [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


def test_dict_observations_multidiscrete_actions_and_masks_never_take_an_illegal_action():
    trainer, rows = _train(_cfg(total_timesteps=2 * 32 * 12, learning_rate=3e-3))
    assert trainer.groups is not None and len(trainer.groups) == 1  # the two walkers share
    assert all(math.isfinite(r["entropy"]) for r in rows)
    first = np.mean([r["episode_return_mean"] for r in rows[:2]])
    last = np.mean([r["episode_return_mean"] for r in rows[-2:]])
    assert last > first + 1.0, (first, last)  # it learns (an illegal action would have raised)


def test_entropy_and_phi_are_measured_over_the_legal_actions():
    trainer = MARLTrainer(_cfg(), env_fn=MaskedEnv)
    try:
        ro = trainer.collect()
        group = trainer.groups[0]  # stored: agent_id, noise (2), phase, target, then the mask (7)
        masks = group.plan.layout.masks(ro.obs.numpy().reshape(-1, group.size))
        by_hand = np.log(masks[:, :3].sum(1)) + np.log(masks[:, 3:].sum(1))
        assert trainer.agent_max_entropy(ro, 0) == pytest.approx(by_hand.reshape(-1, 2)[:, 0].mean(), rel=1e-5)
        assert trainer.agent_max_entropy(ro, 0) < math.log(3) + math.log(4)
        assert float(ro.ent.max()) <= max(by_hand) + 1e-5  # entropy over the legal actions only
    finally:
        trainer.close()


@pytest.mark.parametrize("policy", ["auto", "lstm"])
def test_the_update_sees_the_rollouts_masks_and_states(policy):
    """Every stored action is legal under its stored mask, and the update's forward over the
    batch (whole sequences from the stored initial state for the LSTM) gives back the rollout's
    log-probs and values: masks and recurrent states are the same in the rollout and the update."""
    trainer = MARLTrainer(_cfg(policy=policy, num_steps=16), env_fn=lambda: MaskedEnv(die_at=5, scout=True))
    try:
        ro = trainer.collect()
        walkers = trainer.groups[0]
        obs, act, alive = ro.obs.numpy(), ro.act.numpy(), ro.alive.numpy()
        masks = walkers.plan.layout.masks(obs[..., :2, : walkers.size])  # [T, E, 2, 7]
        a0, a1 = act[..., :2, 0].astype(int), act[..., :2, 1].astype(int)
        legal = np.take_along_axis(masks[..., :3], a0[..., None], -1)[..., 0] & \
            np.take_along_axis(masks[..., 3:], a1[..., None], -1)[..., 0]
        assert legal[alive[..., :2]].all()
        T, E, A = ro.logp.shape
        batch = {"obs": ro.obs.reshape(T * E, A, -1), "act": ro.act.reshape(T * E, A, -1)}
        if policy == "lstm":
            batch = trainer.sequence_batch(batch, ro)
        with torch.no_grad():
            logp, _, value = trainer.agent.evaluate(batch)
        if policy == "lstm":
            logp, value = logp.transpose(0, 1), value.transpose(0, 1)
        live = ro.alive.reshape(T, E, A)
        assert torch.allclose(logp.reshape(T, E, A)[live], ro.logp[live], atol=1e-5)
        assert torch.allclose(value.reshape(T, E, A)[live], ro.value_norm[live], atol=1e-5)
    finally:
        trainer.close()


def test_a_state_with_no_legal_action_is_one_clear_error(capsys, tmp_path):
    with pytest.raises(NoLegalActionError, match="agent 'walker_1' .*allows no action for sub-action 0"):
        _train(_cfg(), env_fn=lambda: MaskedEnv(empty_mask_at=3))
    from ppobr.cli import main

    rc = main(["train-marl", "--env", "test_marl_spaces:MaskedEnv", "--env-kwargs", '{"empty_mask_at": 2}',
               "--num-envs", "1", "--num-steps", "8", "--num-minibatches", "1", "--total-timesteps", "16",
               "--no-progress", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("error:") and "allows no action" in err[0], err


def test_train_marl_evaluate_and_check_env_on_the_space_path(capsys, tmp_path):
    from ppobr.cli import main

    run = str(tmp_path / "r")
    assert main(["train-marl", "--env", "test_marl_spaces:MaskedEnv", "--env-kwargs", '{"scout": true}',
                 "--num-envs", "2", "--num-steps", "16", "--num-minibatches", "2", "--total-timesteps", "64",
                 "--policy", "lstm", "--lstm-hidden", "16", "--no-progress", "--run-dir", run]) == 0
    capsys.readouterr()
    assert main(["evaluate", run, "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "mean_return" in out
    assert main(["check-env", "test_marl_spaces:MaskedEnv", "--env-kwargs", '{"scout": true}', "--marl",
                 "--no-api-test"]) == 0  # PettingZoo's sampler wants a tuple of masks for a MultiDiscrete
    out = capsys.readouterr().out
    assert "group 0: walker_0, walker_1 - one network, shared by 2 agents" in out
    assert "group 1: scout - one network, its own" in out
    assert "action mask from obs['action_mask']" in out and "a categorical per entry" in out


def test_heterogeneous_agents_share_parameters_only_within_a_space_group():
    trainer, rows = _train(_cfg(total_timesteps=2 * 32 * 2), env_fn=lambda: MaskedEnv(scout=True))
    groups = trainer.groups
    assert [g.agents for g in groups] == [("walker_0", "walker_1"), ("scout",)]
    assert [g.with_id for g in groups] == [True, False]
    assert len(trainer.agent.actors) == 2
    assert rows[-1]["episode_return_mean/scout"] is not None
    alone, _ = _train(_cfg(total_timesteps=2 * 32, share_parameters=False), env_fn=lambda: MaskedEnv(scout=True))
    assert [g.agents for g in alone.groups] == [("walker_0",), ("walker_1",), ("scout",)]


def test_obs_keys_pick_each_agents_dict_entries():
    trainer = MARLTrainer(_cfg(obs_keys="phase,target"), env_fn=MaskedEnv)
    try:
        layout = trainer.groups[0].plan.layout
        assert layout.keys == ("agent_id", "phase", "target") and layout.mask_from == "obs"
    finally:
        trainer.close()
    with pytest.raises(ValueError, match="agent 'walker_0': --obs-keys: no observation key 'nope'"):
        MARLTrainer(_cfg(obs_keys="nope"), env_fn=MaskedEnv)


class UserNet(torch.nn.Module):
    """A user's own module (docs/spaces.md's protocol): the walkers' Dict entries or the scout's
    tensor in, (head, value) out."""

    def __init__(self, observation_space, action_space):
        super().__init__()
        from ppobr.spaces import build_encoder, head_size

        self.encoder = build_encoder(observation_space)  # drops the action mask: never an input
        self.body = torch.nn.Linear(self.encoder.out_dim, 16)
        self.head = torch.nn.Linear(16, head_size(action_space))
        self.value = torch.nn.Linear(16, 1)

    def forward(self, x):
        f = torch.tanh(self.body(self.encoder(x if isinstance(x, dict) else {"obs": x})))
        return self.head(f), self.value(f)


def test_a_users_policy_module_per_space_group_trains_resumes_and_evaluates(tmp_path):
    kw = dict(num_envs=2, num_steps=16, total_timesteps=2 * 16 * 4, checkpoint_every=2)
    trainer, straight = _train(_cfg(tmp_path / "a", **kw), env_fn=lambda: MaskedEnv(scout=True), policy=UserNet)
    assert [type(a.module).__name__ for a in trainer.agent.actors] == ["UserNet", "UserNet"]
    assert [g.with_id for g in trainer.groups] == [False, False]  # the module reads its own space
    assert json.loads((tmp_path / "a" / "config.json").read_text())["policy_fn"] == "test_marl_spaces:UserNet"
    half = MARLTrainer(_cfg(tmp_path / "b", **kw), env_fn=lambda: MaskedEnv(scout=True), policy=UserNet)
    try:
        half.train(max_iterations=2)
    finally:
        half.close()
    _train(_cfg(tmp_path / "b", resume=True, **kw), env_fn=lambda: MaskedEnv(scout=True))  # the recorded factory
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [{k: v for k, v in json.loads(x).items() if k not in TIME_KEYS} for x in lines] == straight
    from ppobr.marl.evaluate import evaluate_run

    result = evaluate_run(str(tmp_path / "a"), episodes=2, env_fn=lambda: MaskedEnv(scout=True))
    assert math.isfinite(result["mean_return"])
    with pytest.raises(ValueError, match="cannot apply to it"):
        MARLTrainer(_cfg(policy="lstm"), env_fn=MaskedEnv, policy=UserNet)


def test_mappo_needs_a_state_on_these_spaces():
    with pytest.raises(ValueError, match="needs the env's global state"):
        MARLTrainer(_cfg(algo="mappo"), env_fn=MaskedEnv)


@pytest.mark.parametrize("kw,message", [
    (dict(compile=True), "cannot honour --compile"),
    (dict(num_envs=3, num_minibatches=2), "must divide num_envs=3"),
])
def test_lstm_refuses_what_it_cannot_honour_in_one_line(kw, message):
    with pytest.raises(ValueError, match=message):
        MARLTrainer(_cfg(policy="lstm", **kw), env_fn=MaskedEnv)


def test_lstm_state_resets_at_episode_starts_and_after_death():
    trainer = MARLTrainer(_cfg(policy="lstm", num_envs=2, num_steps=16), env_fn=lambda: MaskedEnv(die_at=3))
    try:
        ro = trainer.collect()
        starts, alive = ro.starts.numpy(), ro.alive.numpy()
        assert starts[0].all()  # the first step of the run
        assert starts[8].all() and not starts[1:8, :, 0].any()  # 8-step episodes: a new one at t=8
        assert not alive[3:8, :, 1].any() and alive[:3, :, 1].all()  # walker_1 died at its 3rd step
        assert not starts[1:4, :, 1].any() and starts[4:8, :, 1].all()  # its memory ends with it
        assert ro.rstate0.shape == (2, 2, 2, 2, 64)
    finally:
        trainer.close()


@pytest.mark.parametrize("algo", ["ippo", "mappo"])
def test_lstm_resume_is_exact(tmp_path, algo):
    kw = dict(policy="lstm", algo=algo, num_envs=2, num_steps=12, total_timesteps=2 * 12 * 4, checkpoint_every=2,
              lstm_hidden=16)

    def make():
        return MaskedEnv(die_at=5, has_state=True)

    _, straight = _train(_cfg(tmp_path / "a", **kw), env_fn=make)
    trainer = MARLTrainer(_cfg(tmp_path / "b", **kw), env_fn=make)
    try:
        trainer.train(max_iterations=2)
    finally:
        trainer.close()
    _train(_cfg(tmp_path / "b", resume=True, **kw), env_fn=make)
    lines = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    resumed = [{k: v for k, v in json.loads(x).items() if k not in TIME_KEYS} for x in lines]
    assert len(resumed) == len(straight) == 4
    assert resumed == straight


def test_async_workers_step_the_packed_envs_as_sync_does():
    kw = dict(policy="lstm", num_envs=2, num_steps=16, total_timesteps=2 * 16 * 2, lstm_hidden=16)
    _, sync = _train(_cfg(vector_env="sync", **kw))
    trainer, rows = _train(_cfg(vector_env="async", **kw))
    assert trainer.cfg.vector_env == "async" and rows == sync


def test_a_small_image_in_a_dict_goes_through_the_cnn():
    trainer, rows = _train(_cfg(total_timesteps=2 * 32 * 2), env_fn=lambda: MaskedEnv(image=True))
    assert trainer.groups[0].plan.layout.has_image
    assert "ImageEncoder" in repr(trainer.agent)
    assert all(math.isfinite(r["policy_loss"]) for r in rows)


@pytest.mark.slow
def test_pistonball_images_short_run():
    pytest.importorskip("pettingzoo.butterfly.pistonball_v6")
    cfg = MARLConfig(env="pettingzoo.butterfly.pistonball", env_kwargs='{"n_pistons": 3, "max_cycles": 60}',
                     seed=1, run_dir=None, progress=False, tensorboard=False, num_envs=1, num_steps=64,
                     num_minibatches=2, update_epochs=1, total_timesteps=128, hidden_size=32)
    trainer = MARLTrainer(cfg)
    try:
        rows = trainer.train()
        assert trainer.spec.obs_dtype == "uint8"  # images stored as bytes
        assert trainer.groups[0].plan.layout.has_image and len(trainer.groups) == 1
    finally:
        trainer.close()
    assert len(rows) == 2 and all(math.isfinite(r["value_loss"]) for r in rows)
