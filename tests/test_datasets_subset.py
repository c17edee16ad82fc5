"""A dataset's newest transitions as a dataset of their own (sb3_bcq.datasets.subset, ``datasets subset``)."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

from sb3_bcq import BCQ
from sb3_bcq.common.errors import DatasetError
from sb3_bcq.datasets import load_dataset, take_last, write_dataset
from sb3_bcq.datasets.__main__ import main

STEPS, SIZE = 14, 10  # a buffer of 10 rows after 14 steps: it wrapped, its oldest row is step 4 at row 4
ENDS = (2, 7, 11)  # the steps whose transition ends an episode


def _wrapped_dataset(folder: pathlib.Path) -> pathlib.Path:
    """Step t's transition: observation (t, -t), next (t + 1, -t), action t / 14, reward t; sim states marked by t."""
    observation_space = spaces.Box(-100.0, 100.0, (2,), np.float32)
    buffer = ReplayBuffer(SIZE, observation_space, spaces.Box(-1.0, 1.0, (1,), np.float32), device="cpu")
    for t in range(STEPS):
        buffer.add(
            np.array([[t, -t]], np.float32),
            np.array([[t + 1, -t]], np.float32),
            np.array([[t / STEPS]], np.float32),
            np.array([float(t)]),
            np.array([t in ENDS]),
            [{}],
        )
    step_of_row = np.array([row + SIZE if row < STEPS - SIZE else row for row in range(SIZE)])
    extras = {
        "qpos": np.stack([step_of_row, 2 * step_of_row], axis=1).astype(np.float64),
        "qvel": 3.0 * step_of_row[:, None],
        "elapsed_steps": step_of_row.astype(np.int64),
    }
    write_dataset(folder, buffer, {"env_id": "Pendulum-v1", "kind": "concurrent"}, extras=extras)
    return folder


def test_subset_keeps_the_newest_transitions_in_order(tmp_path: pathlib.Path) -> None:
    source = _wrapped_dataset(tmp_path / "source")
    subset = load_dataset(take_last(source, tmp_path / "last6", 6))
    steps = np.arange(STEPS - 6, STEPS)
    buffer = subset.buffer
    assert buffer.buffer_size == 6 and buffer.full and buffer.pos == 0
    np.testing.assert_array_equal(buffer.observations[:, 0], np.stack([steps, -steps], axis=1))
    np.testing.assert_array_equal(buffer.next_observations[:, 0, 0], steps + 1)
    np.testing.assert_allclose(buffer.actions[:, 0, 0], steps / STEPS, rtol=1e-6)
    np.testing.assert_array_equal(buffer.rewards[:, 0], steps)
    np.testing.assert_array_equal(buffer.dones[:, 0], [t in ENDS for t in steps])
    states = subset.sim_states
    assert states is not None
    np.testing.assert_array_equal(states.elapsed_steps, steps)
    np.testing.assert_array_equal(states.qpos, np.stack([steps, 2 * steps], axis=1))
    np.testing.assert_array_equal(states.qvel[:, 0], 3 * steps)


def test_subset_statistics_leave_out_a_cut_first_episode(tmp_path: pathlib.Path) -> None:
    source = _wrapped_dataset(tmp_path / "source")
    # Steps 8-13: step 7 ended an episode, so 8-11 is one whole episode; 12-13 are cut off at the end.
    whole = load_dataset(take_last(source, tmp_path / "last6", 6)).provenance["episodes"]
    assert whole["returns"] == [8 + 9 + 10 + 11] and whole["excluded_transitions"] == 2
    # Steps 9-13: the episode of steps 8-11 lost its first step, so nothing is complete.
    cut = load_dataset(take_last(source, tmp_path / "last5", 5)).provenance["episodes"]
    assert cut["count"] == 0 and cut["excluded_transitions"] == 5


def test_subset_records_its_source(tmp_path: pathlib.Path) -> None:
    source = _wrapped_dataset(tmp_path / "source")
    provenance = load_dataset(take_last(source, tmp_path / "last6", 6)).provenance
    original = load_dataset(source).provenance
    assert provenance["kind"] == "concurrent" and provenance["env_id"] == "Pendulum-v1"
    assert provenance["size"] == 6
    assert provenance["subset"] == {
        "source": str(source.resolve()),
        "source_files": original["files"],
        "source_size": SIZE,
        "last": 6,
        "first_row": SIZE - 6,
    }


def test_subset_refuses_bad_input_and_keeps_the_output(tmp_path: pathlib.Path) -> None:
    source = _wrapped_dataset(tmp_path / "source")
    with pytest.raises(DatasetError, match=r"holds 10 transitions per env column, fewer than last=11"):
        take_last(source, tmp_path / "too_many", 11)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="last must be a positive whole number"):
            take_last(source, tmp_path / "bad", bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="is its source"):
        take_last(source, source, 3)
    assert not (tmp_path / "too_many").exists() and not (tmp_path / "bad").exists()
    take_last(source, tmp_path / "out", 3)
    with pytest.raises(FileExistsError):
        take_last(source, tmp_path / "out", 4)
    assert load_dataset(tmp_path / "out").provenance["size"] == 3
    take_last(source, tmp_path / "out", 4, overwrite=True)
    assert load_dataset(tmp_path / "out").provenance["size"] == 4


def test_subset_command_writes_a_folder_bcq_trains_from(tmp_path: pathlib.Path, capsys) -> None:
    source = _wrapped_dataset(tmp_path / "source")
    assert main(["subset", str(source), "--last", "8", "--out", str(tmp_path / "cli")]) == 0
    assert "wrote" in capsys.readouterr().out
    assert json.loads((tmp_path / "cli" / "provenance.json").read_text())["subset"]["last"] == 8
    folder = str(tmp_path / "cli")
    model = BCQ("MlpPolicy", None, replay_buffer=folder, seed=0, batch_size=4, policy_kwargs={"net_arch": [8]})
    assert model.replay_buffer is not None and model.replay_buffer.size() == 8
    model.learn(2)


def test_subset_of_dict_observations(tmp_path: pathlib.Path) -> None:
    space = spaces.Dict({"position": spaces.Box(-100.0, 100.0, (2,), np.float32), "mode": spaces.Discrete(3)})
    buffer = DictReplayBuffer(5, space, spaces.Box(-1.0, 1.0, (1,), np.float32), device="cpu")
    for t in range(7):
        observation = {"position": np.array([[t, -t]], np.float32), "mode": np.array([[t % 3]])}
        following = {"position": np.array([[t + 1, -t]], np.float32), "mode": np.array([[(t + 1) % 3]])}
        buffer.add(observation, following, np.array([[0.0]], np.float32), np.array([float(t)]), np.array([False]), [{}])
    source = write_dataset(tmp_path / "source", buffer, {"env_id": None, "kind": "logged"})
    subset = load_dataset(take_last(source, tmp_path / "last3", 3)).buffer
    steps = np.arange(4, 7)
    np.testing.assert_array_equal(subset.observations["position"][:, 0, 0], steps)
    np.testing.assert_array_equal(subset.observations["mode"][:, 0, 0], steps % 3)
    np.testing.assert_array_equal(subset.next_observations["position"][:, 0, 0], steps + 1)
    np.testing.assert_array_equal(subset.rewards[:, 0], steps)
