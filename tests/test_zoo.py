"""The rl_zoo3 front ends: zoo_configs/, config validation, ``python -m sb3_bcq.train``/``enjoy``, ``-optimize``."""

from __future__ import annotations

import json
import pathlib
import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml
from gymnasium import spaces
from rl_zoo3.utils import get_class_by_name
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq import BCQ
from sb3_bcq.common.buffers import save_npz
from sb3_bcq.zoo import (
    MANAGER_KEYS,
    ZOO_CONFIG_DIR,
    ConfigError,
    algorithms,
    base_policy_kwargs,
    check_dataset,
    is_offline,
    read_literal_strings,
    register,
    safe_literal,
    sample_bcq_params,
    validate_hyperparams,
)

PAPER_ENVS = ("Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Pendulum-v1", "Reacher-v5")
# The blocks of the Discrete algorithms' configs (Discrete BCQ and its baselines); "atari" is rl_zoo3's Atari block.
DISCRETE_ENVS = ("CartPole-v1", "LunarLander-v3", "Acrobot-v1", "atari")
CONFIGS = sorted(ZOO_CONFIG_DIR.glob("*.yml"))
SMALL = "policy_kwargs:dict(net_arch=[32, 32])"


@pytest.fixture(scope="module", autouse=True)
def _registered() -> None:
    register()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory, pendulum_buffer_master: ReplayBuffer) -> pathlib.Path:
    """A dataset folder as sb3_bcq.datasets writes them: a pickle-free buffer of random actions and its provenance."""
    folder = tmp_path_factory.mktemp("dataset") / "pendulum_random"
    save_npz(pendulum_buffer_master, folder / "replay_buffer.npz")
    (folder / "provenance.json").write_text(json.dumps({"env_id": "Pendulum-v1", "kind": "random"}))
    return folder


def _discrete(config: pathlib.Path) -> bool:
    """Whether the config's algorithm trains on a Discrete action space."""
    return getattr(algorithms()[config.stem], "offline_action_space", None) is spaces.Discrete


@pytest.fixture(scope="module")
def cartpole_buffer() -> ReplayBuffer:
    """200 CartPole-v1 transitions of alternating actions, stored as SB3's DQN stores them (action indices)."""
    env = gym.make("CartPole-v1")
    buffer = ReplayBuffer(200, env.observation_space, env.action_space, device="cpu")
    obs, _ = env.reset(seed=0)
    for step in range(200):
        next_obs, reward, terminated, truncated, _ = env.step(step % 2)
        done = terminated or truncated
        buffer.add(
            obs,
            next_obs,
            np.array([step % 2]),
            np.array([reward]),
            np.array([done]),
            [{"TimeLimit.truncated": truncated}],
        )
        obs = env.reset()[0] if done else next_obs
    return buffer


def test_every_algorithm_has_a_config_and_every_config_an_algorithm() -> None:
    names = {path.stem for path in CONFIGS}
    assert names == set(algorithms())
    assert {"bcq", "ddpg", "offline_ddpg", "offline_td3", "offline_sac", "dqn_discretized", "bc", "vae_bc"} <= names


@pytest.mark.parametrize("config", CONFIGS, ids=lambda path: path.stem)
def test_config_parses_and_every_key_is_accepted(config: pathlib.Path) -> None:
    blocks = yaml.safe_load(config.read_text())
    assert {"default", *(DISCRETE_ENVS if _discrete(config) else PAPER_ENVS)} <= set(blocks)
    for name, block in blocks.items():
        # Checks each key against the constructor's (and the policy's) signature and annotated types.
        validate_hyperparams(config.stem, block, f"{config.name}:{name}")
        assert isinstance(block["n_timesteps"], float), "n_timesteps must be written !!float"


