"""Env families as objects (ppobr.families): which family each env is, what each carries, that a
new family is one object and one preset row, and that no trainer module tests for a family."""

from __future__ import annotations

import io
import tokenize
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from ppobr import families
from ppobr.families import ENV_FAMILIES, EnvFamily, find_family, make_plain
from ppobr.ppo.envs import env_family, env_family_of

ROOT = Path(__file__).resolve().parents[1]

BOX = spaces.Box(-1.0, 1.0, (2,), np.float32)


@pytest.mark.parametrize("env_id, family, discrete_row, box_row", [
    ("ALE/Pong-v5", "atari", "atari", "atari"),
    ("Hopper-v5", "mujoco", "mujoco", "mujoco"),
    ("LunarLander-v3", "box2d", "box2d", "mujoco"),
    ("CarRacing-v3", "box2d", "box2d", "mujoco"),
    ("CartPole-v1", "classic", "classic", "mujoco"),
    ("FrozenLake-v1", "classic", "classic", "mujoco"),
])
def test_each_env_is_found_in_its_family_with_the_preset_rows_of_before(env_id, family, discrete_row, box_row):
    """The rows are the rule the trainer had before families were objects: Atari by id, MuJoCo
    always, Box actions elsewhere take the mujoco row."""
    if env_id.startswith("ALE/"):
        fam = find_family(env_id)  # known by its id alone, before any lookup
        if _have("ale_py"):
            assert env_family(env_id) is fam
    else:
        fam = env_family(env_id)
    assert fam.name == family
    assert fam.preset_for(spaces.Discrete(3)) == discrete_row
    assert fam.preset_for(BOX) == box_row


def _have(module: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module) is not None


def test_an_env_from_elsewhere_is_generic_and_builds_from_its_spaces():
    class Script(gym.Env):  # a factory's env: no spec, a module outside Gymnasium
        observation_space = spaces.Dict({"pos": BOX, "cell": spaces.Discrete(4)})
        action_space = spaces.Discrete(2)

    fam = env_family_of(Script())
    assert fam is ENV_FAMILIES[-1] and fam.name == "generic"
    assert (fam.network, fam.obs_dtype, fam.make) == ("spaces", None, make_plain)
    assert fam.preset_for(Script.action_space) == "classic" and fam.preset_for(BOX) == "mujoco"
    assert not fam.wants_accelerator(False) and fam.wants_accelerator(True)  # images still take a GPU


def test_the_atari_family_carries_everything_the_flag_did():
    atari = find_family("BreakoutNoFrameskip-v4")
    assert atari is find_family("ALE/Pong-v5") and atari.name == "atari"
    assert atari.obs_dtype is np.uint8 and atari.network == "nature_cnn"
    assert atari.accelerator and atari.wants_accelerator(False)
    assert not atari.populations and atari.register is not None
    assert atari.make is families.make_atari
    assert atari.envpool is not None and atari.envpool.frame_skip == 4 and atari.envpool.id_prefix == "ALE/"
    assert all(f.envpool is None and f.populations for f in ENV_FAMILIES if f is not atari)


def test_a_family_naming_a_missing_preset_row_is_refused_in_one_line():
    with pytest.raises(ValueError, match=r"env family 'toy': preset 'nope' is no row of ppobr.presets.PRESETS"):
        EnvFamily("toy", "", lambda env_id, entry: False, preset="nope")


def test_the_runner_trains_a_family_without_populations_alone(monkeypatch):
    from types import SimpleNamespace

    from ppobr.experiments.runner import population_key

    def spec(env):
        task = SimpleNamespace(kind="gym", env=env, name=env)
        return SimpleNamespace(task=task, command=lambda run: ["ppobr", "train", "--env", env, "--seed", "1"])

    assert population_key(spec("CartPole-v1")) is not None
    assert population_key(spec("ALE/Pong-v5")) is None


