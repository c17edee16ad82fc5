"""Minari in and out: load_minari, replay_buffer="minari:<id>", export-minari, the round trip, errors.

Every Minari dataset here is built in a temporary cache (MINARI_DATASETS_PATH points at tmp_path): nothing is
downloaded.
"""

from __future__ import annotations

import numpy as np
import pytest

minari = pytest.importorskip("minari")

import gymnasium as gym  # noqa: E402
from minari.data_collector import EpisodeBuffer  # noqa: E402

from sb3_bcq import BCQ  # noqa: E402
from sb3_bcq.common.buffers import DatasetError  # noqa: E402
from sb3_bcq.datasets import export_minari, from_arrays, load_dataset, load_minari, reference_scores  # noqa: E402
from sb3_bcq.datasets.__main__ import main as datasets_main  # noqa: E402
from sb3_bcq.datasets.collected import make_random  # noqa: E402
from sb3_bcq.datasets.io import write_dataset  # noqa: E402

ACTION_SPACE = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)  # Pendulum-v1's
OBSERVATION_SPACE = gym.spaces.Box(-np.inf, np.inf, (3,), np.float64)
TINY_BCQ = {"policy_kwargs": {"net_arch": [16, 16]}, "batch_size": 8, "seed": 0}


@pytest.fixture
def cache(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def _episode(rng, steps, terminated=False, truncated=False, qpos=True):
    observations = rng.normal(size=(steps + 1, 3))
    infos = {"qpos": rng.normal(size=(steps + 1, 1)), "qvel": rng.normal(size=(steps + 1, 1))} if qpos else None
    return EpisodeBuffer(
        observations=observations,
        actions=rng.uniform(-2.0, 2.0, size=(steps, 1)).astype(np.float32),
        rewards=rng.normal(size=steps),
        terminations=[False] * (steps - 1) + [terminated],
        truncations=[False] * (steps - 1) + [truncated],
        infos=infos,
    )


def _create(dataset_id, episodes, **kwargs):
    return minari.create_dataset_from_buffers(
        dataset_id,
        episodes,
        env="Pendulum-v1",
        eval_env="Pendulum-v1",
        observation_space=OBSERVATION_SPACE,
        action_space=ACTION_SPACE,
        algorithm_name="test",
        author="test",
        author_email="test@example.org",
        code_permalink="none",
        description="test",
        **kwargs,
    )


def test_load_minari_reads_episodes_as_sb3_transitions(cache):
    rng = np.random.default_rng(0)
    episodes = [_episode(rng, 4, terminated=True), _episode(rng, 3, truncated=True), _episode(rng, 2)]
    _create("test/tiny-v0", episodes, ref_min_score=-10.0, ref_max_score=30.0)
    data = load_minari("test/tiny-v0")
    buffer = data.buffer
    assert buffer.buffer_size == 9 and buffer.full
    expected_obs = np.concatenate([episode.observations[:-1] for episode in episodes])
    expected_next = np.concatenate([episode.observations[1:] for episode in episodes])
    np.testing.assert_array_equal(buffer.observations[:, 0], expected_obs)
    # The real last observation of each episode is its next observation.
    np.testing.assert_array_equal(buffer.next_observations[:, 0], expected_next)
    actions = np.concatenate([episode.actions for episode in episodes])
    np.testing.assert_allclose(buffer.actions[:, 0], actions / 2.0, atol=1e-7)  # scaled from [-2, 2]
    np.testing.assert_array_equal(buffer.dones[:, 0], [0, 0, 0, 1, 0, 0, 1, 0, 0])
    # Only the truncation is a timeout; the cut-off last episode ends with neither flag and bootstraps.
    np.testing.assert_array_equal(buffer.timeouts[:, 0], [0, 0, 0, 0, 0, 0, 1, 0, 0])
    assert data.provenance["env_id"] == "Pendulum-v1" and data.provenance["kind"] == "minari"
    assert data.provenance["source"] == "minari:test/tiny-v0"
    scores = reference_scores(data)
    assert (scores.min, scores.max) == (-10.0, 30.0)
    assert scores.normalize(10.0) == pytest.approx(50.0)
    # Infos of T + 1 rows lose their last: the state before each step's action.
    states = data.sim_states
    assert states is not None and len(states) == 9
    np.testing.assert_array_equal(data.extras["qpos"][:4], episodes[0].infos["qpos"][:4])
    np.testing.assert_array_equal(data.extras["elapsed_steps"], [0, 1, 2, 3, 0, 1, 2, 0, 1])


def test_bcq_trains_from_a_minari_source_without_an_env(cache):
    rng = np.random.default_rng(1)
    _create(
        "test/train-v0", [_episode(rng, 20, truncated=True) for _ in range(3)], ref_min_score=0.0, ref_max_score=1.0
    )
    model = BCQ("MlpPolicy", None, replay_buffer="minari:test/train-v0", **TINY_BCQ)
    assert model.action_space == ACTION_SPACE
    assert model.dataset_path == "minari:test/train-v0"
    model.learn(10)
    assert model.num_timesteps == 10
    # A Minari dataset of another env is refused, naming the env its metadata records.
    with pytest.raises(DatasetError, match="recorded in Pendulum-v1"):
        BCQ("MlpPolicy", "MountainCarContinuous-v0", replay_buffer="minari:test/train-v0", **TINY_BCQ)


def test_a_missing_minari_id_says_how_to_download_it(cache):
    _create("test/present-v0", [_episode(np.random.default_rng(2), 3, terminated=True)])
    with pytest.raises(FileNotFoundError, match=r"download=True") as error:
        load_minari("test/presnt-v0")
    assert "minari download test/presnt-v0" in str(error.value)
    assert "test/present-v0" in str(error.value)  # the close local id
    with pytest.raises(FileNotFoundError, match="no Minari dataset 'test/absent-v0'"):
        BCQ("MlpPolicy", None, replay_buffer="minari:test/absent-v0")


def test_a_minari_dataset_of_non_finite_rewards_is_refused(cache):
    episode = _episode(np.random.default_rng(3), 4, terminated=True)
    episode.rewards[1] = np.nan
    _create("test/nan-v0", [episode])
    with pytest.raises(DatasetError, match="Minari dataset 'test/nan-v0': rewards hold 1 non-finite"):
        load_minari("test/nan-v0")


def _assert_same_transitions(ours, back, rows):
    for name in ("observations", "next_observations", "rewards", "dones", "timeouts"):
        np.testing.assert_array_equal(getattr(back.buffer, name)[:, 0], getattr(ours.buffer, name)[:rows, 0], name)
    # Actions leave in the env's units and come back scaled: float32 rounding, one unit in the last place.
    np.testing.assert_allclose(back.buffer.actions[:, 0], ours.buffer.actions[:rows, 0], rtol=0, atol=1e-7)


def test_round_trip_ours_to_minari_and_back(cache, tmp_path):
    folder = tmp_path / "data"
    make_random("Pendulum-v1", 450, folder, seed=0, progress_bar=False)
    written = export_minari(folder, "sb3_bcq/pendulum-random-v0", reference_episodes=2)
    assert written.steps == 450 and written.episodes == 3  # two 200-step episodes and a cut-off one
    ours, back = load_dataset(folder), load_minari("sb3_bcq/pendulum-random-v0")
    _assert_same_transitions(ours, back, 450)
    for name in ("qpos", "qvel", "elapsed_steps"):
        np.testing.assert_array_equal(back.extras[name], ours.extras[name], name)
    assert back.sim_states is not None and back.provenance["sim_state"]["kind"] == "classic_control"
    assert back.provenance["exported_from"]["files"] == ours.provenance["files"]
    # Reference scores: the random policy's return measured by Minari, the data's mean episode return.
    dataset = minari.load_dataset("sb3_bcq/pendulum-random-v0")
    assert dataset.storage.metadata["ref_max_score"] == pytest.approx(ours.provenance["episodes"]["mean_return"])
    score = minari.get_normalized_score(dataset, np.array([dataset.storage.metadata["ref_max_score"]]))
    np.testing.assert_allclose(score, [1.0])
    # An existing id is refused; overwrite replaces it.
    with pytest.raises(FileExistsError):
        export_minari(folder, "sb3_bcq/pendulum-random-v0", ref_min_score=-1.0)
    export_minari(folder, "sb3_bcq/pendulum-random-v0", ref_min_score=-1500.0, ref_max_score=-100.0, overwrite=True)
    assert (reference_scores("minari:sb3_bcq/pendulum-random-v0").min, written.path.is_dir()) == (-1500.0, True)
    assert not [path for path in written.path.parent.iterdir() if path.name.startswith(".")]  # no temporaries


def test_round_trip_keeps_transitions_that_do_not_chain(cache, tmp_path):
    # Logged transitions in no episode order: each becomes its own Minari episode, nothing is changed or lost.
    rng = np.random.default_rng(4)
    n = 30
    observations = rng.normal(size=(n, 3))
    data = from_arrays(
        observations,
        rng.uniform(-2.0, 2.0, size=(n, 1)),
        rng.normal(size=n),
        rng.normal(size=(n, 3)),
        rng.random(n) < 0.2,
        timeouts=rng.random(n) < 0.2,
        action_space=ACTION_SPACE,
        ref_min_score=-5.0,
        ref_max_score=5.0,
    )
    folder = write_dataset(tmp_path / "logged", data.buffer, data.provenance, data.extras)
    # No env recorded: the given reference scores go into the metadata as they are.
    assert datasets_main(["export-minari", str(folder), "--id", "sb3_bcq/logged-v0"]) == 0
    back = load_minari("sb3_bcq/logged-v0")
    _assert_same_transitions(load_dataset(folder), back, n)
    assert back.provenance["minari"]["total_episodes"] == n
    assert (reference_scores(back).min, reference_scores(back).max) == (-5.0, 5.0)


def test_grids_and_the_protocol_take_a_minari_dataset(cache, tmp_path):
    from sb3_bcq.experiments.figure_data import PanelResults, read_evaluations
    from sb3_bcq.experiments.planning import GridError, GridSpec, plan
    from sb3_bcq.experiments.protocol import ProtocolCallback
    from sb3_bcq.experiments.records import EVALUATIONS_NAME
    from sb3_bcq.experiments.tables import summary_table
    from sb3_bcq.experiments.task import zoo_argv

    rng = np.random.default_rng(6)
    _create("test/grid-v0", [_episode(rng, 20, truncated=True) for _ in range(2)], ref_min_score=-1600.0,
            ref_max_score=-100.0)  # fmt: skip
    spec = GridSpec.from_dict(
        {
            "scale": "tiny",
            "envs": ["Pendulum-v1"],
            "settings": ["logged"],
            "algorithms": ["bcq"],
            "seeds": 1,
            "datasets": {"logged": "minari:test/grid-v0"},
        }
    )
    tasks = plan(spec)
    assert [task.kind for task in tasks] == ["train"] and tasks[0].deps == []
    assert tasks[0].params["dataset"] == "minari:test/grid-v0"
    argv = zoo_argv(tasks[0], tmp_path / tasks[0].path, tmp_path)
    assert argv[argv.index("--dataset") + 1] == "minari:test/grid-v0"
    with pytest.raises(GridError, match="names no source for Hopper-v5"):
        GridSpec.from_dict(
            {
                "envs": ["Pendulum-v1", "Hopper-v5"],
                "settings": ["logged"],
                "algorithms": ["bcq"],
                "datasets": {"logged": {"Pendulum-v1": "minari:test/grid-v0"}},
            }
        )

    # The protocol reads the dataset's reference scores, logs the normalised return and stores the scores.
    model = BCQ("MlpPolicy", "Pendulum-v1", replay_buffer="minari:test/grid-v0", **TINY_BCQ)
    callback = ProtocolCallback(tmp_path / "run", eval_freq=5, n_eval_episodes=1, value_freq=0, true_value_freq=0)
    model.learn(5, callback=callback, log_interval=0)
    logged = model.logger.name_to_value
    assert logged["eval/normalized_return"] == pytest.approx(100 * (logged["eval/mean_reward"] + 1600.0) / 1500.0)
    curve = read_evaluations(tmp_path / "run" / EVALUATIONS_NAME, seed=0)
    assert (curve.reference_scores.min, curve.reference_scores.max) == (-1600.0, -100.0)
    table = summary_table([PanelResults("Pendulum-v1", "logged", returns={"bcq": [curve]})], ["bcq"])
    expected = 100 * (curve.returns[-1] + 1600.0) / 1500.0
    own = "Final return normalised by each dataset's own reference scores"
    assert own in table and f"| {expected:.1f} ± – (1) |" in table.split(own)[1]
    table = summary_table([PanelResults("Pendulum-v1", "logged", returns={"bcq": [replace_scores(curve)]})], ["bcq"])
    assert own not in table  # no reference scores, no table


def replace_scores(curve):
    from dataclasses import replace

    return replace(curve, reference_scores=None)