@pytest.mark.parametrize("config", CONFIGS, ids=lambda path: path.stem)
def test_config_builds_its_algorithm(
    config: pathlib.Path, pendulum_buffer_master: ReplayBuffer, cartpole_buffer: ReplayBuffer
) -> None:
    """The Pendulum block (CartPole for Discrete algorithms), preprocessed as rl_zoo3 does, builds the algorithm."""
    algo_class = algorithms()[config.stem]
    env_id, buffer = ("CartPole-v1", cartpole_buffer) if _discrete(config) else ("Pendulum-v1", pendulum_buffer_master)
    hyperparams = read_literal_strings(dict(yaml.safe_load(config.read_text())[env_id]))
    kwargs = {key: value for key, value in hyperparams.items() if key not in MANAGER_KEYS}
    kwargs["policy_kwargs"] = {**kwargs.get("policy_kwargs", {}), "net_arch": [8]}
    if "." in kwargs["policy"]:
        kwargs["policy"] = get_class_by_name(kwargs["policy"])  # as rl_zoo3 resolves dotted policy names
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    if is_offline(algo_class):
        kwargs["replay_buffer"] = buffer
    else:
        kwargs["buffer_size"] = 10
    model = algo_class(env=gym.make(env_id), device="cpu", **kwargs)
    assert model.batch_size == hyperparams["batch_size"]
    assert model.learning_rate == hyperparams["learning_rate"]


def test_bcq_config_holds_the_papers_values(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo writes its warnings (MUJOCO_LOG.TXT) to the working directory
    blocks = yaml.safe_load((ZOO_CONFIG_DIR / "bcq.yml").read_text())
    for env_id in PAPER_ENVS:
        block = blocks[env_id]
        assert (block["learning_rate"], block["batch_size"], block["tau"], block["gamma"]) == (1e-3, 100, 0.005, 0.99)
        assert block["n_value_samples"] == 10 and block["policy_kwargs"]["phi"] == 0.05
        env = gym.make(env_id)
        action_dim = env.action_space.shape[0]
        env.close()
        assert block["policy_kwargs"]["latent_dim"] == 2 * action_dim
        small_scale = env_id in ("Pendulum-v1", "Reacher-v5")
        assert block["policy_kwargs"]["vae_weight_decay"] == (1e-3 if small_scale else 0.0)
    ddpg = yaml.safe_load((ZOO_CONFIG_DIR / "ddpg.yml").read_text())
    warmups = [ddpg[env]["learning_starts"] for env in ("HalfCheetah-v5", "Hopper-v5", "Walker2d-v5")]
    assert warmups == [10000, 1000, 1000]  # Appendix D


def test_safe_literal_reads_literals_and_allowed_names_only() -> None:
    value = safe_literal("dict(net_arch=[400, 300], activation_fn=nn.Tanh, optimizer_class=th.optim.AdamW, x=-1e-3)")
    assert value["net_arch"] == [400, 300] and value["x"] == -1e-3
    assert value["activation_fn"].__name__ == "Tanh" and value["optimizer_class"].__name__ == "AdamW"
    assert safe_literal("{'a': (1, 'episode'), 'b': None}") == {"a": (1, "episode"), "b": None}
    for code in ("__import__('os').system('true')", "dict(a=os.system)", "nn.ReLU()", "lambda: 1", "[1] * 3", "x"):
        with pytest.raises(ValueError, match=r"not allowed|not a Python literal"):
            safe_literal(code)


BASE = {"policy": "MlpPolicy", "n_timesteps": 100.0, "batch_size": 100}


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"n_value_sample": 10}, "unknown key 'n_value_sample'.*did you mean 'n_value_samples'"),
        ({"batch_size": "100"}, "batch_size='100' has type str, expected int"),
        ({"learning_rate": "1e-3"}, "write !!float 1e-3"),
        ({"value_states": "both"}, "value_states='both'"),
        ({"learning_starts": 1000}, "learning_starts: online-only"),
        ({"noise_type": "normal", "noise_std": 0.1}, "noise_std, noise_type: online-only"),
        ({"normalize": True}, "normalize is refused"),
        ({"seed": 3}, "set by the command line"),
        ({"policy_kwargs": {"phy": 0.1}}, "unknown key 'phy' for BCQPolicy.*did you mean 'phi'"),
        ({"policy_kwargs": {"net_arch": "big"}}, r"policy_kwargs\['net_arch'\]='big'"),
        ({"policy_kwargs": "dict(net_arch=__import__('os').getcwd())"}, "is not allowed"),
        ({"policy": "MlpLstmPolicy"}, "unknown policy 'MlpLstmPolicy'"),
        ({"n_timesteps": "1e6"}, "write !!float 1e6"),
    ],
)
def test_bad_config_is_refused(change: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        validate_hyperparams("bcq", {**BASE, **change}, "bcq.yml")


def test_policy_kwargs_string_is_read_as_literal() -> None:
    validate_hyperparams("bcq", {**BASE, "policy_kwargs": "dict(net_arch=[64, 64], activation_fn=nn.ELU, phi=0.1)"})
    validate_hyperparams("bcq", {**BASE, "learning_rate": "lin_1e-3"})  # rl_zoo3's schedule syntax


def test_dataset_checks(dataset: pathlib.Path, tmp_path: pathlib.Path, pendulum_buffer_master: ReplayBuffer) -> None:
    check_dataset(str(dataset), "Pendulum-v1")
    with pytest.raises(ConfigError, match="no dataset: pass --dataset"):
        check_dataset(None, "Pendulum-v1")
    with pytest.raises(ConfigError, match="no dataset at"):
        check_dataset(str(tmp_path / "missing.npz"), "Pendulum-v1")
    with pytest.raises(ConfigError, match=r"recorded in Pendulum-v1.*not in --env Hopper-v5"):
        check_dataset(str(dataset), "Hopper-v5")
    # Without provenance the spaces decide: Pendulum's 3 observations do not fit InvertedPendulum's 4.
    bare = tmp_path / "bare.npz"
    save_npz(pendulum_buffer_master, bare)
    check_dataset(str(bare), "Pendulum-v1")
    with pytest.raises(ConfigError, match=r"does not fit --env InvertedPendulum-v5.*shape"):
        check_dataset(str(bare), "InvertedPendulum-v5")


def test_sampler_tunes_bcq_knobs_and_keeps_the_rest() -> None:
    trial = optuna.trial.FixedTrial(
        {"phi": 0.2, "n_value_samples": 5, "learning_rate": 3e-4, "batch_size": 64, "latent_dim": 4}
    )
    with base_policy_kwargs({"net_arch": [32, 32], "phi": 0.05}):
        params = sample_bcq_params(trial, n_actions=2, n_envs=1, additional_args={})
    assert params == {
        "n_value_samples": 5,
        "learning_rate": 3e-4,
        "batch_size": 64,
        "policy_kwargs": {"net_arch": [32, 32], "phi": 0.2, "latent_dim": 4},
    }
    validate_hyperparams("bcq", {**BASE, **params})


def _train(*args: str, cwd: pathlib.Path) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "sb3_bcq.train", "--num-threads", "1", *args]
    return subprocess.run(command, cwd=cwd, capture_output=True, text=True, timeout=300)