def test_a_new_family_is_one_object_and_one_preset_row(monkeypatch, tmp_path):
    """Register an env, add a preset row and a family with its own preprocessing: the trainer
    takes the row, builds every env copy through the family's make, and the network from the
    spaces, with no change anywhere else."""
    from ppobr import presets
    from ppobr.ppo import PPOConfig, PPOTrainer

    gym.register("ToyPole-v0", entry_point="gymnasium.envs.classic_control.cartpole:CartPoleEnv",
                 max_episode_steps=200)
    monkeypatch.setitem(presets.PRESETS, "toy", {**presets.PRESETS["classic"], "num_envs": 3, "num_steps": 16,
                                                 "total_timesteps": 2 * 48, "learning_rate": 1e-3})
    made: list[str] = []

    def make_toy(env_id, env_kwargs, render_mode=None, sticky_actions=False):
        made.append(env_id)
        return gym.wrappers.TransformReward(make_plain(env_id, env_kwargs, render_mode), lambda r: 0.5 * r)

    toy = EnvFamily("toy", "a test family", lambda env_id, entry: env_id.startswith("ToyPole"), preset="toy",
                    make=make_toy)
    monkeypatch.setattr(families, "ENV_FAMILIES", (toy, *ENV_FAMILIES))
    try:
        trainer = PPOTrainer(PPOConfig(env="ToyPole-v0", run_dir=None, progress=False, tensorboard=False,
                                       vector_env="sync"))
        try:
            assert trainer.family is toy
            assert trainer.cfg.preset == "toy" and trainer.cfg.num_envs == 3 and trainer.cfg.learning_rate == 1e-3
            assert len(made) >= 1 + 3  # the probe, then each env copy
            rows = trainer.train()
            assert len(rows) == 2
            assert trainer.cfg.update_path == "fast"  # a flat Box: the built-in MLP from the spaces
        finally:
            trainer.close()
        assert find_family("CartPole-v1", "gymnasium.envs.classic_control.cartpole").name == "classic"
    finally:
        gym.registry.pop("ToyPole-v0", None)


def test_no_trainer_module_tests_for_a_family():
    """What differs between families is the family object's data: no module of the single-agent
    trainer names Atari in its code (comments and strings aside) or compares a family's name."""
    found = []
    for f in sorted((ROOT / "ppobr" / "ppo").glob("*.py")):
        toks = list(tokenize.generate_tokens(io.StringIO(f.read_text()).readline))
        for i, t in enumerate(toks):
            if t.type == tokenize.NAME and "atari" in t.string.lower():
                found.append(f"{f.name}:{t.start[0]}: {t.string}")
            if t.type == tokenize.NAME and t.string == "name" and i and toks[i - 1].string == "." \
                    and i > 1 and toks[i - 2].string == "family":
                found.append(f"{f.name}:{t.start[0]}: family.name")
    assert not found, found


def test_an_atari_run_evaluates_through_its_family(tmp_path):
    """The family reaches evaluation too: load_policy rebuilds the Nature CNN from the family
    and predict takes the raw uint8 frames of the family's preprocessing."""
    pytest.importorskip("ale_py")
    from ppobr.ppo import PPOConfig, PPOTrainer, load_policy
    from ppobr.ppo.networks import NatureCNNActorCritic

    cfg = PPOConfig(env="ALE/Pong-v5", num_envs=2, num_steps=16, update_epochs=1, num_minibatches=2,
                    total_timesteps=32, run_dir=str(tmp_path / "pong"), progress=False, tensorboard=False,
                    vector_env="sync", device="cpu")
    trainer = PPOTrainer(cfg)
    try:
        assert trainer.family.name == "atari" and isinstance(trainer.net, NatureCNNActorCritic)
        assert trainer.cfg.update_path == "autograd"
        trainer.train()
    finally:
        trainer.close()
    policy = load_policy(tmp_path / "pong")
    assert policy.family is find_family("ALE/Pong-v5") and isinstance(policy.net, NatureCNNActorCritic)
    frames = np.zeros((4, 84, 84), np.uint8)
    action = policy.predict(frames)
    assert policy.action_space.contains(int(action))
    assert policy.predict(np.stack([frames, frames])).shape == (2,)
    # a whole Pong episode is too long for a test; the env evaluation builds is the family's
    env = policy.env_source.factory()()
    try:
        assert env.observation_space.dtype == np.uint8 and env.observation_space.shape == (4, 84, 84)
    finally:
        env.close()


