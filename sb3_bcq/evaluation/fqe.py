"""Fitted Q Evaluation (FQE), Algorithm 3 of Le, Voloshin & Yue, "Batch Policy Learning under Constraints" (ICML
2019): off-policy evaluation of a fixed policy π from a fixed dataset, by iterated regression of Q onto the Bellman
targets of π.
"""

from __future__ import annotations

import os
import pathlib
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, GymEnv, ReplayBufferSamples, Schedule

from sb3_bcq.common.buffers import DatasetSource, LoadedDataset, TensorDataset, read_dataset
from sb3_bcq.common.offline import OFFLINE_BASE_ARGUMENTS, OfflineAlgorithm
from sb3_bcq.common.offline_arguments import optional_env
from sb3_bcq.evaluation.models import load_model
from sb3_bcq.evaluation.policies import EvaluatedPolicy, FQEPolicy, MlpPolicy

# Rows per forward pass when π or Q is applied to the whole dataset (caching π(s'), the final estimates).
_CHUNK = 4096


def episode_starts(buffer: ReplayBuffer) -> np.ndarray:
    """
    The dataset's initial states: the first transition of each env column and every transition that follows an
    episode end (``dones``, which SB3 sets at time-limit ends too), in chronological order. A buffer that has
    wrapped around starts at its oldest row, whose episode began before it: it is counted as a start all the same,
    the only state the data gives for that episode.

    :param buffer: the dataset
    :return: indices in the buffer's flattened order (row-major, then env column), sorted
    """
    rows = buffer.buffer_size if buffer.full else buffer.pos
    if rows == 0:
        return np.zeros(0, dtype=np.int64)
    dones = buffer.dones[:rows].astype(bool)  # (rows, n_envs)
    after_end = np.roll(dones, 1, axis=0)  # row t: whether row t - 1 ended an episode
    after_end[buffer.pos % rows if buffer.full else 0] = True  # the oldest row
    return np.flatnonzero(after_end.reshape(-1))


def _tensor_rows(rows: ReplayBufferSamples | DictReplayBufferSamples) -> ReplayBufferSamples:
    """The rows of a dataset whose observations are one tensor: FQE's networks (``MlpPolicy``) and the evaluated
    policy's batched call read no Dict observations, which are refused by name."""
    if isinstance(rows, DictReplayBufferSamples):
        raise ValueError(
            "FQE evaluates on datasets of Box, Discrete, MultiDiscrete or MultiBinary observations, not Dict"
        )
    return rows


def _same_key(cached: tuple[TensorDataset, Any], current: tuple[TensorDataset, Any]) -> bool:
    return cached[0] is current[0] and cached[1] == current[1]


def value_bounds(rewards: np.ndarray, gamma: float) -> tuple[float, float]:
    """
    The least and greatest discounted return that ``rewards`` can add up to at discount ``gamma``:
    (min(r_min, 0), max(r_max, 0)) / (1 - γ). Episodes may end at any step, so a return can be a partial sum, and 0
    is inside.

    :param rewards: a dataset's rewards
    :param gamma: the discount
    :return: (low, high)
    """
    horizon = 1.0 / (1.0 - gamma)
    return min(float(np.min(rewards)), 0.0) * horizon, max(float(np.max(rewards)), 0.0) * horizon


@dataclass(frozen=True)
class FQEEstimate:
    """
    FQE's estimates on its dataset.

    :param initial_state_value: mean of Q(s₀, π(s₀)) over the dataset's initial states (Algorithm 3's output,
        averaged over the initial states)
    :param initial_state_std: standard deviation of Q(s₀, π(s₀)) over them
    :param n_initial_states: how many initial states the dataset has
    :param state_action_value: mean of Q(s, a) over every state-action pair of the dataset
    :param n_pairs: how many pairs that is
    :param gamma: the discount the values are computed with
    :param value_bounds: the least and greatest discounted return that the dataset's rewards can add up to,
        (min(r_min, 0), max(r_max, 0)) / (1 - γ): an estimate outside them has extrapolated (or diverged), since
        Q^π of a policy whose rewards are the dataset's lies between them
    """

    initial_state_value: float
    initial_state_std: float
    n_initial_states: int
    state_action_value: float
    n_pairs: int
    gamma: float
    value_bounds: tuple[float, float]

    @property
    def out_of_bounds(self) -> bool:
        """Whether an estimate lies outside :attr:`value_bounds`: not to be trusted."""
        low, high = self.value_bounds
        return not all(low <= value <= high for value in (self.initial_state_value, self.state_action_value))


