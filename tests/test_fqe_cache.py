"""FQE follows the data it reads and resumes where it stopped (issue 29, item 5): its cache of π(s') after
``set_dataset``, after a circular buffer wraps and after a buffer grows; its optimizer and sampler saved."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq import BC
from sb3_bcq.common import DatasetError
from sb3_bcq.evaluation import FQE
from tests.conftest import SMALL_NET, copy_rows, fill_random_buffer, synthetic_buffer


def policy_and_data() -> tuple[BC, ReplayBuffer]:
    data = fill_random_buffer("Pendulum-v1", 128, seed=1)
    policy = BC("MlpPolicy", "Pendulum-v1", replay_buffer=data, batch_size=32, policy_kwargs=SMALL_NET, seed=0)
    policy.learn(20)
    return policy, data


def cached_against_fresh(fqe: FQE) -> tuple[th.Tensor, th.Tensor]:
    """π(s') as FQE's training reads it, and π(s') computed now, at every row of the attached dataset."""
    fqe.train(1, 8)  # a training call syncs the dataset and fills the cache
    dataset = fqe._training_data(8)
    index = th.arange(len(dataset))
    rows = dataset.gather(index)
    used = fqe.next_actions(dataset, index, rows.next_observations)
    return used, fqe.evaluated(rows.next_observations)


def test_cache_follows_another_dataset_of_the_same_length() -> None:
    policy, data = policy_and_data()
    fqe = FQE(policy, data, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    fqe.learn(3)
    fqe.set_dataset(fill_random_buffer("Pendulum-v1", 128, seed=7))
    used, fresh = cached_against_fresh(fqe)
    th.testing.assert_close(used, fresh)


def test_cache_follows_a_circular_buffer_that_wraps_and_one_that_grows() -> None:
    policy, data = policy_and_data()
    buffer = ReplayBuffer(64, data.observation_space, data.action_space, device="cpu")
    copy_rows(data, buffer, range(48))
    fqe = FQE(policy, buffer, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    fqe.learn(3)
    copy_rows(data, buffer, range(48, 60))  # grows: 60 rows
    used, fresh = cached_against_fresh(fqe)
    assert len(used) == 60
    th.testing.assert_close(used, fresh)
    copy_rows(data, buffer, range(60, 64))  # full: 64 rows
    cached_against_fresh(fqe)
    copy_rows(data, buffer, range(64, 100))  # wraps: still 64 rows, the oldest 36 overwritten
    assert buffer.full
    used, fresh = cached_against_fresh(fqe)
    assert len(used) == 64
    th.testing.assert_close(used, fresh)


def test_a_resumed_fqe_matches_an_uninterrupted_one(tmp_path) -> None:
    policy, data = policy_and_data()
    whole = FQE(policy, data, batch_size=16, target_update_interval=7, policy_kwargs=SMALL_NET, seed=0)
    half = copy.deepcopy(whole)
    whole.learn(40)

    half.learn(20)
    half.save(tmp_path / "fqe.zip")
    resumed = FQE.load(tmp_path / "fqe.zip", policy=policy, replay_buffer=data)
    saved = half.critic.optimizer.state_dict()["state"]
    loaded = resumed.critic.optimizer.state_dict()["state"]
    assert saved.keys() == loaded.keys() and all(
        th.equal(saved[k]["exp_avg"], loaded[k]["exp_avg"]) and th.equal(saved[k]["step"], loaded[k]["step"])
        for k in saved
    )
    resumed.learn(20, reset_num_timesteps=False)
    assert resumed._n_updates == whole._n_updates == 40
    for ours, theirs in zip(resumed.policy.state_dict().values(), whole.policy.state_dict().values(), strict=True):
        th.testing.assert_close(ours, theirs, rtol=0, atol=0)


def test_every_optimizer_follows_the_learning_rate_schedule() -> None:
    from sb3_bcq import BCQ, VAEBC, DiscretizedDQN

    data = fill_random_buffer("Pendulum-v1", 64, seed=2)
    schedule = lambda progress: 1e-3 * progress  # noqa: E731 - SB3's schedules are callables of the progress left
    for cls, kwargs, n_optimizers in [
        (BCQ, {}, 4),
        (BCQ, {"variant": "clipped_double_q"}, 3),
        (BC, {}, 1),
        (VAEBC, {}, 1),
        (DiscretizedDQN, {}, 1),
    ]:
        model = cls("MlpPolicy", None, replay_buffer=data, learning_rate=schedule, batch_size=8, **kwargs)
        model.learn(4)
        # Every optimizer the policy holds, found in its modules rather than in the algorithm's own list.
        optimizers = {
            id(module.optimizer): module.optimizer
            for module in model.policy.modules()
            if isinstance(getattr(module, "optimizer", None), th.optim.Optimizer)
        }
        assert len(optimizers) == n_optimizers, (cls.__name__, kwargs)
        # The rate of the last step: progress remaining after 3 of 4 steps is 0.25.
        rates = {group["lr"] for optimizer in optimizers.values() for group in optimizer.param_groups}
        assert rates == {np.float64(1e-3 * 0.25)}, (cls.__name__, kwargs, rates)


# --- Edges the mutation run of issue 29 found untested ------------------------------------------------------------


def test_cache_and_estimates_span_more_than_one_chunk() -> None:
    """Datasets larger than one forward pass (4096 rows) are read chunk by chunk, each chunk its own rows."""
    from sb3_bcq.evaluation import fqe as fqe_module

    policy, _ = policy_and_data()
    data = fill_random_buffer("Pendulum-v1", fqe_module._CHUNK + 300, seed=3)
    fqe = FQE(policy, data, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    used, fresh = cached_against_fresh(fqe)
    assert len(used) == fqe_module._CHUNK + 300
    th.testing.assert_close(used, fresh)
    obs = data.observations[:, 0].astype(np.float64)  # float64 observations are read as float32
    values = fqe.q_values(obs)
    assert values.dtype == np.float64 and values.shape == (len(obs),)
    with th.no_grad():
        states = th.as_tensor(obs[-5:], dtype=th.float32)
        expected = fqe.policy.q_value(states, fqe.evaluated(states)).reshape(-1).numpy()
    np.testing.assert_allclose(values[-5:], expected, rtol=1e-6)
    assert fqe.q_values(obs[:0]).shape == (0,)
    estimate = fqe.estimate()
    assert estimate.gamma == 0.99 and estimate.n_pairs == len(obs)


def test_q_values_of_given_actions_in_two_dimensions() -> None:
    from gymnasium import spaces

    buffer = synthetic_buffer(spaces.Box(-np.inf, np.inf, (3,), np.float32), spaces.Box(-1.0, 1.0, (2,), np.float32))
    policy = BC("MlpPolicy", None, replay_buffer=buffer, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    fqe = FQE(policy, buffer, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    obs, actions = buffer.observations[:7, 0], buffer.actions[:7, 0]
    with th.no_grad():
        expected = fqe.policy.q_value(th.as_tensor(obs), th.as_tensor(actions)).reshape(-1).numpy()
    np.testing.assert_allclose(fqe.q_values(obs, actions), expected, rtol=1e-6)


def test_value_bounds_keep_zero_inside() -> None:
    from sb3_bcq.evaluation import value_bounds

    assert value_bounds(np.array([-1.0, -2.0]), 0.9) == pytest.approx((-20.0, 0.0))
    assert value_bounds(np.array([0.5, 2.0]), 0.9) == pytest.approx((0.0, 20.0))


def test_episode_starts_of_short_and_unfinished_buffers() -> None:
    from gymnasium import spaces

    from sb3_bcq.evaluation import episode_starts

    box = spaces.Box(-1.0, 1.0, (1,), np.float32)
    buffer = ReplayBuffer(10, box, box, device="cpu")
    assert episode_starts(buffer).dtype == np.int64 and len(episode_starts(buffer)) == 0
    buffer.add(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), [{}])
    np.testing.assert_array_equal(episode_starts(buffer), [0])  # one row, not yet ended: it starts an episode
    for done in (0, 1, 0, 0, 1):  # rows 1-5; the last filled row ends an episode, and nothing follows it yet
        buffer.add(np.zeros(1), np.zeros(1), np.zeros(1), np.zeros(1), np.array([done]), [{}])
    starts = episode_starts(buffer)
    np.testing.assert_array_equal(starts, [0, 3])
    assert starts.max() < buffer.pos


def test_fqe_settings_reach_the_model_and_bad_ones_are_refused(tmp_path) -> None:
    import gymnasium as gym

    policy, data = policy_and_data()
    policy.save(tmp_path / "bc.zip")
    fqe = FQE(str(tmp_path / "bc.zip"), data, env=gym.make("Pendulum-v1"), target_update_interval=1)
    assert fqe.evaluated_path == str(tmp_path / "bc.zip") and fqe.get_env() is not None
    assert (fqe.batch_size, fqe._stats_window_size, fqe.verbose) == (256, 100, 0)  # the defaults the docs name
    assert FQE(policy, data, tensorboard_log=str(tmp_path / "tb")).tensorboard_log == str(tmp_path / "tb")
    other = FQE(policy, data, stats_window_size=7, verbose=1, device="cpu")
    assert (other._stats_window_size, other.verbose, other.device.type) == (7, 1, "cpu")
    with pytest.raises(ValueError, match="target_update_interval must be positive, got 0"):
        FQE(policy, data, target_update_interval=0)
    # The env's bounds are the model's: data scaled from other bounds is refused, also for FQE.
    from gymnasium import spaces

    narrow = ReplayBuffer(128, data.observation_space, spaces.Box(0.3, 0.5, (1,), np.float32), device="cpu")
    copy_rows(data, narrow, range(128))
    with pytest.raises(DatasetError, match=r"low=\[0.3\]"):
        FQE(policy, narrow, env=gym.make("Pendulum-v1"))
    fqe.set_policy(policy, deterministic=False)
    assert fqe.deterministic is False and fqe.evaluated.deterministic is False


def test_a_non_finite_fqe_loss_is_named() -> None:
    policy, data = policy_and_data()
    fqe = FQE(policy, data, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    loss = fqe.critic_loss
    fqe.critic_loss = lambda batch, actions: (loss(batch, actions)[0] * np.nan, *loss(batch, actions)[1:])
    with pytest.raises(FloatingPointError, match="FQE: critic_loss became non-finite"):
        fqe.learn(2)


def test_fqe_load_passes_its_arguments_to_sb3(tmp_path, capsys) -> None:
    import gymnasium as gym

    policy, data = policy_and_data()
    FQE(policy, data, policy_kwargs=SMALL_NET).save(tmp_path / "fqe.zip")
    loaded = FQE.load(tmp_path / "fqe.zip", env=gym.make("Pendulum-v1"), custom_objects={"gamma": 0.5})
    assert loaded.gamma == 0.5 and loaded.get_env() is not None
    assert "SYSTEM INFO" not in capsys.readouterr().out
    FQE.load(tmp_path / "fqe.zip", print_system_info=True)
    assert "SYSTEM INFO" in capsys.readouterr().out
    with pytest.raises(ValueError, match=r"^FQE has no policy to evaluate: pass it to FQE"):
        loaded.predict(data.observations[:2, 0])


def test_a_discrete_fqe_built_from_its_env_alone(tmp_path) -> None:
    """The env decides the kind of action space when no dataset is given yet; the dataset comes later."""
    import gymnasium as gym

    from sb3_bcq import DiscreteBC

    env = gym.make("CartPole-v1")
    data = synthetic_buffer(env.observation_space, env.action_space)
    policy = DiscreteBC("MlpPolicy", env, replay_buffer=data, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    fqe = FQE(policy, env=env, batch_size=8, policy_kwargs=SMALL_NET)
    fqe.set_dataset(data)
    fqe.learn(3)
    assert fqe._n_updates == 3


def test_an_fqe_of_one_transition_estimates() -> None:
    policy, data = policy_and_data()
    one = ReplayBuffer(1, data.observation_space, data.action_space, device="cpu")
    copy_rows(data, one, range(1))
    fqe = FQE(policy, one, batch_size=1, policy_kwargs=SMALL_NET, seed=0)
    fqe.learn(2)
    estimate = fqe.estimate()
    assert estimate.n_pairs == 1 and estimate.n_initial_states == 1


def test_saved_models_hold_no_network_aliases_nor_caches(tmp_path) -> None:
    """The .zip's data holds settings; networks are in the policy's state, caches are rebuilt (not stored twice)."""
    from stable_baselines3.common.save_util import load_from_zip_file

    policy, data = policy_and_data()
    fqe = FQE(policy, data, batch_size=8, policy_kwargs=SMALL_NET, seed=0)
    fqe.learn(2)
    policy.learn(2)
    for model, path in ((fqe, tmp_path / "fqe.zip"), (policy, tmp_path / "bc.zip")):
        model.save(path)
        saved, _, _ = load_from_zip_file(path)
        unwanted = {"critic", "critic_target", "actor", "_next_actions", "_next_actions_key", "_source"}
        unwanted |= {"_checked_version", "_loss_names", "_dataset", "_dataset_generator", "replay_buffer"}
        assert not unwanted & set(saved), unwanted & set(saved)
