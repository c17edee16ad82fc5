"""Datasets of every observation space SB3's buffers hold: Box (images included), Discrete, MultiDiscrete,
MultiBinary, and Dict of those. Formats (npz, folder, Minari), sampling, the checks and their errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.preprocessing import get_obs_shape
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples

from sb3_bcq.common.buffers import (
    DatasetError,
    TensorDataset,
    check_buffer_data,
    check_buffer_spaces,
    load_buffer,
    load_npz,
    save_npz,
)
from sb3_bcq.common.offline_arguments import check_offline_spaces
from sb3_bcq.common.transitions import transitions_buffer
from sb3_bcq.datasets.io import load_dataset, write_dataset

ACTIONS = spaces.Box(-1.0, 1.0, (2,), np.float32)
IMAGE = spaces.Box(0, 255, (3, 8, 8), np.uint8)
SPACES = {
    "box": spaces.Box(-1.0, 1.0, (3,), np.float32),
    "image": IMAGE,
    "discrete": spaces.Discrete(5),
    "multidiscrete": spaces.MultiDiscrete([2, 3, 4]),
    "multibinary": spaces.MultiBinary(4),
    "dict": spaces.Dict(
        {
            "image": spaces.Box(0, 255, (1, 6, 6), np.uint8),
            "position": spaces.Box(-1.0, 1.0, (2,), np.float32),
            "room": spaces.Discrete(3),
            "switches": spaces.MultiBinary(2),
        }
    ),
}


def _stacked(space: spaces.Space, samples: list) -> np.ndarray | dict[str, np.ndarray]:
    if isinstance(space, spaces.Dict):
        return {key: np.stack([sample[key] for sample in samples]) for key in space.spaces}
    return np.stack(samples)


def space_buffer(space: spaces.Space, size: int = 24, n_envs: int = 1, adds: int | None = None, seed: int = 0):
    """A buffer of ``space``'s samples filled with ``add()`` (as a collector would), a few ends and time limits."""
    buffer_class = DictReplayBuffer if isinstance(space, spaces.Dict) else ReplayBuffer
    buffer = buffer_class(size, space, ACTIONS, device="cpu", n_envs=n_envs)
    space.seed(seed)
    rng = np.random.default_rng(seed)
    for step in range(size // n_envs if adds is None else adds):
        obs = _stacked(space, [space.sample() for _ in range(n_envs)])
        next_obs = _stacked(space, [space.sample() for _ in range(n_envs)])
        dones = np.array([step % 5 == 4] * n_envs)
        infos = [{"TimeLimit.truncated": bool(step % 10 == 9)} for _ in range(n_envs)]
        buffer.add(obs, next_obs, rng.uniform(-1, 1, (n_envs, 2)), rng.normal(size=n_envs), dones, infos)
    return buffer


def observation_arrays(buffer: ReplayBuffer, name: str) -> dict[str | None, np.ndarray]:
    values = getattr(buffer, name)
    return dict(values) if isinstance(values, dict) else {None: values}


def assert_same_buffer(a: ReplayBuffer, b: ReplayBuffer) -> None:
    assert type(a) is type(b)
    assert a.observation_space == b.observation_space and a.action_space == b.action_space
    assert (a.pos, a.full, a.buffer_size, a.n_envs) == (b.pos, b.full, b.buffer_size, b.n_envs)
    for name in ("observations", "next_observations"):
        ours, theirs = observation_arrays(a, name), observation_arrays(b, name)
        assert ours.keys() == theirs.keys()
        for key, values in ours.items():
            assert values.dtype == theirs[key].dtype and np.array_equal(values, theirs[key]), (name, key)
    for name in ("actions", "rewards", "dones", "timeouts"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


# --- Formats: buffer -> npz / folder -> buffer -------------------------------------------------------------------


@pytest.mark.parametrize("kind", SPACES)
def test_npz_round_trip_of_every_space_is_lossless(kind, tmp_path):
    # Two env columns, wrapped around: pos and full come back as well as every array.
    buffer = space_buffer(SPACES[kind], size=24, n_envs=2, adds=17)
    assert buffer.full and buffer.pos == 5
    save_npz(buffer, tmp_path / "b.npz", extras={"step": np.arange(24)})
    loaded, extras = load_npz(tmp_path / "b.npz", with_extras=True)
    assert_same_buffer(buffer, loaded)
    assert np.array_equal(extras["step"], np.arange(24))
    with np.load(tmp_path / "b.npz", allow_pickle=False) as data:
        header = json.loads(str(data["header"]))
        assert header["version"] == 1 and header["observation_space"]["type"] == type(SPACES[kind]).__name__
        if kind == "dict":  # one array per key, the Box's bounds beside it
            assert {"observations.room", "next_observations.image", "observation_low.position"} <= set(data.files)
            assert "observations" not in data.files and "observation_low.room" not in data.files


@pytest.mark.parametrize("kind", SPACES)
def test_dataset_folder_round_trip_of_every_space(kind, tmp_path):
    buffer = space_buffer(SPACES[kind])
    folder = write_dataset(tmp_path / "data", buffer, {"kind": "test"})
    assert_same_buffer(buffer, load_dataset(folder).buffer)
    assert_same_buffer(buffer, load_buffer(folder))  # the npz, read through the algorithms' path
    assert_same_buffer(buffer, load_buffer(folder / "replay_buffer.pkl"))


def test_a_box_file_written_before_other_spaces_still_loads(tmp_path):
    """A file of the first format version has no observation-space record: it holds a Box, read as before."""
    buffer = space_buffer(SPACES["box"])
    save_npz(buffer, tmp_path / "new.npz")
    with np.load(tmp_path / "new.npz", allow_pickle=False) as data:
        arrays = {name: data[name] for name in data.files}
    header = json.loads(str(arrays["header"]))
    del header["observation_space"]
    np.savez(tmp_path / "old.npz", **{**arrays, "header": np.array(json.dumps(header))})
    assert_same_buffer(buffer, load_npz(tmp_path / "old.npz"))


def _rewritten(tmp_path, buffer, name, drop=(), header=None, **arrays):
    save_npz(buffer, tmp_path / "good.npz")
    with np.load(tmp_path / "good.npz", allow_pickle=False) as data:
        contents = {key: data[key] for key in data.files if key not in drop}
    record = json.loads(str(contents["header"]))
    record.update(header or {})
    np.savez(tmp_path / name, **{**contents, **arrays, "header": np.array(json.dumps(record))})
    return tmp_path / name


def test_damaged_files_of_dict_and_discrete_observations_are_named(tmp_path):
    buffer = space_buffer(SPACES["dict"])
    path = _rewritten(tmp_path, buffer, "missing.npz", drop=("next_observations.room", "observation_high.position"))
    with pytest.raises(DatasetError, match=r"missing\.npz' is damaged: it lacks the arrays observation_high\.position"):
        load_npz(path)
    path = _rewritten(tmp_path, buffer, "key.npz", drop=("next_observations.room",))
    with pytest.raises(DatasetError, match=r"key\.npz' is damaged: it lacks the arrays next_observations\.room$"):
        load_npz(path)
    tuple_record = {"observation_space": {"type": "Tuple", "dtype": "<i8"}}
    with pytest.raises(DatasetError, match=r"tuple\.npz' is damaged: its observation space record .*'Tuple'"):
        load_npz(_rewritten(tmp_path, buffer, "tuple.npz", header=tuple_record))
    shape = _rewritten(tmp_path, buffer, "shape.npz", **{"observations.room": np.zeros((24, 1, 2), np.int64)})
    with pytest.raises(DatasetError, match=r"shape\.npz' is damaged: its observations\.room have shape \(24, 1, 2\)"):
        load_npz(shape)
    discrete = space_buffer(SPACES["discrete"])
    fractions = {"observations": discrete.observations + 0.5}
    with pytest.raises(DatasetError, match=r"fractions\.npz' is damaged: its observations are of dtype float64"):
        load_npz(_rewritten(tmp_path, discrete, "fractions.npz", **fractions))
    shifted = {"observation_space": {"type": "Discrete", "dtype": "<i8", "n": 5, "start": 1}}
    with pytest.raises(DatasetError, match=r"records the observation space Discrete\(5, start=1\), which no dataset"):
        load_npz(_rewritten(tmp_path, discrete, "shifted.npz", header=shifted))


def test_spaces_no_file_holds_are_refused_by_name(tmp_path):
    shifted = ReplayBuffer(4, spaces.Discrete(3, start=2), ACTIONS, device="cpu")
    with pytest.raises(DatasetError, match=r"the observation space Discrete\(3, start=2\): its values start at 2"):
        save_npz(shifted, tmp_path / "b.npz")
    assert not (tmp_path / "b.npz").exists()


# --- Sampling ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", SPACES)
def test_samples_are_sb3s_types_in_sb3s_shapes_as_float32_of_the_stored_values(kind):
    space = SPACES[kind]
    buffer = space_buffer(space, size=24, n_envs=2)
    dataset = TensorDataset(buffer, th.device("cpu"), th.Generator().manual_seed(0))
    assert len(dataset) == 24
    index = dataset.draw(32)
    batch = dataset.gather(index)
    rows, columns = divmod(index.numpy(), 2)  # (rows, n_envs) flattened row by row
    assert isinstance(batch, DictReplayBufferSamples if kind == "dict" else ReplayBufferSamples)
    for name in ("observations", "next_observations"):
        got = getattr(batch, name)
        got = got if isinstance(got, dict) else {None: got}
        stored = observation_arrays(buffer, name)
        assert got.keys() == stored.keys()
        for key, values in got.items():
            subspace = space if key is None else space[key]
            assert values.dtype == th.float32 and values.shape == (32, *get_obs_shape(subspace)), (name, key)
            expected = th.as_tensor(stored[key][rows, columns].astype(np.float32))
            assert th.equal(values, expected), (name, key)
    assert th.equal(batch.actions, th.as_tensor(buffer.actions[rows, columns]))
    assert batch.rewards.shape == batch.dones.shape == (32, 1)


def test_byte_observations_are_packed_apart_and_a_box_dataset_as_before():
    images = TensorDataset(space_buffer(IMAGE), th.device("cpu"), th.Generator())
    assert images.compact is not None and images.compact.dtype == th.uint8 and images.compact.shape == (24, 384)
    assert images.data.shape == (24, 2 + 2)  # action | reward | done: the pixels are in their own bytes
    boxes = TensorDataset(space_buffer(SPACES["box"]), th.device("cpu"), th.Generator())
    assert boxes.compact is None and boxes.data.shape == (24, 3 + 2 + 3 + 2) and boxes.obs_dim == 3


def test_a_growing_dict_buffer_is_followed_row_by_row():
    source = space_buffer(SPACES["dict"], size=40)
    growing = DictReplayBuffer(30, SPACES["dict"], ACTIONS, device="cpu")

    def copy(rows):
        for i in rows:
            obs = {key: values[i] for key, values in source.observations.items()}
            next_obs = {key: values[i] for key, values in source.next_observations.items()}
            infos = [{"TimeLimit.truncated": bool(source.timeouts[i, 0])}]
            growing.add(obs, next_obs, source.actions[i], source.rewards[i], source.dones[i], infos)

    copy(range(10))
    dataset = TensorDataset(growing, th.device("cpu"), th.Generator().manual_seed(0))
    packed = []
    original = dataset._pack
    dataset._pack = lambda start, stop: packed.append((start, stop)) or original(start, stop)
    for rows in (range(10, 25), range(25, 40)):  # the second wraps around
        copy(rows)
        dataset.sync()
        fresh = TensorDataset(growing, th.device("cpu"), th.Generator())
        assert th.equal(dataset.data, fresh.data) and th.equal(dataset.compact, fresh.compact)
    assert packed == [(10, 25), (0, 30)] and dataset.version == (10, True)


# --- Checks: which spaces, which values ----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", SPACES)
def test_every_space_sb3_stores_is_accepted(kind):
    check_offline_spaces(SPACES[kind], ACTIONS, "BCQ")


@pytest.mark.parametrize(
    ("space", "named"),
    [
        (spaces.Tuple([spaces.Discrete(2)]), r"Tuple\(Discrete\(2\)\) is not one: Tuple spaces"),
        (spaces.Sequence(spaces.Discrete(2)), r"Sequence\(Discrete\(2\), stack=False\) is not one: Sequence"),
        (spaces.Graph(spaces.Box(0, 1, (2,)), None), r"Graph\(.*\) is not one: Graph spaces"),
        (spaces.Dict({"a": spaces.Dict({"b": spaces.Discrete(2)})}), r"its key 'a' is Dict\(.*a Dict inside a Dict"),
        (spaces.Discrete(3, start=1), r"Discrete\(3, start=1\) is not one: its values start at 1"),
        (spaces.MultiDiscrete([[2, 3], [4, 5]]), r"its nvec has shape \(2, 2\)"),
    ],
)
def test_other_observation_spaces_are_refused_naming_the_space(space, named):
    with pytest.raises(
        ValueError, match=r"(?s)^DiscreteBCQ trains on Box \(uint8 images included\), Discrete, .*" + named
    ):
        check_offline_spaces(space, spaces.Discrete(2), "DiscreteBCQ", spaces.Discrete)


@pytest.mark.parametrize(
    ("kind", "field", "value", "message"),
    [
        ("discrete", "observations", 7, r"observations hold 1 values outside Discrete\(5\), whose values are whole "),
        ("multidiscrete", "next_observations", 3, r"next_observations hold 1 values outside MultiDiscrete\(\[2 3 4\]"),
        ("multibinary", "observations", 2, r"observations hold 1 values outside MultiBinary\(4\), whose values are 0"),
        ("dict", "next_observations.room", -1, r"next_observations\.room hold 1 values outside Discrete\(3\)"),
    ],
)
def test_observations_outside_their_space_are_named(kind, field, value, message):
    buffer = space_buffer(SPACES[kind])
    name, _, key = field.partition(".")
    values = getattr(buffer, name)[key] if key else getattr(buffer, name)
    values[3, 0, 0] = value  # MultiDiscrete: column 0 has nvec 2
    with pytest.raises(DatasetError, match=r"^the dataset's " + message):
        check_buffer_data(buffer)


def test_non_finite_observations_of_a_dict_key_are_named_and_integer_ones_pass():
    buffer = space_buffer(SPACES["dict"])
    check_buffer_data(buffer)  # images, indices and bits: nothing to find non-finite
    buffer.observations["position"][2, 0, 1] = np.nan
    with pytest.raises(DatasetError, match=r"^the dataset's observations\.position hold 1 non-finite values"):
        check_buffer_data(buffer)


@pytest.mark.parametrize(
    ("ours", "env", "message"),
    [
        (
            spaces.Discrete(5),
            spaces.Discrete(6),
            r"dataset observations are of Discrete\(5\) but the env's observation space is Discrete\(6\)$",
        ),
        (
            spaces.MultiBinary(4),
            spaces.Box(0, 1, (4,)),
            r"dataset observations are of MultiBinary\(4\) but the env's observation space is Box\(0\.0, 1\.0, \(4,\)",
        ),
        (SPACES["dict"], SPACES["box"], r"dataset observations are of Dict\('image': .* observation space is Box"),
        (
            SPACES["dict"],
            spaces.Dict({**SPACES["dict"].spaces, "room": spaces.Discrete(4)}),
            r"dataset observations\.room are of Discrete\(3\) but the env's observation space has Discrete\(4\) at key "
            r"'room'$",
        ),
        (
            SPACES["dict"],
            spaces.Dict({"position": SPACES["dict"]["position"]}),
            r"dataset observations have the keys \['image', 'position', 'room', 'switches'\] but the env's observation "
            r"space has the keys \['position'\]",
        ),
        (
            SPACES["dict"],
            spaces.Dict({**SPACES["dict"].spaces, "image": spaces.Box(0, 255, (1, 7, 7), np.uint8)}),
            r"dataset observations\.image have shape \(1, 6, 6\) but the env's observation space has shape \(1, 7, 7\) "
            r"at key 'image'$",
        ),
    ],
)
def test_a_dataset_of_another_observation_space_names_both(ours, env, message):
    buffer = space_buffer(ours, size=4)
    with pytest.raises(DatasetError, match=message):
        check_buffer_spaces(buffer, env, ACTIONS)
    check_buffer_spaces(buffer, ours, ACTIONS)


# --- Plain arrays (from_arrays, Minari, D4RL all pass here) ---------------------------------------------------------


def test_transition_arrays_of_discrete_and_keyed_observations():
    rng = np.random.default_rng(0)
    n = 12
    actions, rewards, terminals = rng.uniform(-1, 1, (n, 2)), rng.normal(size=n), np.zeros(n)
    flat = transitions_buffer(
        rng.integers(5, size=n),
        actions,
        rewards,
        rng.integers(5, size=n),
        terminals,
        observation_space=spaces.Discrete(5),
    )
    assert type(flat) is ReplayBuffer and flat.observations.shape == (n, 1, 1) and flat.observations.dtype == np.int64
    obs = {"room": rng.integers(3, size=n), "position": rng.normal(size=(n, 2)).astype(np.float32)}
    next_obs = {"room": rng.integers(3, size=n), "position": rng.normal(size=(n, 2)).astype(np.float32)}
    space = spaces.Dict({"room": spaces.Discrete(3), "position": spaces.Box(-5, 5, (2,), np.float32)})
    keyed = transitions_buffer(obs, actions, rewards, next_obs, terminals, observation_space=space)
    assert isinstance(keyed, DictReplayBuffer) and keyed.observation_space == space
    np.testing.assert_array_equal(keyed.next_observations["room"][:, 0, 0], next_obs["room"])
    inferred = transitions_buffer(obs, actions, rewards, next_obs, terminals, action_space=ACTIONS)
    assert isinstance(inferred.observation_space, spaces.Dict) and inferred.observation_space["room"].shape == (1,)
    with pytest.raises(DatasetError, match=r"^logs: next_observations\.room hold 1 values outside Discrete\(3\)"):
        next_obs["room"][4] = 3
        transitions_buffer(obs, actions, rewards, next_obs, terminals, observation_space=space, source="logs")
    with pytest.raises(DatasetError, match=r"^logs: observations have the keys \['position', 'room'\], next_obs"):
        transitions_buffer(obs, actions, rewards, {"room": obs["room"]}, terminals, source="logs")
    with pytest.raises(DatasetError, match=r"^logs: the observations are keyed \['position', 'room'\] but the obs"):
        transitions_buffer(
            obs, actions, rewards, next_obs, terminals, observation_space=spaces.Discrete(3), source="logs"
        )
    with pytest.raises(DatasetError, match=r"^logs: the observation space Tuple\(Discrete\(3\)\) is not one SB3's"):
        tuple_space = spaces.Tuple([spaces.Discrete(3)])
        transitions_buffer(
            obs["room"], actions, rewards, obs["room"], terminals, observation_space=tuple_space, source="logs"
        )


# --- Minari -------------------------------------------------------------------------------------------------------


@pytest.fixture
def minari_cache(tmp_path, monkeypatch):
    pytest.importorskip("minari")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


@pytest.mark.parametrize("kind", ["dict", "discrete", "image", "multidiscrete"])
def test_minari_round_trip_of_keyed_and_discrete_observations(kind, minari_cache, tmp_path):
    from sb3_bcq.datasets import export_minari, load_minari

    buffer = space_buffer(SPACES[kind], size=20)
    folder = write_dataset(tmp_path / "data", buffer, {"kind": "test"})
    written = export_minari(folder, f"test/{kind}-v0", ref_min_score=0.0, ref_max_score=1.0)
    assert written.steps == 20
    back = load_minari(f"minari:test/{kind}-v0").buffer
    assert type(back) is type(buffer) and back.observation_space == buffer.observation_space
    for name in ("observations", "next_observations"):
        for key, values in observation_arrays(buffer, name).items():
            np.testing.assert_array_equal(observation_arrays(back, name)[key], values, f"{name} {key}")
    terminal = buffer.dones * (1 - buffer.timeouts)
    np.testing.assert_array_equal(back.dones * (1 - back.timeouts), terminal)
    np.testing.assert_allclose(back.actions, buffer.actions, atol=1e-7)


def test_a_minari_dataset_of_tuple_observations_is_refused_by_name(minari_cache):
    import minari
    from minari.data_collector import EpisodeBuffer

    from sb3_bcq.datasets import load_minari

    space = spaces.Tuple([spaces.Discrete(3), spaces.Discrete(2)])
    episode = EpisodeBuffer(
        observations=(np.array([0, 1, 2]), np.array([1, 0, 1])),
        actions=np.zeros((2, 2), np.float32),
        rewards=np.zeros(2),
        terminations=[False, True],
        truncations=[False, False],
    )
    minari.create_dataset_from_buffers(
        "test/tuple-v0", [episode], observation_space=space, action_space=ACTIONS, algorithm_name="test"
    )
    with pytest.raises(DatasetError, match=r"'test/tuple-v0': its observation space Tuple\(Discrete\(3\), Discrete\(2"):
        load_minari("test/tuple-v0")


# --- End to end: training on these observations (needs the policies' preprocessing) -----------------------------

# SB3's CombinedExtractor gives an image key NatureCNN, whose first kernel is 8x8 with stride 4: 36x36 at least.
TRAINED_DICT = spaces.Dict(
    {
        "image": spaces.Box(0, 255, (1, 36, 36), np.uint8),
        "position": spaces.Box(-1.0, 1.0, (2,), np.float32),
        "room": spaces.Discrete(3),
        "switches": spaces.MultiBinary(2),
    }
)
TRAINED = {**SPACES, "dict": TRAINED_DICT}


@pytest.mark.parametrize("kind", ["discrete", "dict"])
def test_bcq_trains_a_few_steps_on_discrete_and_dict_observations(kind):
    from sb3_bcq import BCQ

    policy = "MultiInputPolicy" if kind == "dict" else "MlpPolicy"
    model = BCQ(policy, None, replay_buffer=space_buffer(TRAINED[kind]), batch_size=8, seed=0)
    model.learn(3)
    assert model.num_timesteps == 3
    action, _ = model.predict(TRAINED[kind].sample(), deterministic=True)
    assert action.shape == ACTIONS.shape


@pytest.mark.parametrize("kind", ["discrete", "multidiscrete", "multibinary", "dict"])
def test_discrete_bcq_trains_a_few_steps_on_discrete_and_dict_observations(kind):
    from sb3_bcq import DiscreteBCQ

    space = TRAINED[kind]
    buffer_class = DictReplayBuffer if isinstance(space, spaces.Dict) else ReplayBuffer
    buffer = buffer_class(16, space, spaces.Discrete(3), device="cpu")
    space.seed(0)
    for step in range(16):
        obs, next_obs = _stacked(space, [space.sample()]), _stacked(space, [space.sample()])
        buffer.add(obs, next_obs, np.array([[step % 3]]), np.ones(1), np.array([step % 8 == 7]), [{}])
    policy = "MultiInputPolicy" if kind == "dict" else "MlpPolicy"
    model = DiscreteBCQ(policy, None, replay_buffer=buffer, batch_size=8, seed=0)
    model.learn(3)
    assert model.num_timesteps == 3
    action, _ = model.predict(space.sample(), deterministic=True)
    assert 0 <= int(np.asarray(action).reshape(-1)[0]) < 3


def test_fqe_refuses_a_dict_dataset_by_name():
    from sb3_bcq import BCQ
    from sb3_bcq.evaluation import FQE

    space = spaces.Dict({"position": spaces.Box(-1.0, 1.0, (2,), np.float32), "room": spaces.Discrete(3)})
    buffer = space_buffer(space, size=16)
    model = BCQ("MultiInputPolicy", None, replay_buffer=buffer, batch_size=8, seed=0)
    fqe = FQE(model, buffer, batch_size=8, seed=0)
    with pytest.raises(ValueError, match=r"FQE evaluates on datasets of .* observations, not Dict"):
        fqe.learn(1)