class FQE(OfflineAlgorithm, OffPolicyAlgorithm):
    r"""
    Fitted Q Evaluation, Algorithm 3 of Le, Voloshin & Yue, "Batch Policy Learning under Constraints" (ICML 2019):
    the value :math:`Q^\pi` of a fixed policy π, learned from a dataset of another policy's transitions. Each
    iteration regresses :math:`Q_k(s, a)` onto :math:`y = r + \gamma (1 - d) Q_{k-1}(s', \pi(s'))` (d = 1 only at a
    real terminal state), here ``target_update_interval`` gradient steps against a target network, and the estimate
    is :math:`Q_K(s_0, \pi(s_0))` at the dataset's initial states. ``predict`` follows π (env units), so that an
    ``EvalCallback`` reports π's returns. How many steps it needs, and how π's actions are computed and cached: the
    documentation's FQE page.

    :param policy: the policy to evaluate: any model or policy of ours, any SB3 model or policy, any object with
        SB3's ``predict`` (:class:`~sb3_bcq.evaluation.policies.EvaluatedPolicy`), or the path of a saved model
        (an SB3 ``.zip``, loaded with :func:`sb3_bcq.evaluation.load_model`)
    :param replay_buffer: the dataset: an SB3 ``ReplayBuffer``, the path of a ``.pkl``/``.npz``, or a dataset
        folder. Never modified.
    :param env: the env (or its id), for its spaces only (None: the dataset's)
    :param learning_rate: Adam learning rate of :math:`Q_\theta` (1e-3); a schedule is accepted
    :param batch_size: mini-batch size (256)
    :param tau: target update rate: 1 copies :math:`Q_\theta` into :math:`Q_{\theta'}` every
        ``target_update_interval`` steps (the default); below 1, a soft update at each of them
    :param gamma: discount factor :math:`\gamma` (0.99, as the package's algorithms)
    :param target_update_interval: K, gradient steps per iteration of Algorithm 3, between target updates (20)
    :param deterministic: evaluate π's deterministic action (True: π(s') computed once per next state and cached)
        or the stochastic policy (False: π(s') drawn afresh for every mini-batch, one sample per target)
    :param q_policy: FQE's networks (``"MlpPolicy"`` or a :class:`~sb3_bcq.evaluation.policies.FQEPolicy`
        subclass)
    :param stats_window_size: SB3's window for rollout statistics (unused offline, kept for the logger)
    :param tensorboard_log: tensorboard log folder (None: no tensorboard)
    :param policy_kwargs: arguments of the networks: ``net_arch`` (256-256), see
        :class:`~sb3_bcq.evaluation.policies.FQEPolicy`
    :param verbose: 0 silent, 1 training info, 2 debug
    :param seed: seed of torch, numpy and the mini-batch sampler
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction (SB3's load passes False)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: FQEPolicy
    critic: Any
    critic_target: Any
    evaluated: EvaluatedPolicy | None = None
    evaluated_name: str | None = None
    evaluated_path: str | None = None

    def __init__(
        self,
        policy: Any,
        replay_buffer: DatasetSource | LoadedDataset | None = None,
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 1e-3,
        batch_size: int = 256,
        tau: float = 1.0,
        gamma: float = 0.99,
        target_update_interval: int = 20,
        deterministic: bool = True,
        q_policy: str | type[FQEPolicy] = "MlpPolicy",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        network_class: str | type[BasePolicy] = q_policy
        if isinstance(policy, type) and issubclass(policy, BasePolicy):
            # SB3's load() rebuilds the algorithm as cls(policy=<the saved network class>, ...): here that is FQE's
            # own network class, and the evaluated policy is attached afterwards (FQE.load(..., policy=...)).
            network_class, policy = policy, None
        elif isinstance(policy, str | os.PathLike):
            self.evaluated_path = str(policy)
            policy = load_model(policy, device=device)
        if target_update_interval < 1:
            raise ValueError(f"target_update_interval must be positive, got {target_update_interval}")
        super().__init__(
            network_class,
            optional_env(env),
            learning_rate,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            **OFFLINE_BASE_ARGUMENTS,
        )
        self.target_update_interval = target_update_interval
        self.deterministic = deterministic
        self._next_actions: th.Tensor | None = None
        self._next_actions_key: tuple[TensorDataset, Any] | None = None
        self._source = policy
        # FQE trains on either kind of action space: the env's, else the dataset's (read once here; without
        # either there are no spaces, which _init_offline refuses). The policy is checked against it when attached.
        kind = getattr(self, "action_space", None)
        if kind is None and replay_buffer is not None:
            replay_buffer = read_dataset(replay_buffer)
            kind = replay_buffer.buffer.action_space
        if isinstance(kind, spaces.Discrete):
            self.offline_action_space = spaces.Discrete
        self._init_offline(env, replay_buffer, _init_setup_model)

    def _setup_model(self) -> None:
        super()._setup_model()
        self._create_aliases()
        self._next_actions, self._next_actions_key = None, None
        fused = bool(self.critic.optimizer.defaults.get("fused"))
        # On a GPU every host read of a loss waits for the device; the check moves to the device when it can.
        self._use_deferred_checks([self.critic.optimizer] if self.device.type == "cuda" and fused else None)
        source = self.__dict__.pop("_source", None)
        if source is not None:
            self.set_policy(source)

    def _create_aliases(self) -> None:
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    # --- The evaluated policy ---------------------------------------------------------------------------------------

    def set_policy(self, policy: Any, deterministic: bool | None = None) -> None:
        """
        Attach the policy to evaluate (a loaded FQE needs it again to train, estimate or act).

        :param policy: see the class docstring
        :param deterministic: evaluate its deterministic action (None: this model's ``deterministic``)
        """
        if deterministic is not None:
            self.deterministic = deterministic
        self.evaluated = EvaluatedPolicy(policy, self.observation_space, self.action_space, self.deterministic)
        self.evaluated_name = self.evaluated.name
        self._next_actions, self._next_actions_key = None, None

    def _policy(self) -> EvaluatedPolicy:
        if self.evaluated is None:
            raise ValueError("FQE has no policy to evaluate: pass it to FQE(...) or FQE.load(..., policy=...)")
        return self.evaluated

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The evaluated policy's action (env units), as its own ``predict`` gives it.

        :param observation: the observation(s)
        :param state: ignored (kept for SB3's signature)
        :param episode_start: ignored
        :param deterministic: passed to the evaluated policy's ``predict``
        :return: the actions and None
        """
        actions, _ = self._policy().predict(observation, deterministic=deterministic)
        return actions, None

    # --- Algorithm 3 ------------------------------------------------------------------------------------------------

    def _all_rows(self, dataset: TensorDataset) -> list[ReplayBufferSamples]:
        """The dataset's transitions in order, in chunks of ``_CHUNK`` rows."""
        size = len(dataset)
        return [
            _tensor_rows(dataset.gather(th.arange(start, min(start + _CHUNK, size), device=self.device)))
            for start in range(0, size, _CHUNK)
        ]

    def next_actions(self, dataset: TensorDataset, index: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """
        π(s') at the mini-batch's next states: from the cache of every next state of the dataset when π is
        evaluated deterministically (computed on first use, again when the dataset has grown), drawn afresh
        otherwise.

        :param dataset: the dataset the mini-batch was drawn from
        :param index: the mini-batch's rows in it
        :param next_obs: their next observations
        :return: π's actions (batch, action_dim), or (batch, 1) indices for a Discrete action space
        """
        evaluated = self._policy()
        if not self.deterministic:
            return evaluated(next_obs)
        # The cache is the attached dataset's, at its current rows: another dataset (set_dataset) or rows added
        # (a buffer that grows, or wraps around and overwrites its oldest rows) make it stale.
        key = (dataset, dataset.version)
        if self._next_actions is None or self._next_actions_key is None or not _same_key(self._next_actions_key, key):
            self._next_actions = th.cat([evaluated(rows.next_observations) for rows in self._all_rows(dataset)])
            self._next_actions_key = key
        return self._next_actions[index]

    def critic_loss(self, data: ReplayBufferSamples, next_actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Algorithm 3, lines 3 and 5: the target y = r + γ (1 - d) Q_θ'(s', π(s')) (rewards, not the paper's costs;
        d = 1 only at a real terminal state) and the squared error (Q_θ(s, a) - y)², averaged over the mini-batch.

        :param data: the mini-batch
        :param next_actions: π(s') at its next states
        :return: the loss, Q_θ(s, a) and y
        """
        with th.no_grad():
            next_q = self.policy.q_value(data.next_observations, next_actions, target=True)
            target = data.rewards + self.gamma * (1.0 - data.dones) * next_q
        q = self.policy.q_value(data.observations, data.actions)
        return F.mse_loss(q, target), q, target

    def update_target(self) -> None:
        """Algorithm 3's next iteration: θ' ← τ θ + (1 - τ) θ' every ``target_update_interval`` gradient steps."""
        # The step in progress is gradient step _n_updates + 1: the loop counts it once the step returns.
        if (self._n_updates + 1) % self.target_update_interval == 0:
            self._polyak(self.critic, self.critic_target, self.tau)

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        return [self.critic.optimizer]

    def _sample_batch(self, dataset: TensorDataset, batch_size: int) -> tuple[ReplayBufferSamples, th.Tensor]:
        """A mini-batch and π's actions at its next states (:meth:`next_actions`)."""
        index = dataset.draw(batch_size)
        data = _tensor_rows(dataset.gather(index))
        return data, self.next_actions(dataset, index, data.next_observations)

    def _train_step(self, batch: tuple[ReplayBufferSamples, th.Tensor]) -> dict[str, th.Tensor]:
        """One regression step of Q_θ toward its targets, then Q_θ' if an iteration of Algorithm 3 ends."""
        data, next_actions = batch
        loss, q, target = self.critic_loss(data, next_actions)
        self._optimize("critic_loss", self.critic.optimizer, loss)
        self.update_target()
        return {"critic_loss": loss, "q_mean": q.mean(), "target_mean": target.mean()}

    # --- Estimates --------------------------------------------------------------------------------------------------

    def q_values(self, obs: np.ndarray, actions: np.ndarray | None = None) -> np.ndarray:
        """
        Q_θ at given pairs, or at (s, π(s)) when no actions are given.

        :param obs: raw observations ``(n, *obs_shape)``
        :param actions: actions in the dataset's convention (scaled, or indices), or None for π's
        :return: (n,) float64
        """
        values = []
        self.policy.set_training_mode(False)
        with th.no_grad():
            for start in range(0, len(obs), _CHUNK):
                states = th.as_tensor(np.asarray(obs[start : start + _CHUNK], dtype=np.float32), device=self.device)
                chosen = (
                    self._policy()(states)
                    if actions is None
                    else th.as_tensor(np.asarray(actions[start : start + _CHUNK], dtype=np.float32), device=self.device)
                )
                values.append(self.policy.q_value(states, chosen.reshape(states.shape[0], -1)).reshape(-1))
        return th.cat(values).cpu().numpy().astype(np.float64) if values else np.zeros(0)

    def estimate(self) -> FQEEstimate:
        """
        FQE's estimates on the attached dataset: the value of its initial states (Q(s₀, π(s₀)) averaged over
        :func:`episode_starts`, π as in training) and of its state-action pairs (Q(s, a) averaged over all of them).

        :return: the estimates
        """
        dataset = self._training_data(1)
        rows = self._all_rows(dataset)
        obs = th.cat([chunk.observations for chunk in rows]).cpu().numpy()
        actions = th.cat([chunk.actions for chunk in rows]).cpu().numpy()
        rewards = th.cat([chunk.rewards for chunk in rows]).cpu().numpy()
        starts = episode_starts(self.replay_buffer)
        initial = self.q_values(obs[starts])
        pairs = self.q_values(obs, actions)
        return FQEEstimate(
            initial_state_value=float(initial.mean()),
            initial_state_std=float(initial.std()),
            n_initial_states=len(starts),
            state_action_value=float(pairs.mean()),
            n_pairs=len(pairs),
            gamma=float(self.gamma),
            value_bounds=value_bounds(rewards, float(self.gamma)),
        )

    # --- Saving -----------------------------------------------------------------------------------------------------

    def export_onnx(self, path: str | os.PathLike, overwrite: bool = False) -> pathlib.Path:
        """Refused: FQE's networks do not act. Export the evaluated model itself."""
        raise TypeError("FQE has no policy of its own to export: export the evaluated model (its .zip) instead")

    @classmethod
    def load(
        cls,
        path: str | pathlib.Path | Any,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        policy: Any = None,
        **kwargs: Any,
    ) -> FQE:
        """
        SB3's ``load``, with the policy to evaluate (the ``.zip`` holds FQE's networks and optimizer, not π).

        :param path: the saved FQE
        :param env: an env for the spaces (optional)
        :param device: torch device
        :param custom_objects: SB3's objects to replace when loading
        :param print_system_info: print the system info of the save
        :param force_reset: SB3's flag (unused offline)
        :param policy: the evaluated policy (None: attach it later with :meth:`set_policy`)
        :param kwargs: attributes to set, e.g. ``replay_buffer=...``
        :return: the model
        """
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if policy is not None:
            model.set_policy(policy)
        return model

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "critic",
            "critic_target",
            "evaluated",
            "_next_actions",
            "_next_actions_key",
            "_source",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "critic.optimizer"], []