# ---------------------------------------------------------------------------- multi-agent families
@pytest.mark.parametrize("env_path, family", [
    ("mpe2.simple_spread_v4", "mpe"),
    ("mpe2.simple_adversary_v3", "mpe"),
    ("pettingzoo.mpe.simple_v3", "mpe"),
    ("pettingzoo.sisl.multiwalker_v9", "sisl"),
    ("pettingzoo.butterfly.knights_archers_zombies_v10", "butterfly"),
    ("pettingzoo.butterfly.pistonball_v6:parallel_env", "butterfly"),
    ("ppobr.marl.toy", "default"),
    ("mymod.sisl.walker:make", "default"),  # the package, not a word in the path
    ("mpe2extra.foo", "default"),  # a prefix ends at a dot
])
def test_each_multi_agent_env_is_found_in_its_family_by_its_module(env_path, family):
    from ppobr.marl.families import find_marl_family

    assert find_marl_family(env_path).name == family
    assert find_marl_family(env_path).preset == family  # today each family has the row of its name


def test_the_multi_agent_rows_are_the_ones_of_before():
    """The refactor moved no number: MPE's gamma and fresh-env rule, the shared settings elsewhere,
    filled into a config whose fields are left unset, and an explicit --preset still wins."""
    from ppobr.marl.config import MARLConfig

    base = dict(num_envs=8, num_steps=128, learning_rate=7e-4, update_epochs=4, num_minibatches=4,
                ent_coef=0.01, gamma=0.99, gae_lambda=0.95, clip_coef=0.2, fresh_env_per_episode=True)
    want = {"mpe": {**base, "gamma": 0.95, "fresh_env_per_episode": False}, "sisl": base, "butterfly": base,
            "default": base}
    for env, row in [("mpe2.simple_spread_v4", "mpe"), ("pettingzoo.sisl.multiwalker_v9", "sisl"),
                     ("pettingzoo.butterfly.pistonball_v6", "butterfly"), ("ppobr.marl.toy", "default")]:
        cfg = MARLConfig(env=env).resolved()
        assert cfg.preset == row and {k: getattr(cfg, k) for k in base} == want[row], env
    cfg = MARLConfig(env="mpe2.simple_spread_v4", preset="sisl").resolved()
    assert (cfg.preset, cfg.gamma, cfg.fresh_env_per_episode) == ("sisl", 0.99, True)


def test_a_multi_agent_family_naming_a_missing_row_is_refused_in_one_line():
    from ppobr.marl.families import MARLFamily

    with pytest.raises(ValueError, match=r"family 'toy': preset 'nope' is no row of ppobr.presets.MARL_PRESETS"):
        MARLFamily("toy", "", ("toy",), preset="nope")
    with pytest.raises(ValueError, match=r"packages is a tuple"):
        MARLFamily("toy", "", "toy", preset="default")


def test_a_new_multi_agent_family_is_one_object_and_one_preset_row(monkeypatch):
    """A family for ppobr.marl.toy with its own row: the trainer resolves to the row and trains
    on it, with no change anywhere else (the --preset choices are the rows, read at import)."""
    from ppobr import presets
    from ppobr.marl import MARLConfig, MARLTrainer
    from ppobr.marl import families as marl_families
    from ppobr.marl.families import MARL_ENV_FAMILIES, MARLFamily

    monkeypatch.setitem(presets.MARL_PRESETS, "cue", {**presets.MARL_PRESETS["default"], "num_envs": 3,
                                                      "num_steps": 16, "learning_rate": 1e-3, "gamma": 0.9})
    cue = MARLFamily("cue", "the toy cue env", ("ppobr.marl",), preset="cue")
    monkeypatch.setattr(marl_families, "MARL_ENV_FAMILIES", (cue, *MARL_ENV_FAMILIES))
    trainer = MARLTrainer(MARLConfig(env="ppobr.marl.toy", total_timesteps=2 * 48, num_minibatches=2,
                                     run_dir=None, progress=False, tensorboard=False))
    try:
        c = trainer.cfg
        assert (c.preset, c.num_envs, c.num_steps, c.learning_rate, c.gamma) == ("cue", 3, 16, 1e-3, 0.9)
        assert len(trainer.train()) == 2
    finally:
        trainer.close()
    assert marl_families.find_marl_family("mpe2.simple_spread_v4").name == "mpe"
