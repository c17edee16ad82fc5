"""Dataset sources, formats and the checks that reject data a model cannot train from."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.save_util import save_to_pkl

from sb3_bcq import BCQ
from sb3_bcq.common.buffers import DatasetError, TensorDataset, load_buffer, load_npz, save_npz
from tests.conftest import SMALL_NET, copy_rows, fill_random_buffer

FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def same_buffer(a: ReplayBuffer, b: ReplayBuffer) -> bool:
    return (
        all(np.array_equal(getattr(a, f), getattr(b, f)) and getattr(a, f).dtype == getattr(b, f).dtype for f in FIELDS)
        and (a.pos, a.full, a.buffer_size, a.n_envs) == (b.pos, b.full, b.buffer_size, b.n_envs)
        and a.observation_space == b.observation_space
        and a.action_space == b.action_space
    )


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v5"])
def test_npz_round_trip_is_lossless(env_id, tmp_path):
    buffer = fill_random_buffer(env_id, 60, n_envs=2)
    extras = {"qpos": np.arange(120.0).reshape(120, 1)}
    save_npz(buffer, tmp_path / "b.npz", extras=extras)
    loaded, loaded_extras = load_npz(tmp_path / "b.npz", with_extras=True)
    assert same_buffer(buffer, loaded)
    assert np.array_equal(loaded_extras["qpos"], extras["qpos"])
    assert not list(tmp_path.glob("*.tmp*"))  # the temporary file was renamed into place


def test_full_circular_buffer_round_trip(tmp_path):
    buffer = fill_random_buffer("Pendulum-v1", 30)
    small = ReplayBuffer(20, buffer.observation_space, buffer.action_space, device="cpu")
    copy_rows(buffer, small, range(30))
    assert small.full and small.pos == 10
    save_npz(small, tmp_path / "b.npz")
    assert same_buffer(small, load_npz(tmp_path / "b.npz"))


def test_sources_pkl_npz_folder(pendulum_buffer, tmp_path):
    save_to_pkl(tmp_path / "data" / "replay_buffer.pkl", pendulum_buffer)
    assert same_buffer(load_buffer(tmp_path / "data"), pendulum_buffer)
    assert same_buffer(load_buffer(str(tmp_path / "data" / "replay_buffer.pkl")), pendulum_buffer)
    save_npz(pendulum_buffer, tmp_path / "data" / "replay_buffer.npz")
    assert same_buffer(load_buffer(tmp_path / "data"), pendulum_buffer)  # the pickle-free file is preferred
    with pytest.raises(FileNotFoundError, match="neither"):
        load_buffer(tmp_path)
    with pytest.raises(FileNotFoundError, match="no dataset"):
        load_buffer(tmp_path / "missing.pkl")


def test_tensor_dataset_packs_rows_and_samples_with_its_generator(pendulum_buffer):
    dataset = TensorDataset(pendulum_buffer, th.device("cpu"), th.Generator().manual_seed(0))
    assert len(dataset) == 450
    batch = dataset.sample(450)
    rows = th.randint(0, 450, (450,), generator=th.Generator().manual_seed(0))
    picked = rows.numpy()
    pendulum_buffer.dones[picked[:5], 0] = 1.0  # real terminal states beside Pendulum's time-limit ends
    dataset = TensorDataset(pendulum_buffer, th.device("cpu"), th.Generator().manual_seed(0))
    batch = dataset.sample(450)
    b = pendulum_buffer
    terminal = b.dones[:450, 0] * (1.0 - b.timeouts[:450, 0])
    for name, column in (
        ("observations", b.observations[:450, 0]),
        ("actions", b.actions[:450, 0]),
        ("next_observations", b.next_observations[:450, 0]),
        ("rewards", b.rewards[:450, 0:1]),
        ("dones", terminal[:, None]),
    ):
        assert th.equal(getattr(batch, name), th.as_tensor(column[picked], dtype=th.float32)), name
    assert 0 < batch.dones.sum() < 450 and not th.equal(batch.observations, batch.next_observations)


def test_multi_env_buffer_is_flattened():
    buffer = fill_random_buffer("Pendulum-v1", 40, n_envs=3)
    dataset = TensorDataset(buffer, th.device("cpu"), th.Generator().manual_seed(0))
    assert len(dataset) == 120
    expected = th.as_tensor(buffer.observations[:40].reshape(120, 3))
    assert th.equal(dataset.data[:, :3], expected)


# --- bad input: a clear error at construction or at the start of learn() -------------------------------------------


def test_non_box_action_space_rejected(pendulum_buffer):
    with pytest.raises(ValueError, match=r"continuous \(Box\) action space"):
        BCQ("MlpPolicy", "CartPole-v1")


def test_shape_mismatch_names_both_shapes():
    buffer = fill_random_buffer("InvertedPendulum-v5", 20)
    with pytest.raises(DatasetError, match=r"shape \(4,\) but the env's observation space has shape \(3,\)"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=buffer)
    env = gym.make("Pendulum-v1")
    wide = ReplayBuffer(10, env.observation_space, gym.spaces.Box(-1, 1, (2,)), device="cpu")
    with pytest.raises(DatasetError, match=r"actions have shape \(2,\) but the env's action space has shape \(1,\)"):
        BCQ("MlpPolicy", env, replay_buffer=wide)


def test_empty_buffer_rejected_at_learn(pendulum_env):
    empty = ReplayBuffer(10, pendulum_env.observation_space, pendulum_env.action_space, device="cpu")
    model = BCQ("MlpPolicy", pendulum_env, replay_buffer=empty, policy_kwargs=SMALL_NET)  # may fill later
    with pytest.raises(DatasetError, match="empty"):
        model.learn(1)
    with pytest.raises(DatasetError, match="empty"):
        model.train(1, 1)


@pytest.mark.parametrize("field", ["observations", "rewards", "next_observations", "actions"])
def test_non_finite_values_named_with_count(pendulum_buffer, field):
    values = getattr(pendulum_buffer, field)
    values[3] = np.nan
    values[7] = np.inf
    count = int(np.size(values[3]) + np.size(values[7]))
    with pytest.raises(DatasetError, match=rf"{field} hold {count} non-finite"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)


def test_unscaled_actions_rejected(pendulum_buffer):
    pendulum_buffer.actions[:10] *= 2.0  # env units of Pendulum reach 2
    pendulum_buffer.actions[0] = 1.9
    with pytest.raises(DatasetError, match="scaled range"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)


def test_batch_larger_than_data(pendulum_buffer):
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, batch_size=451, policy_kwargs=SMALL_NET)
    with pytest.raises(DatasetError, match=r"batch_size=451 is larger than the dataset \(450 transitions\)"):
        model.learn(1)


def test_learn_without_dataset():
    model = BCQ("MlpPolicy", "Pendulum-v1", policy_kwargs=SMALL_NET)
    with pytest.raises(DatasetError, match="no dataset"):
        model.learn(1)


@pytest.mark.parametrize(
    "kwargs",
    [{"learning_starts": 100}, {"train_freq": 1}, {"action_noise": NormalActionNoise(np.zeros(1), np.ones(1))}],
)
def test_online_arguments_rejected(pendulum_buffer, kwargs):
    with pytest.raises(ValueError, match="mean nothing offline"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, **kwargs)


def test_memory_optimized_buffer_rejected(pendulum_env):
    buffer = ReplayBuffer(
        10,
        pendulum_env.observation_space,
        pendulum_env.action_space,
        optimize_memory_usage=True,
        handle_timeout_termination=False,
    )
    with pytest.raises(DatasetError, match="optimize_memory_usage"):
        BCQ("MlpPolicy", pendulum_env, replay_buffer=buffer)


def test_no_env_takes_spaces_from_the_dataset(pendulum_buffer):
    model = BCQ("MlpPolicy", None, replay_buffer=pendulum_buffer, policy_kwargs=SMALL_NET)
    assert model.observation_space == pendulum_buffer.observation_space
    model.learn(2)
    with pytest.raises(ValueError, match="needs an env or a replay_buffer"):
        BCQ("MlpPolicy", None)


def test_growing_buffer_sync_appends_new_rows_only(pendulum_buffer):
    growing = ReplayBuffer(300, pendulum_buffer.observation_space, pendulum_buffer.action_space, device="cpu")
    copy_rows(pendulum_buffer, growing, range(40))
    dataset = TensorDataset(growing, th.device("cpu"), th.Generator().manual_seed(0))
    packed = []
    original = dataset._pack
    dataset._pack = lambda start, stop: packed.append((start, stop)) or original(start, stop)
    copy_rows(pendulum_buffer, growing, range(40, 100))
    dataset.sync()
    assert th.equal(dataset.data, TensorDataset(growing, th.device("cpu"), th.Generator()).data)
    copy_rows(pendulum_buffer, growing, range(100, 350))  # wraps around: rows 0..49 are overwritten
    dataset.sync()
    assert packed == [(40, 100), (0, 300)]
    assert len(dataset) == 300
    reference = TensorDataset(growing, th.device("cpu"), th.Generator().manual_seed(0))
    assert th.equal(dataset.data, reference.data)


def test_vec_normalize_env_refused(pendulum_buffer):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    env = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]))
    model = BCQ("MlpPolicy", env, replay_buffer=pendulum_buffer, policy_kwargs=SMALL_NET)
    with pytest.raises(ValueError, match="cannot apply VecNormalize statistics"):
        model.learn(1)


# --------------------------------------------------------------------------------------------------------------------
# Files opened by what they are; damaged files named


def test_only_pkl_files_are_unpickled(pendulum_buffer, tmp_path):
    save_npz(pendulum_buffer, tmp_path / "data" / "replay_buffer.npz")
    (tmp_path / "data" / "provenance.json").write_text('{"env_id": "Pendulum-v1"}')
    # A provenance.json given by mistake is refused by its name, not handed to pickle.
    with pytest.raises(DatasetError, match=r"provenance\.json' is not a dataset file: expected a \.npz"):
        load_buffer(tmp_path / "data" / "provenance.json")
    # A pickle under another name is refused too, though it is a valid SB3 buffer pickle.
    with open(tmp_path / "buffer.bin", "wb") as handle:
        save_to_pkl(handle, pendulum_buffer)
    with pytest.raises(DatasetError, match=r"buffer\.bin' is not a dataset file"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=tmp_path / "buffer.bin")
    # A .pkl whose content is no pickle is refused before anything is unpickled.
    (tmp_path / "json.pkl").write_text('{"not": "a pickle"}')
    with pytest.raises(DatasetError, match=r"json\.pkl' is not a pickle"):
        load_buffer(tmp_path / "json.pkl")


def test_damaged_files_raise_dataset_errors_naming_file_and_problem(pendulum_buffer, tmp_path):
    save_npz(pendulum_buffer, tmp_path / "good.npz")
    with open(tmp_path / "good.pkl", "wb") as handle:
        save_to_pkl(handle, pendulum_buffer)
    good_npz, good_pkl = (tmp_path / "good.npz").read_bytes(), (tmp_path / "good.pkl").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(good_npz[: len(good_npz) // 3])
    with pytest.raises(DatasetError, match=r"truncated\.npz' is not a readable \.npz archive \(truncated"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=tmp_path / "truncated.npz")
    (tmp_path / "truncated.pkl").write_bytes(good_pkl[: len(good_pkl) // 3])
    with pytest.raises(DatasetError, match=r"truncated\.pkl' is damaged .*truncated"):
        load_buffer(tmp_path / "truncated.pkl")
    # Missing arrays, another format version, a wrong shape: each named.
    with np.load(tmp_path / "good.npz", allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    np.savez(tmp_path / "missing.npz", **{k: v for k, v in arrays.items() if k not in ("rewards", "timeouts")})
    with pytest.raises(DatasetError, match=r"missing\.npz' is damaged: it lacks the arrays rewards, timeouts"):
        load_npz(tmp_path / "missing.npz")
    header = json.loads(str(arrays["header"]))
    np.savez(tmp_path / "v2.npz", **{**arrays, "header": np.array(json.dumps({**header, "version": 2}))})
    with pytest.raises(DatasetError, match=r"v2\.npz' is of format version 2; this sb3_bcq reads version 1"):
        load_npz(tmp_path / "v2.npz")
    np.savez(tmp_path / "shape.npz", **{**arrays, "actions": arrays["actions"][:, :, :0]})
    with pytest.raises(DatasetError, match=r"shape\.npz' is damaged: its actions have shape"):
        load_npz(tmp_path / "shape.npz")
    np.savez(tmp_path / "other.npz", numbers=np.arange(3))
    with pytest.raises(DatasetError, match=r"other\.npz' is not an sb3_bcq replay buffer file"):
        load_npz(tmp_path / "other.npz")
    # A valid pickle of something else.
    with open(tmp_path / "dict.pkl", "wb") as handle:
        save_to_pkl(handle, {"a": 1})
    with pytest.raises(DatasetError, match=r"dict\.pkl' holds a dict, not an SB3 ReplayBuffer"):
        load_buffer(tmp_path / "dict.pkl")
    assert load_npz(tmp_path / "good.npz").pos == pendulum_buffer.pos  # the good ones still load
    assert load_buffer(tmp_path / "good.pkl").pos == pendulum_buffer.pos


def test_wrong_env_error_names_the_recorded_env(pendulum_buffer, tmp_path):
    save_npz(pendulum_buffer, tmp_path / "data" / "replay_buffer.npz")
    with pytest.raises(DatasetError, match=r"shape \(3,\) but the env's observation space has shape \(4,\)$"):
        BCQ("MlpPolicy", "InvertedPendulum-v5", replay_buffer=tmp_path / "data")  # no provenance: shapes only
    (tmp_path / "data" / "provenance.json").write_text('{"env_id": "Pendulum-v1"}')
    with pytest.raises(DatasetError, match=r"has shape \(4,\) \(the dataset was recorded in Pendulum-v1, its prove"):
        BCQ("MlpPolicy", "InvertedPendulum-v5", replay_buffer=tmp_path / "data" / "replay_buffer.npz")


def test_a_one_transition_dataset_is_drawn_and_an_empty_one_refused(pendulum_buffer):
    one = ReplayBuffer(5, pendulum_buffer.observation_space, pendulum_buffer.action_space, device="cpu")
    copy_rows(pendulum_buffer, one, [3])
    dataset = TensorDataset(one, th.device("cpu"), th.Generator().manual_seed(0))
    assert dataset.draw(4).tolist() == [0, 0, 0, 0]
    assert th.equal(dataset.sample(2).observations[0], th.as_tensor(pendulum_buffer.observations[3, 0]))
    empty = ReplayBuffer(5, pendulum_buffer.observation_space, pendulum_buffer.action_space, device="cpu")
    with pytest.raises(DatasetError, match=r"^the dataset is empty: it holds no transitions$"):
        TensorDataset(empty, th.device("cpu"), th.Generator()).draw(4)


def test_without_timeout_handling_every_done_is_terminal(pendulum_buffer):
    """A buffer made with handle_timeout_termination=False ends every episode for real, as SB3's own sampling does."""
    plain = ReplayBuffer(
        450,
        pendulum_buffer.observation_space,
        pendulum_buffer.action_space,
        device="cpu",
        handle_timeout_termination=False,
    )
    copy_rows(pendulum_buffer, plain, range(450))
    assert plain.dones.sum() == 2 and plain.timeouts.sum() == 0  # Pendulum's two time-limit ends
    packed = TensorDataset(plain, th.device("cpu"), th.Generator()).data[:, -1]
    np.testing.assert_array_equal(packed.numpy(), plain.dones[:450, 0])


@pytest.mark.parametrize("row", [0, 449])
def test_a_non_finite_value_in_the_first_or_last_row_is_found(pendulum_buffer, row):
    pendulum_buffer.observations[row, 0, 1] = np.nan
    with pytest.raises(DatasetError, match="observations hold 1 non-finite"):
        BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer)


def test_a_batch_of_the_whole_dataset_and_actions_at_the_bounds_are_accepted(pendulum_buffer):
    pendulum_buffer.actions[:2, 0, 0] = [-1.0, 1.0]  # SB3's scaled range is closed
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer=pendulum_buffer, policy_kwargs=SMALL_NET, batch_size=450)
    model.learn(1)
    assert model.num_timesteps == 1
