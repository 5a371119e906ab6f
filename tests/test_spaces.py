"""ppobr.spaces: what each space becomes (exact numbers for the pure pieces), and the trainer on
spaces beyond Box/Discrete (Dict and Tuple observations, images, Discrete observations, composite
actions, action masks, a user's own policy module) on stub envs and real third-party envs."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from torch import nn

from ppobr.errors import UnsupportedSpaceError
from ppobr.spaces import (
    ActionDistribution,
    ModulePolicy,
    NoLegalActionError,
    PolicyProtocolError,
    SpacesActorCritic,
    build_encoder,
    head_size,
    observation_layout,
    space_plan,
)
from ppobr.spaces.encoders import ImageEncoder, image_layout


def minigrid_like() -> spaces.Dict:
    return spaces.Dict({"image": spaces.Box(0, 255, (7, 7, 3), np.uint8), "direction": spaces.Discrete(4),
                        "mission": spaces.Text(20)})


# ---------------------------------------------------------------------------- observations
def test_image_rule():
    assert image_layout(spaces.Box(0, 255, (7, 7, 3), np.uint8)) == "hwc"
    assert image_layout(spaces.Box(0, 255, (4, 84, 84), np.uint8)) == "chw"
    assert image_layout(spaces.Box(0, 255, (84, 84), np.uint8)) == "hw"
    assert image_layout(spaces.Box(0, 1, (7, 7, 3), np.float32)) is None  # float pixels: flattened
    assert image_layout(spaces.Box(0, 255, (5, 1, 5), np.uint8)) is None  # smallest axis in the middle
    assert image_layout(spaces.Box(0, 10, (7, 7, 3), np.uint8)) is None  # not 0..255


def test_cnn_is_sized_to_the_image():
    small = ImageEncoder(spaces.Box(0, 255, (7, 7, 3), np.uint8))  # 7 -> 5 -> 3 -> 1, 64 channels
    assert [m.kernel_size for m in small.convs if isinstance(m, nn.Conv2d)] == [(3, 3)] * 3
    assert small.fc[0].in_features == 64 and small.out_dim == 256
    nature = ImageEncoder(spaces.Box(0, 255, (4, 84, 84), np.uint8))
    assert nature.fc[0].in_features == 64 * 7 * 7 and nature.out_dim == 512
    car = ImageEncoder(spaces.Box(0, 255, (96, 96, 3), np.uint8))
    assert car.fc[0].in_features == 64 * 8 * 8
    assert car(torch.zeros(2, 96, 96, 3, dtype=torch.uint8)).shape == (2, 512)


def test_a_text_key_is_refused_in_one_line_naming_the_key_and_obs_keys():
    with pytest.raises(UnsupportedSpaceError, match=r"'mission' is a Text space.*--obs-keys direction,image"):
        observation_layout(minigrid_like())
    with pytest.raises(ValueError, match="no observation key 'colour'"):
        observation_layout(minigrid_like(), "image,colour")
    with pytest.raises(ValueError, match="picks entries of a Dict or Tuple"):
        observation_layout(spaces.Box(-1, 1, (3,)), "image")


def test_packing_round_trip_and_what_each_leaf_becomes():
    layout = observation_layout(minigrid_like(), "image,direction")
    assert layout.keys == ("direction", "image") and layout.packed
    assert layout.store_dtype == np.uint8 and layout.store_shape == (1 + 147,)
    assert layout.continuous_keys == ()
    img = np.arange(147, dtype=np.uint8).reshape(7, 7, 3)
    packed = layout.pack({"image": img, "direction": 2, "mission": "get to the goal"})
    assert packed.dtype == np.uint8 and packed[0] == 2 and np.array_equal(packed[1:], img.reshape(-1))
    parts, mask = layout.unpack(torch.as_tensor(np.stack([packed, packed])))
    assert mask is None and parts["direction"].dtype == torch.int64 and parts["direction"].tolist() == [2, 2]
    assert torch.equal(parts["image"][1], torch.as_tensor(img))
    enc = build_encoder(layout)
    assert enc(parts).shape == (2, 4 + 256)


def test_one_hot_and_bits_exact_numbers():
    sp = spaces.Tuple((spaces.Discrete(3, start=1), spaces.MultiDiscrete([2, 3]), spaces.MultiBinary(2),
                       spaces.Box(-1, 1, (2,))))
    layout = observation_layout(sp)
    assert layout.keys == ("0", "1", "2", "3") and layout.store_dtype == np.float32
    assert layout.continuous_columns.tolist() == [5, 6]  # only the Box is normalised
    x = layout.pack((2, np.array([1, 2]), np.array([1, 0], np.int8), np.array([0.5, -0.25], np.float32)))
    feats = build_encoder(layout)(layout.unpack(torch.as_tensor(x)[None])[0])
    assert feats[0].tolist() == [0, 1, 0, 0, 1, 0, 0, 1, 1, 0, 0.5, -0.25]


# ---------------------------------------------------------------------------- actions
COMPOSITE = spaces.Dict({"move": spaces.Discrete(3), "aim": spaces.MultiDiscrete([2, 4]),
                         "flags": spaces.MultiBinary(2)})


def test_composite_max_entropy_is_the_sum_of_the_factors_maxima():
    dist = ActionDistribution(COMPOSITE)  # keys sorted: aim, flags, move
    assert [f.key for f in dist.factors] == ["aim", "flags", "move"]
    # by hand: MultiDiscrete [2, 4] -> log 2 + log 4; two bits -> 2 log 2; Discrete(3) -> log 3
    hand = math.log(2) + math.log(4) + 2 * math.log(2) + math.log(3)
    assert dist.max_entropy() == pytest.approx(hand, abs=1e-12)
    assert hand == pytest.approx(4.564348191467836, abs=1e-12)
    # the uniform policy (zero logits) reaches it, and its entropy is the sum over factors
    head = torch.zeros(1, dist.head_size)
    actions = dist.sample(head, None)
    logp, ent = dist.log_prob_entropy(head, None, actions)
    assert ent.item() == pytest.approx(hand, abs=1e-5) and logp.item() == pytest.approx(-hand, abs=1e-5)
    assert ActionDistribution(spaces.Tuple((spaces.Discrete(2), spaces.Box(-1, 1, (2,))))).max_entropy() is None


def test_composite_log_prob_exact_numbers():
    dist = ActionDistribution(COMPOSITE)
    # head columns: aim (2 + 4 logits), flags (2 logits), move (3 logits)
    head = torch.tensor([[0.0, math.log(3), 0, 0, 0, math.log(2), 0.0, math.log(4), math.log(2), 0, 0]])
    action = torch.tensor([[1.0, 3.0, 1.0, 1.0, 0.0]])  # aim = (1, 3), flags = (1, 1), move = 0
    logp, _ = dist.log_prob_entropy(head, None, action)
    # aim: 3/4 and 2/5; flags: sigmoid(0) = 1/2, sigmoid(log 4) = 4/5; move: 2/4
    want = math.log(3 / 4) + math.log(2 / 5) + math.log(1 / 2) + math.log(4 / 5) + math.log(2 / 4)
    assert logp.item() == pytest.approx(want, abs=1e-6)
    env_action = dist.env_action(action[0].numpy())
    assert env_action["move"] == 0 and env_action["aim"].tolist() == [1, 3] and env_action["flags"].tolist() == [1, 1]
    assert COMPOSITE.contains(env_action)


def test_box_and_start_offsets_reach_the_env_clipped_and_shifted():
    sp = spaces.Tuple((spaces.Discrete(3, start=-1), spaces.Box(-1, 1, (2,))))
    dist = ActionDistribution(sp)
    a = dist.env_action(np.array([0.0, 3.0, -0.5], np.float32))
    assert a[0] == -1 and a[1].tolist() == [1.0, -0.5] and sp.contains(a)
    assert ActionDistribution(spaces.Discrete(4, start=2)).env_actions(np.array([0, 3])).tolist() == [2, 5]


# ---------------------------------------------------------------------------- masks
def test_masked_entropy_max_entropy_and_sampling_over_legal_actions():
    dist = ActionDistribution(spaces.MultiDiscrete([3, 2]))
    mask = torch.tensor([[True, False, True, True, True], [False, True, False, False, True]])
    head = torch.zeros(2, 5)
    torch.manual_seed(0)
    a = dist.sample(head.expand(4000, 2, 5), None, mask.expand(4000, 2, 5))
    assert set(a[:, 0, 0].tolist()) == {0, 2} and set(a[:, 1, 0].tolist()) == {1}
    logp, ent = dist.log_prob_entropy(head, None, a[0], mask)
    # state 0: 2 legal of 3, 2 of 2; state 1: 1 of 3, 1 of 2
    assert ent.tolist() == pytest.approx([math.log(2) + math.log(2), 0.0], abs=1e-6)
    assert dist.max_entropy(mask).tolist() == pytest.approx([2 * math.log(2), 0.0], abs=1e-6)
    assert torch.isfinite(logp).all()


class MaskedEnv(gym.Env):
    """Discrete(4) actions, of which the legal ones change each step; an illegal action raises.
    ``source``: "obs" (obs['action_mask']) or "env" (action_masks()). Reward 1 for action 3."""

    def __init__(self, source: str = "obs", empty_at: int | None = None) -> None:
        self.source, self.empty_at = source, empty_at
        box = spaces.Box(-1, 1, (2,), np.float32)
        self.observation_space = spaces.Dict({"obs": box, "action_mask": spaces.MultiBinary(4)}) \
            if source == "obs" else box
        self.action_space = spaces.Discrete(4)
        self.illegal = 0

    def _mask(self) -> np.ndarray:
        m = np.zeros(4, np.int8)
        if self.empty_at is not None and self.t >= self.empty_at:
            return m
        m[self.t % 4] = 1
        m[3 - self.t % 2] = 1
        return m

    def action_masks(self) -> np.ndarray:
        return self._mask().astype(bool)

    def _obs(self):
        x = np.array([self.t % 4 / 4, (self.t % 2) - 0.5], np.float32)
        return {"obs": x, "action_mask": self._mask()} if self.source == "obs" else x

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        if not self._mask()[int(action)]:
            raise AssertionError(f"illegal action {action} at t={self.t}")
        self.t += 1
        return self._obs(), float(action == 3), self.t >= 20, False, {}


@pytest.mark.parametrize("source", ["obs", "env"])
def test_mask_plan_and_no_legal_action(source):
    env = MaskedEnv(source)
    plan = space_plan(env.observation_space, env.action_space, env=env)
    assert plan.layout.mask_from == source and plan.wrapped and not plan.builtin_mlp
    wrapped = plan.wrap(env)
    obs, _ = wrapped.reset(seed=0)
    assert obs.shape == (2 + 4,) and obs[2:].tolist() == [1, 0, 0, 1]
    plan.check_masks(obs[None])
    empty = MaskedEnv(source, empty_at=0)
    obs, _ = space_plan(empty.observation_space, empty.action_space, env=empty).wrap(empty).reset(seed=0)
    with pytest.raises(NoLegalActionError, match="allows no action"):
        plan.check_masks(obs[None])


def test_a_mask_needs_a_categorical_action():
    env = MaskedEnv("env")
    with pytest.raises(UnsupportedSpaceError, match="no Discrete or MultiDiscrete part to mask"):
        space_plan(env.observation_space, spaces.Box(-1, 1, (2,)), env=env)


# ---------------------------------------------------------------------------- networks
class TinyPolicy(nn.Module):
    """A user-written module: its own encoding of a Dict observation, a shared trunk."""

    def __init__(self, observation_space, action_space):
        super().__init__()
        self.trunk = nn.Sequential(nn.Linear(147 + 4, 32), nn.ReLU())
        self.pi = nn.Linear(32, head_size(action_space))
        self.v = nn.Linear(32, 1)

    def forward(self, obs):
        x = torch.cat([obs["image"].flatten(1).float() / 255, nn.functional.one_hot(obs["direction"], 4).float()], 1)
        h = self.trunk(x)
        return self.pi(h), self.v(h)


def test_a_user_module_follows_the_protocol_and_a_broken_one_fails_at_construction():
    plan = space_plan(minigrid_like(), spaces.Discrete(7), "image,direction")
    pol = ModulePolicy(TinyPolicy(plan.observation_space, plan.action_space), plan.layout, plan.actions)
    obs = torch.zeros(5, *plan.layout.store_shape, dtype=torch.uint8)
    a, logp, v, ent = pol.act_value(obs)
    assert a.shape == (5,) and logp.shape == v.shape == ent.shape == (5,)
    assert ent[0].item() <= math.log(7) + 1e-6

    class Wrong(nn.Module):
        def forward(self, obs):
            return torch.zeros(obs["image"].shape[0], 3), torch.zeros(obs["image"].shape[0])

    with pytest.raises(PolicyProtocolError, match=r"head \(1, 3\).*the protocol is head \(1, 7\)"):
        ModulePolicy(Wrong(), plan.layout, plan.actions)
    with pytest.raises(PolicyProtocolError, match="must return a torch.nn.Module"):
        ModulePolicy(lambda x: x, plan.layout, plan.actions)


def test_builtin_network_of_any_space_has_the_asked_towers():
    plan = space_plan(spaces.Tuple((spaces.Discrete(5), spaces.Box(-1, 1, (3,)))), COMPOSITE)
    net = SpacesActorCritic(plan.layout, plan.actions, pi=(16,), vf=(8, 8), activation="relu")
    assert [m.out_features for m in net.actor if isinstance(m, nn.Linear)] == [16, plan.actions.head_size]
    assert [m.out_features for m in net.critic if isinstance(m, nn.Linear)] == [8, 8, 1]
    assert any(isinstance(m, nn.ReLU) for m in net.actor)
    obs = torch.as_tensor(np.stack([plan.layout.pack(plan.observation_space.sample()) for _ in range(3)]))
    logp, ent, v = net.evaluate(obs, net.act(obs))
    assert logp.shape == ent.shape == v.shape == (3,)


# ---------------------------------------------------------------------------- the trainer
def tiny(**kw):
    from ppobr.ppo import PPOConfig

    base = dict(num_envs=4, num_steps=32, num_minibatches=2, update_epochs=2, total_timesteps=4 * 32 * 3,
                progress=False, tensorboard=False, vector_env="sync")
    return PPOConfig(**{**base, **kw})


def train(cfg, max_iterations=None, **kw):
    from ppobr.ppo import PPOTrainer

    tr = PPOTrainer(cfg, **kw)
    try:
        rows = tr.train(max_iterations=max_iterations)
    finally:
        tr.close()
    return tr, rows


def register(name: str, entry: type) -> str:
    if name not in gym.registry:
        gym.register(name, entry_point=entry, max_episode_steps=50)
    return name


def test_minigrid_trains_with_obs_keys_and_resumes_exactly(tmp_path):
    pytest.importorskip("minigrid")
    import minigrid  # noqa: F401  (registers the envs)

    cfg = tiny(env="MiniGrid-Empty-5x5-v0", obs_keys="image,direction", checkpoint_every=1)
    full, rows = train(replace_cfg(cfg, run_dir=str(tmp_path / "full")))
    assert full.cfg.update_path == "autograd" and isinstance(full.net, SpacesActorCritic)
    assert full.net.encoder.layout.keys == ("direction", "image")
    assert all(math.isfinite(r["policy_loss"]) and r["entropy"] <= math.log(7) + 1e-6 for r in rows)
    import json

    assert json.loads((tmp_path / "full" / "config.json").read_text())["update_path"] == "autograd"
    # 2 iterations, then resume for the third: the packed observations replay and match
    part, _ = train(replace_cfg(cfg, run_dir=str(tmp_path / "part")), max_iterations=2)
    resumed, more = train(replace_cfg(cfg, run_dir=str(tmp_path / "part"), resume=True))
    keys = ("policy_loss", "value_loss", "entropy", "approx_kl", "epsilon")
    assert len(more) == 1 and all(more[0][k] == rows[2][k] for k in keys)


def replace_cfg(cfg, **kw):
    from dataclasses import replace

    return replace(cfg, **kw)


def test_a_text_key_in_the_cli_is_one_line_naming_the_key_and_obs_keys(tmp_path):
    pytest.importorskip("minigrid")
    import os
    import subprocess
    import sys

    code = ("import sys, minigrid; from ppobr.cli import main; "
            f"sys.exit(main(['train', '--env', 'MiniGrid-Empty-5x5-v0', '--run-dir', {str(tmp_path / 'r')!r}, "
            "'--no-progress']))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "PPOBR_DEBUG": ""})
    lines = [ln for ln in res.stderr.strip().splitlines() if ln.strip()]
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert "'mission'" in lines[0] and "--obs-keys direction,image" in lines[0]


def test_popgym_discrete_observation_is_one_hot_and_trains():
    pytest.importorskip("popgym")
    import popgym  # noqa: F401

    tr, rows = train(tiny(env="popgym-RepeatPreviousEasy-v0"))
    assert tr.plan.layout.leaves[0].kind == "discrete" and not tr.plan.layout.packed
    assert tr.plan.layout.store_dtype == np.int64 and len(rows) == 3
    assert rows[0]["entropy"] == pytest.approx(math.log(4), abs=1e-3)


class DictActionEnv(gym.Env):
    """Box observation, a Dict action of every kind; the env checks each action it gets."""

    action_space = spaces.Dict({"move": spaces.Discrete(3, start=1), "force": spaces.Box(-1, 1, (2,), np.float32),
                                "bits": spaces.MultiBinary(2), "pick": spaces.MultiDiscrete([2, 3])})
    observation_space = spaces.Box(-1, 1, (3,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), {}

    def step(self, action):
        assert self.action_space.contains(action), action
        r = float(action["move"] == 2) + float(sum(np.sum(v) for v in action.values()) > 2)
        return self.np_random.uniform(-1, 1, 3).astype(np.float32), r, False, False, {}


class AllDiscreteActionEnv(DictActionEnv):
    action_space = COMPOSITE


def test_dict_actions_reach_the_env_valid_and_phi_uses_the_right_rule():
    tr, rows = train(tiny(env=register("ppobr-test/DictAction-v0", DictActionEnv), normalize_obs=True))
    assert tr.plan.actions.composite and tr.plan.actions.action_dims == 1 + 2 + 2 + 2
    assert tr.max_entropy(np.zeros((1, 1, 3), np.float32)) is None  # a Box factor: the reference rule
    assert len(rows) == 3 and all(math.isfinite(r["entropy"]) for r in rows)
    tr2, rows2 = train(tiny(env=register("ppobr-test/AllDiscreteAction-v0", AllDiscreteActionEnv), total_timesteps=128))
    hand = math.log(2) + math.log(4) + 2 * math.log(2) + math.log(3)
    assert tr2.max_entropy(np.zeros((1, 1, 3), np.float32)) == pytest.approx(hand, abs=1e-12)
    assert rows2[0]["epsilon_phi"] == pytest.approx(rows2[0]["entropy"] / hand, rel=1e-6)


class HiddenMaskEnv(MaskedEnv):
    """The same env with no ``action_masks()`` method: nothing masks its actions."""

    action_masks = None

    def __init__(self):
        super().__init__("env")


class ObsMaskEnv(MaskedEnv):
    def __init__(self):
        super().__init__("obs")


class EnvMaskEnv(MaskedEnv):
    def __init__(self):
        super().__init__("env")


class EmptyMaskEnv(MaskedEnv):
    def __init__(self):
        super().__init__("obs", empty_at=5)


@pytest.mark.parametrize("entry, vector_env", [(ObsMaskEnv, "sync"), (EnvMaskEnv, "async")])
def test_masked_runs_never_take_an_illegal_action_and_phi_counts_legal_actions(entry, vector_env):
    tr, rows = train(tiny(env=register(f"ppobr-test/{entry.__name__}-v0", entry), total_timesteps=4 * 32 * 4,
                          vector_env=vector_env))  # async: the packed masks travel through shared memory
    # the env raises on an illegal action: four iterations ran, so none was taken
    assert len(rows) == 4 and tr.plan.layout.mask_from == ("obs" if entry is ObsMaskEnv else "env")
    # every state has 2 legal actions of 4: the maximum entropy is log 2, and the near-uniform
    # initial policy has phi near 1 (it would be 0.5 against log 4)
    assert tr.max_entropy(tr.next_obs[None]) == pytest.approx(math.log(2), abs=1e-6)
    assert rows[0]["entropy"] == pytest.approx(math.log(2), abs=1e-3)
    assert rows[0]["epsilon_phi"] > 0.99


def test_without_the_mask_the_same_env_gets_illegal_actions_and_no_legal_action_is_one_error():
    with pytest.raises(AssertionError, match="illegal action"):
        train(tiny(env=register("ppobr-test/HiddenMask-v0", HiddenMaskEnv)))
    with pytest.raises(NoLegalActionError, match="allows no action"):
        train(tiny(env=register("ppobr-test/EmptyMask-v0", EmptyMaskEnv)))


def test_a_user_written_policy_module_trains_through_autograd():
    pytest.importorskip("minigrid")
    import minigrid  # noqa: F401

    tr, rows = train(tiny(env="MiniGrid-Empty-5x5-v0", obs_keys="image,direction", total_timesteps=4 * 32 * 2),
                     policy=TinyPolicy)
    assert isinstance(tr.net, ModulePolicy) and isinstance(tr.net.module, TinyPolicy)
    assert tr.cfg.update_path == "autograd" and tr.cfg.policy.endswith(":TinyPolicy")
    assert len(rows) == 2 and all(math.isfinite(r["policy_loss"]) for r in rows)
    assert rows[1]["approx_kl"] > 0  # its parameters moved


def test_net_arch_and_activation_choose_the_network_and_the_update_path():
    from ppobr.learners import EagerLearner, StackedLearner
    from ppobr.ppo import PPOTrainer
    from ppobr.ppo.networks import MLPActorCritic

    def built(**kw):
        tr = PPOTrainer(tiny(env="CartPole-v1", **kw))
        tr.close()
        return tr

    tr = built(net_arch="pi=32;vf=16,16")
    assert isinstance(tr.net, MLPActorCritic) and isinstance(tr.learner, StackedLearner)
    assert [m.out_features for m in tr.net.critic if isinstance(m, nn.Linear)] == [16, 16, 1]
    assert tr.cfg.update_path == "fast"
    assert built(fast_update=False).cfg.update_path == "stacked"
    relu = built(activation="relu")
    assert isinstance(relu.learner, EagerLearner) and relu.cfg.update_path == "autograd"
    with pytest.raises(ValueError, match="net_arch"):
        tiny(net_arch="pi=32")


class MixedObsEnv(gym.Env):
    """A Dict observation with a continuous entry (uint8 counts, not an image) and a Discrete one."""

    observation_space = spaces.Dict({"counts": spaces.Box(0, 200, (2,), np.uint8), "cell": spaces.Discrete(5)})
    action_space = spaces.Discrete(2)

    def _obs(self):
        rng = self.np_random
        return {"counts": rng.integers(100, 200, 2).astype(np.uint8), "cell": int(rng.integers(5))}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._obs(), {}

    def step(self, action):
        return self._obs(), float(action), False, False, {}


def test_observation_normalisation_touches_continuous_entries_only():
    from ppobr.ppo import PPOTrainer

    tr = PPOTrainer(tiny(env=register("ppobr-test/MixedObs-v0", MixedObsEnv), normalize_obs=True))
    tr.close()
    layout = tr.plan.layout
    assert layout.keys == ("cell", "counts") and layout.store_dtype == np.float32  # a box column is never uint8
    assert tr.obs_norm.rms.mean.shape == (2,) and tr.obs_columns.tolist() == [1, 2]
    cell, counts = tr.next_obs[:, 0], tr.next_obs[:, 1:]
    assert np.array_equal(cell, np.round(cell)) and cell.min() >= 0 and cell.max() <= 4  # the index, as it is
    assert np.abs(counts).max() < 5  # normalised: raw counts are 100..199


def test_blackjack_tuple_observation_trains():
    tr, rows = train(tiny(env="Blackjack-v1"))
    assert tr.plan.layout.keys == ("0", "1", "2") and len(rows) == 3


def test_evaluate_and_predict_use_the_masks_and_the_packing(tmp_path):
    from ppobr.ppo.evaluate import evaluate_run, load_policy

    env_id = register("ppobr-test/EnvMaskEnv-v0", EnvMaskEnv)
    train(tiny(env=env_id, run_dir=str(tmp_path / "m"), total_timesteps=4 * 32 * 2))
    # the env raises on an illegal action: greedy and sampled evaluation episodes take none
    assert evaluate_run(str(tmp_path / "m"), episodes=2)["episodes"] == 2
    assert len(evaluate_run(str(tmp_path / "m"), episodes=2, deterministic=False)["returns"]) == 2
    pol = load_policy(tmp_path / "m")
    env = EnvMaskEnv()
    obs, _ = env.reset(seed=0)
    for _ in range(8):
        a = pol.predict(obs, deterministic=False, action_masks=env.action_masks())
        assert env.action_masks()[a]
        obs, *_ = env.step(a)
    train(tiny(env=register("ppobr-test/DictAction-v0", DictActionEnv), run_dir=str(tmp_path / "d"),
               total_timesteps=128))
    act = load_policy(tmp_path / "d").predict(np.zeros(3, np.float32))
    assert DictActionEnv.action_space.contains(act)


def test_a_policy_factory_with_a_path_resumes_and_loads_from_config_json(tmp_path):
    pytest.importorskip("minigrid")
    import json

    import minigrid  # noqa: F401

    from ppobr.ppo.evaluate import load_policy

    cfg = tiny(env="MiniGrid-Empty-5x5-v0", obs_keys="image,direction", run_dir=str(tmp_path / "r"))
    train(cfg, max_iterations=1, policy=TinyPolicy)
    path = json.loads((tmp_path / "r" / "config.json").read_text())["policy"]
    assert path == f"{TinyPolicy.__module__}:TinyPolicy"
    resumed, rows = train(replace_cfg(cfg, resume=True))  # no policy=: rebuilt from the recorded path
    assert isinstance(resumed.net.module, TinyPolicy) and [r["iteration"] for r in rows] == [2, 3]
    assert isinstance(load_policy(tmp_path / "r").net.module, TinyPolicy)
    with pytest.raises(ValueError, match="policy='nowhere:make'.*pass the factory itself again"):
        train(replace_cfg(cfg, run_dir=None, policy="nowhere:make"))


class MultiMaskEnv(gym.Env):
    """MultiDiscrete([3, 2]) actions masked per entry through action_masks(); an illegal one raises."""

    observation_space = spaces.Box(-1, 1, (1,), np.float32)
    action_space = spaces.MultiDiscrete([3, 2])

    def action_masks(self):
        return np.array([self.t % 3 != 0, self.t % 3 != 1, self.t % 3 != 2, self.t % 2 == 0, self.t % 2 == 1])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        m = self.action_masks()
        assert m[action[0]] and m[3 + action[1]], f"illegal action {action} at t={self.t}"
        self.t += 1
        return np.full(1, self.t % 3 / 3, np.float32), 0.0, self.t >= 12, False, {}


def test_multidiscrete_masks_per_entry_in_the_trainer():
    tr, rows = train(tiny(env=register("ppobr-test/MultiMask-v0", MultiMaskEnv)))
    assert len(rows) == 3  # the env raises on an illegal entry: none was taken
    # every state: 2 legal values of the first entry, 1 of the second
    assert tr.max_entropy(tr.next_obs[None]) == pytest.approx(math.log(2), abs=1e-6)
    assert rows[0]["entropy"] == pytest.approx(math.log(2), abs=1e-3)
