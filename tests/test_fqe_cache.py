"""FQE follows the data it reads and resumes where it stopped (issue 29, item 5): its cache of π(s') after
``set_dataset``, after a circular buffer wraps and after a buffer grows; its optimizer and sampler saved."""

from __future__ import annotations

import copy

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq import BC
from sb3_bcq.evaluation import FQE
from tests.conftest import SMALL_NET, copy_rows, fill_random_buffer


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