def test_train_writes_the_zoo_layout_and_enjoy_loads_it(
    dataset: pathlib.Path, tmp_path: pathlib.Path, capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    logs = tmp_path / "logs"
    result = _train(
        "--algo", "bcq", "--env", "Pendulum-v1", "-n", "200", "--eval-freq", "100", "--eval-episodes", "2",
        "-f", str(logs), "--seed", "3", "--dataset", str(dataset), "--save-replay-buffer", "-params", SMALL,
        cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    run = logs / "bcq" / "Pendulum-v1_1"
    layout = ("Pendulum-v1.zip", "best_model.zip", "evaluations.npz", "Pendulum-v1/config.yml", "Pendulum-v1/args.yml")
    for name in layout:
        assert (run / name).is_file(), name
    assert not (run / "replay_buffer.pkl").exists(), "a fixed dataset must not be copied next to the model"
    evaluations = np.load(run / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [100, 200]  # gradient steps
    assert evaluations["results"].shape == (2, 2)  # (evaluations, episodes)
    config = yaml.load((run / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert config["replay_buffer"] == str(dataset) and config["policy_kwargs"] == {"net_arch": [32, 32]}
    args = yaml.load((run / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["dataset"] == str(dataset) and args["eval_freq"] == 100

    model = BCQ.load(run / "Pendulum-v1.zip")
    assert model.replay_buffer is None and model.num_timesteps == 200
    assert model.policy.net_arch == [32, 32] and model.policy.vae_net_arch == [32, 32]

    from sb3_bcq.enjoy import main as enjoy

    enjoy(["--algo", "bcq", "--env", "Pendulum-v1", "-f", str(logs), "-n", "200", "--no-render", "--load-best"])
    out = capsys.readouterr().out
    assert "1 Episodes" in out and "Mean reward:" in out and "best_model.zip" in out

    # rl_zoo3's plots read the layout unchanged.
    pytest.importorskip("seaborn")
    import matplotlib

    matplotlib.use("Agg")
    from rl_zoo3.plots.all_plots import all_plots

    argv = ["all_plots", "-a", "bcq", "-e", "Pendulum-v1", "-f", str(logs), "--no-display", "-o", str(tmp_path / "p")]
    monkeypatch.setattr(sys, "argv", argv)
    all_plots()
    plotted = pickle.loads((tmp_path / "p.pkl").read_bytes())
    assert plotted["Pendulum-v1"][f"BCQ-{logs}"]["timesteps"].tolist() == [100, 200]


def test_train_refuses_bad_config_before_training(dataset: pathlib.Path, tmp_path: pathlib.Path, capsys) -> None:
    from sb3_bcq.train import main as train

    logs = tmp_path / "logs"
    # rl_zoo3 would eval() this string, and eval would accept it.
    config = tmp_path / "code.yml"
    config.write_text(
        'default:\n  policy: MlpPolicy\n  n_timesteps: !!float 10\n  policy_kwargs: "dict(net_arch=[32] * 2)"\n'
    )
    common = ["--env", "Pendulum-v1", "-n", "10", "-f", str(logs), "--verbose", "0"]
    for args, message in [
        (["--dataset", str(dataset), "-conf", str(config)], "'[32] * 2' in 'dict(net_arch=[32] * 2)' is not allowed"),
        (["--dataset", str(dataset), "-params", "kl_wieght:1.0"], "unknown key 'kl_wieght'"),
        ([], "no dataset: pass --dataset"),
        (["--dataset", str(tmp_path / "nowhere")], "no dataset at"),
        (["--dataset", str(dataset), "--env", "InvertedPendulum-v5"], "recorded in Pendulum-v1"),
        (["--algo", "ddpg", "--dataset", str(dataset)], "--dataset is for offline algorithms"),
        (["--dataset", str(dataset), "-optimize", "--storage", "tuning.journal"], "rename it to end in .log"),
    ]:
        with pytest.raises(SystemExit) as stop:
            train([*common, *args])
        assert stop.value.code == 2
        assert message in capsys.readouterr().err
    assert not logs.exists(), "nothing may be written before the config is accepted"


def test_optimize_runs_a_trial_into_a_shared_journal(dataset: pathlib.Path, tmp_path: pathlib.Path) -> None:
    from sb3_bcq.train import main as train

    journal = tmp_path / "studies" / "bcq.log"
    train([
        "--env", "Pendulum-v1", "-n", "50", "--eval-episodes", "1", "-f", str(tmp_path / "logs"), "--seed", "1",
        "--dataset", str(dataset), "-params", SMALL, "-optimize", "--n-trials", "1", "--n-evaluations", "1",
        "--no-optim-plots", "--storage", str(journal), "--study-name", "pendulum", "--verbose", "0",
    ])  # fmt: skip
    storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(journal)))
    study = optuna.load_study(study_name="pendulum", storage=storage)
    (trial,) = study.trials
    assert trial.state == optuna.trial.TrialState.COMPLETE and np.isfinite(trial.value)
    assert set(trial.params) == {"phi", "n_value_samples", "learning_rate", "batch_size", "latent_dim"}
    assert trial.params["latent_dim"] in (1, 2, 4)  # multiples of Pendulum's one action dimension

    # --trial-id trains with a trial's values (trial 0 too, which rl_zoo3 itself skips), merged key by key into the
    # policy_kwargs given on the command line.
    train([
        "--env", "Pendulum-v1", "-n", "20", "--eval-freq", "-1", "-f", str(tmp_path / "logs"), "--seed", "1",
        "--dataset", str(dataset), "-params", SMALL, "--storage", str(journal), "--study-name", "pendulum",
        "--trial-id", "0", "--verbose", "0",
    ])  # fmt: skip
    (run,) = (tmp_path / "logs" / "bcq").glob("Pendulum-v1_*/Pendulum-v1/config.yml")
    config = yaml.load(run.read_text(), Loader=yaml.UnsafeLoader)
    assert config["learning_rate"] == trial.params["learning_rate"]
    assert config["batch_size"] == trial.params["batch_size"]
    assert config["policy_kwargs"] == {
        "net_arch": [32, 32],
        "phi": trial.params["phi"],
        "latent_dim": trial.params["latent_dim"],
    }
