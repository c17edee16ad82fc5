"""The one offline training loop of the package, shared by BCQ and every offline baseline.

:class:`OfflineAlgorithm` is a mixin placed before an SB3 off-policy algorithm in the bases
(``class BCQ(OfflineAlgorithm, OffPolicyAlgorithm)``). It attaches a fixed dataset instead of an empty replay
buffer, and replaces SB3's collect-then-train ``learn()`` with a loop of gradient steps that never steps, nor
resets, the env. Callbacks, the progress bar and the logger keep their SB3 meaning, with one time step being one
gradient step.
"""

from __future__ import annotations

import io
import os
import pathlib
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import utils
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_bcq.common.buffers import (
    DatasetError,
    DatasetSource,
    LoadedDataset,
    TensorDataset,
    check_action_bounds,
    check_buffer_data,
    check_buffer_spaces,
    n_transitions,
    read_dataset,
)
from sb3_bcq.common.guarded_updates import GuardedUpdates
from sb3_bcq.common.model_files import ALGORITHM_KEY, check_model_file, qualified_name
from sb3_bcq.common.offline_arguments import (
    NO_COLLECTION_ARGUMENTS,
    OFFLINE_BASE_ARGUMENTS,
    ONLINE_ONLY_ARGUMENTS,
    check_offline_spaces,
    reject_online_arguments,
)
from sb3_bcq.common.onnx_export import export_onnx
from sb3_bcq.common.progress import GradientStepProgressBar
from sb3_bcq.common.threads import inference_threads, rebalance_threads, training_threads
from sb3_bcq.common.utils import flush_denormal

__all__ = [
    "NO_COLLECTION_ARGUMENTS",
    "OFFLINE_BASE_ARGUMENTS",
    "ONLINE_ONLY_ARGUMENTS",
    "OfflineAlgorithm",
    "check_offline_spaces",
    "reject_online_arguments",
]

SelfOffline = TypeVar("SelfOffline", bound="OfflineAlgorithm")


def _callback_names(callback: BaseCallback) -> list[str]:
    """The classes of a callback and of the callbacks inside it, progress bar left out."""
    if isinstance(callback, CallbackList):
        return [name for inner in callback.callbacks for name in _callback_names(inner)]
    return [] if isinstance(callback, GradientStepProgressBar) else [type(callback).__name__]


def _callback_tree(callback: BaseCallback) -> list[BaseCallback]:
    """A callback and every callback inside it (a list's, an event callback's children), each once."""
    found: dict[int, BaseCallback] = {}
    pending = [callback]
    while pending:
        current = pending.pop()
        if id(current) in found:
            continue
        found[id(current)] = current
        for value in vars(current).values():
            children = value if isinstance(value, list) else [value]
            pending.extend(child for child in children if isinstance(child, BaseCallback))
    return list(found.values())


# What SB3's collect_rollouts hands its callbacks after each env step, and an offline learn() has none of.
ENV_STEP_LOCALS = (
    "actions",
    "buffer_actions",
    "new_obs",
    "rewards",
    "dones",
    "infos",
    "env",
    "num_collected_steps",
    "num_collected_episodes",
)
# SB3 callbacks that count env steps' episodes, which offline training has none of.
EPISODE_CALLBACKS = (StopTrainingOnMaxEpisodes,)


class OfflineLocals(dict):
    """A callback's ``locals`` offline: reading an env step's variable (``dones``, ``infos``, ...) says why it
    is missing instead of SB3's bare KeyError."""

    def __missing__(self, key: str) -> Any:
        if key in ENV_STEP_LOCALS:
            raise KeyError(
                f"{key!r}: offline training never steps the env, so a callback gets no {key!r} (one time step is "
                "one gradient step on the dataset; there are no env steps or episodes)"
            )
        raise KeyError(key)


# Stands in for the replay buffer while SB3's OffPolicyAlgorithm._setup_model runs: that method allocates
# ``buffer_size`` rows whenever it finds no buffer, which a model loaded for acting must not pay for.
_NO_ALLOCATION = object()


if TYPE_CHECKING:
    # To the type checker, the mixin is the SB3 off-policy algorithm it is placed before (BCQ(OfflineAlgorithm,
    # OffPolicyAlgorithm), OfflineTD3(OfflineAlgorithm, TD3)): what it reads and calls of that algorithm is checked
    # against SB3. At run time that algorithm comes after it in the bases, so the MRO is unchanged.
    _SB3Algorithm = OffPolicyAlgorithm
else:
    _SB3Algorithm = object


class OfflineAlgorithm(GuardedUpdates, _SB3Algorithm):
    """
    Offline training for an SB3 off-policy algorithm: a fixed dataset, a gradient-step loop, no env interaction.

    The dataset is the ``replay_buffer`` attribute: an SB3 ``ReplayBuffer`` (or a source that
    :func:`~sb3_bcq.common.buffers.read_dataset` reads), read, checked and attached once by :meth:`set_dataset`,
    sampled through a :class:`~sb3_bcq.common.buffers.TensorDataset`, and never written to.

    An algorithm supplies :meth:`_train_step` (one gradient step on a mini-batch, returning its losses by name) and
    :attr:`_optimizers`; :meth:`train` is the loop around it, shared by every algorithm of the package.
    """

    # The kind of action space the algorithm trains on (DiscreteBCQ and the discrete baselines: spaces.Discrete).
    # Not a ClassVar: FQE, which trains on either kind, sets it on the instance.
    offline_action_space: type[spaces.Space] = spaces.Box

    # The dataset (set_dataset) in place of SB3's replay buffer, or a stand-in while SB3's _setup_model runs.
    replay_buffer: Any

    dataset_path: str | None = None
    # The env the attached dataset was recorded in, by its own record (None: not recorded); saved with the model.
    dataset_env_id: str | None = None
    # Subnormal floats are flushed to zero on the CPU while learn() runs (see sb3_bcq.common.utils.flush_denormal),
    # and the mode found before is restored after; set False on a model to train with the CPU's mode as it is.
    flush_denormal: bool = True
    # torch threads while learn() runs (None: chosen when it starts, one per idle core) and in predict() (None: one
    # unless a count was chosen elsewhere); see sb3_bcq.common.threads.
    num_threads: int | None = None
    # predict()'s `deterministic` flag that acts as the paper does (sb3_bcq.common.evaluation.paper_deterministic):
    # False for the algorithms that sample their actions (BCQ's Eq. 9, VAE-BC).
    paper_deterministic: ClassVar[bool] = True
    _dataset: TensorDataset | None = None
    _dataset_generator: th.Generator | None = None
    # The sampler's state when the model was saved (None: not sampled yet), restored by the first sampling after load.
    _sampler_state: th.Tensor | None = None
    # The buffer's (pos, full) when its content was last checked: a buffer that another agent fills is checked
    # again at learn() only once it has changed.
    _checked_version: tuple[int, bool] | None = None
    # The names of the losses _train_step returns, in order (read from its first call).
    _loss_names: list[str]

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        # Here, once for every offline algorithm, rather than as parameters accepted only to be refused.
        reject_online_arguments(cls.__name__, kwargs)
        return super().__new__(cls)

    def _setup_model(self) -> None:
        self._pending_losses = []
        self._loss_names = []
        # Saved with the model, so that load() can refuse another algorithm's file by name.
        setattr(self, ALGORITHM_KEY, qualified_name(type(self)))
        # SB3's _setup_model allocates `buffer_size` rows whenever it finds no buffer: the dataset is attached by
        # set_dataset, before or after, never made here.
        dataset, self.replay_buffer = self.replay_buffer, _NO_ALLOCATION
        # The policy is built with the algorithm's own arguments added to the user's policy_kwargs, which stay as
        # given: they are what is saved, and what load(..., policy_kwargs=...) compares with.
        given, self.policy_kwargs = self.policy_kwargs, {**self.policy_kwargs, **self._policy_arguments()}
        try:
            super()._setup_model()
        finally:
            self.replay_buffer, self.policy_kwargs = dataset, given

    def _policy_arguments(self) -> dict[str, Any]:
        """What the algorithm passes its policy besides the user's ``policy_kwargs`` (BCQ: its variant)."""
        return {}

    # --- Construction shared by every offline algorithm ------------------------------------------------------------

    def _init_offline(
        self, env: Any, replay_buffer: DatasetSource | LoadedDataset | None, init_setup_model: bool
    ) -> None:
        """
        Finish an offline algorithm's constructor, called last, once the SB3 constructor has run without building
        the networks and the algorithm's own attributes are set: read the dataset, take the spaces from it when
        there is no env, check spaces and the shared hyper-parameters, attach the dataset, build the networks.

        :param env: the env given to the constructor (None: the spaces are the dataset's)
        :param replay_buffer: the dataset given to the constructor, or None (attach one later with ``set_dataset``)
        :param init_setup_model: build the networks now (SB3's ``load`` passes False and builds them itself)
        """
        name = type(self).__name__
        dataset = None if replay_buffer is None else read_dataset(replay_buffer)
        if env is None and dataset is not None:
            self.observation_space, self.action_space = dataset.buffer.observation_space, dataset.buffer.action_space
            self.n_envs = 1
        if env is not None or dataset is not None:
            check_offline_spaces(self.observation_space, self.action_space, name, self.offline_action_space)
        elif init_setup_model:
            raise ValueError(f"{name} needs an env or a replay_buffer to know its observation and action spaces")
        tau, gamma = getattr(self, "tau", 0.0), getattr(self, "gamma", 0.0)
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {self.batch_size}")
        if not 0.0 <= tau <= 1.0 or not 0.0 <= gamma <= 1.0:
            raise ValueError(f"tau and gamma must lie in [0, 1], got tau={tau}, gamma={gamma}")
        self.replay_buffer = None
        if dataset is not None:
            self.set_dataset(dataset)
        if init_setup_model:
            self._setup_model()

    # --- The dataset ------------------------------------------------------------------------------------------------

    def set_dataset(self, source: DatasetSource | LoadedDataset) -> None:
        """
        Attach the dataset to train from: the one path from a source to the model. The source is read once
        (:func:`~sb3_bcq.common.buffers.read_dataset`), its shapes are checked against the model's spaces, and its
        content (empty, non-finite, actions outside their range) when it is not empty; a buffer that another agent
        fills, and so may start empty, is checked again at ``learn()`` once it has changed.

        :param source: an SB3 ``ReplayBuffer``, a ``.pkl``/``.npz`` path, a dataset folder, ``"minari:<id>"``, or a
            :class:`~sb3_bcq.common.buffers.LoadedDataset`
        """
        dataset = read_dataset(source)
        check_buffer_spaces(dataset.buffer, self.observation_space, self.action_space, dataset.env_id)
        env_id = self._env_id()
        if dataset.env_id is not None and env_id is not None and dataset.env_id != env_id:
            # Envs of one shape are not one env (Walker2d-v5 and HalfCheetah-v5 are both 17-d, 6-d).
            raise DatasetError(
                f"the dataset was recorded in {dataset.env_id} but the env is {env_id}. To train on it anyway (data "
                "that really does transfer), drop its record: replay_buffer=sb3_bcq.common.read_dataset(...)"
                ".without_env_id()"
            )
        check_action_bounds(dataset.buffer, self.action_space)
        if env_id is None and dataset.env_id is not None and getattr(self, "verbose", 0) >= 1:
            print(f"{type(self).__name__}: the dataset was recorded in {dataset.env_id}")
        self.replay_buffer = dataset.buffer
        self.dataset_path = dataset.path
        self.dataset_env_id = dataset.env_id
        self._dataset = None
        self._checked_version = None
        if dataset.buffer.full or dataset.buffer.pos > 0:
            self._check_data()

    def _env_id(self) -> str | None:
        """The id of the env the model was given (None: no env, or one made without an id)."""
        env = getattr(self, "env", None)
        if env is None:
            return None
        spec = env.get_attr("spec", [0])[0]
        return getattr(spec, "id", None)

    def _check_data(self, batch_size: int | None = None) -> None:
        """The dataset's content checked (:func:`~sb3_bcq.common.buffers.check_buffer_data`), once per version."""
        buffer = self.replay_buffer
        version = (buffer.pos, buffer.full)
        if version == self._checked_version:
            if batch_size is not None and batch_size > n_transitions(buffer):
                check_buffer_data(buffer, batch_size)  # raises, naming both sizes
            return
        check_buffer_data(buffer, batch_size)
        self._checked_version = version

    def load_replay_buffer(self, path: str | os.PathLike | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        Attach a dataset from disk (SB3's name for it): SB3's pickle (a path or an open file, as SB3 accepts), our
        ``.npz``, or a dataset folder. As in SB3, the buffer is then on the model's device.

        :param path: the dataset's path, or an open binary file of SB3's pickle
        :param truncate_last_traj: kept for SB3 compatibility; meaningless for a fixed dataset
        """
        del truncate_last_traj
        if isinstance(path, str | os.PathLike):
            self.set_dataset(path)
        else:
            # An open file is what SB3's save_replay_buffer wrote there: its pickle, unpickled as SB3 does.
            buffer = load_from_pkl(path, getattr(self, "verbose", 0))
            if not isinstance(buffer, ReplayBuffer):
                raise DatasetError(f"the file holds a {type(buffer).__name__}, not an SB3 ReplayBuffer")
            self.set_dataset(buffer)
        self.replay_buffer.device = self.device

    def _training_data(self, batch_size: int) -> TensorDataset:
        """The dataset as sampled tensors, re-synced if the buffer has grown since the last call."""
        if getattr(self, "_vec_normalize_env", None) is not None:
            # SB3 would normalise sampled observations and rewards with the env's running statistics; a fixed
            # dataset is trained on as stored (Table 1: observations are not normalised), so refuse rather than
            # train a policy on statistics it would not see when acting.
            raise ValueError(
                "offline training uses the dataset as stored and cannot apply VecNormalize statistics: pass an env "
                "without VecNormalize"
            )
        if self.replay_buffer is None:
            raise DatasetError(
                "no dataset to train from: pass replay_buffer=... to the constructor or to load(), or call "
                "set_dataset()"
            )
        if self._dataset is None:
            if self._dataset_generator is None:
                seed = self.seed if self.seed is not None else int(np.random.randint(2**31 - 1))
                self._dataset_generator = th.Generator(device=self.device).manual_seed(seed)
                if self._sampler_state is not None:
                    # A loaded model draws the mini-batches it would have drawn had it not been saved.
                    self._dataset_generator.set_state(self._sampler_state)
            self._dataset = TensorDataset(self.replay_buffer, self.device, self._dataset_generator)
        self._dataset.sync()
        if len(self._dataset) == 0:
            raise DatasetError("the dataset is empty: it holds no transitions")
        if len(self._dataset) < batch_size:
            raise DatasetError(f"batch_size={batch_size} is larger than the dataset ({len(self._dataset)} transitions)")
        return self._dataset

    def _ensure_logger(self) -> None:
        # train() may be called from outside learn() (the concurrent setting): give it a logger that keeps the
        # records without writing anywhere (SB3's configure() would make an empty temporary folder at each call),
        # unless the user set one.
        if not hasattr(self, "_logger"):
            self.set_logger(Logger(folder=None, output_formats=[]))

    # --- The training loop ------------------------------------------------------------------------------------------

    @property
    def _optimizers(self) -> list[th.optim.Optimizer]:
        """Every optimizer that :meth:`_train_step` steps (the learning-rate schedule reaches each)."""
        raise NotImplementedError

    def _train_step(self, batch: Any) -> dict[str, th.Tensor]:
        """
        One gradient step of the algorithm: its losses on the mini-batch, applied with :meth:`_optimize` (or
        :meth:`_optimize_jointly`), then its target updates.

        :param batch: what :meth:`_sample_batch` drew (SB3's ``ReplayBufferSamples`` unless it is overridden)
        :return: the step's 0-d losses and statistics, by logger name (``train/<name>``), always the same names in
            the same order
        """
        raise NotImplementedError

    def _sample_batch(self, dataset: TensorDataset, batch_size: int) -> Any:
        """A mini-batch for :meth:`_train_step`: ``batch_size`` transitions drawn uniformly with replacement."""
        return dataset.sample(batch_size)

    def _stacked_step(self, batch: Any) -> th.Tensor:
        """:meth:`_train_step` with its losses as one 1-d tensor, in the order of ``_loss_names``."""
        losses = self._train_step(batch)
        self._loss_names = list(losses)
        return th.stack(list(losses.values())).detach()

    def _step_runner(self, dataset: TensorDataset, batch_size: int) -> Callable[[], th.Tensor]:
        """What runs one gradient step on a fresh mini-batch and returns its losses (:meth:`_stacked_step`)."""
        return lambda: self._stacked_step(self._sample_batch(dataset, batch_size))

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """
        Run ``gradient_steps`` gradient steps (:meth:`_train_step`) on mini-batches of the dataset, then log the
        means of their losses under ``train/``. May be called from outside ``learn()``, on a buffer that another agent
        is filling (the paper's concurrent setting): the rows added since the last call are picked up.

        :param gradient_steps: number of gradient steps
        :param batch_size: mini-batch size
        """
        self._ensure_logger()
        self.policy.set_training_mode(True)
        self._update_learning_rate(self._optimizers)
        step = self._step_runner(self._training_data(batch_size), batch_size)
        losses = []
        for _ in range(gradient_steps):
            losses.append(step())
            self._n_updates += 1
        if losses:
            self._record_loss_rows(self._loss_names, th.stack(losses, dim=1))

    def _dump_last_logs(self, log_interval: int) -> None:
        """At the end of ``learn()``: dump the steps since the last dump, so that a run shorter than
        ``log_interval`` (or not a multiple of it) is logged too."""
        if log_interval > 0 and self.num_timesteps % log_interval and self.num_timesteps > self._num_timesteps_at_start:
            self.dump_logs()

    def dump_logs(self) -> None:
        self._flush_losses()
        super().dump_logs()

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, Any]:
        # SB3's version resets the env to start collecting; offline training must leave the env as it is.
        self.start_time = time.time_ns()
        if self.ep_info_buffer is None or reset_num_timesteps:
            self.ep_info_buffer = deque(maxlen=self._stats_window_size)
            self.ep_success_buffer = deque(maxlen=self._stats_window_size)
        if reset_num_timesteps:
            self.num_timesteps = 0
            self._episode_num = 0
        else:
            total_timesteps += self.num_timesteps
        self._total_timesteps = total_timesteps
        self._num_timesteps_at_start = self.num_timesteps
        if not self._custom_logger:
            self._logger = utils.configure_logger(
                self.verbose,
                self.tensorboard_log,
                tb_log_name,
                reset_num_timesteps,
            )
        callback = self._init_callback(callback, progress_bar)
        return total_timesteps, callback

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        """
        SB3's callback set-up, with a progress bar that counts gradient steps (SB3's counts env steps through the
        env, which an env-free model has none of), and an error that says so when a callback needs the env
        (``EvalCallback`` compares it with its own) and the model has none.
        """
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, GradientStepProgressBar()])
        for inner in _callback_tree(callback):
            if isinstance(inner, EPISODE_CALLBACKS):
                raise ValueError(
                    f"{type(inner).__name__} counts the episodes of env steps, but offline training never steps the "
                    f"env: {type(self).__name__}.learn(total_timesteps) runs that many gradient steps, which is how to "
                    "bound it"
                )
        try:
            callback.init_callback(self)
        except AssertionError as error:
            if self.get_env() is not None or "get_env()" not in str(error):
                raise
            raise ValueError(
                f"a callback reads the model's env ({', '.join(_callback_names(callback))}), but this "
                f"{type(self).__name__} has none (env=None): training needs no env, but this callback does; pass "
                "env= to the constructor or to load(), or call set_env()"
            ) from error
        return callback

    @property
    def _threads_may_change(self) -> bool:
        """Whether ``learn()`` may change a thread count nobody chose as it trains
        (:func:`~sb3_bcq.common.threads.rebalance_threads`)."""
        return True

    def learn(
        self: SelfOffline,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOffline:
        """
        Train for ``total_timesteps`` gradient steps on the dataset. The env is never stepped; callbacks are called
        once per gradient step, so ``EvalCallback(eval_freq=5000)`` evaluates every 5000 gradient steps. Subnormal
        floats are flushed to zero meanwhile (``flush_denormal``), and the CPU's mode is restored after.

        :param total_timesteps: number of gradient steps
        :param callback: SB3 callback(s) called after every gradient step
        :param log_interval: dump the logger every this many gradient steps (0: never)
        :param tb_log_name: name of the tensorboard run (None: the class name, ``"BCQ"``, ``"BC"``, ...)
        :param reset_num_timesteps: start counting from zero (False: continue a previous ``learn()``)
        :param progress_bar: show SB3's progress bar (tqdm and rich)
        :return: the trained model
        """
        if total_timesteps < 0:
            raise ValueError(f"total_timesteps must be non-negative, got {total_timesteps}")
        if self.replay_buffer is None:
            raise DatasetError(
                "learn() has no dataset to train from: pass replay_buffer=... to the constructor or to load(), or "
                "call set_dataset()"
            )
        self._check_data(self.batch_size)
        if tb_log_name is None:
            tb_log_name = type(self).__name__
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        # Threads first: the flush is set on each thread of the pool, which must be its final size by then.
        with training_threads(self.num_threads, self._threads_may_change), flush_denormal(self.flush_denormal):
            # One mapping for every callback (SB3 hands each the same locals): see OfflineLocals.
            callback.on_training_start(OfflineLocals(locals()), globals())
            while self.num_timesteps < total_timesteps:
                rebalance_threads()
                self.train(gradient_steps=1, batch_size=self.batch_size)
                self.num_timesteps += 1
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                callback.update_locals(locals())
                if not callback.on_step():
                    break
                if log_interval > 0 and self.num_timesteps % log_interval == 0:
                    self.dump_logs()
            self._dump_last_logs(log_interval)
            self._flush_losses()
            callback.on_training_end()
        return self

    @classmethod
    def load(
        cls: type[SelfOffline],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfOffline:
        """
        SB3's ``load``, once the file is known to be an intact SB3 model saved by this algorithm: a missing,
        truncated or damaged file, a zip that is no SB3 model, and another algorithm's model are refused with a
        :class:`~sb3_bcq.common.model_files.ModelFileError` naming the file (before anything is unpickled).

        :param path: the model file (SB3 adds ``.zip`` to a name without suffix), or an open file
        :param env: the env (None: the model acts without one)
        :param device: torch device
        :param custom_objects: SB3's replacements for saved objects
        :param print_system_info: print the saving and the current system's versions
        :param force_reset: reset the env before the next ``learn()``
        :param kwargs: attributes to set on the loaded model (``replay_buffer=`` attaches a dataset)
        :return: the model
        """
        if isinstance(path, str | os.PathLike):
            check_model_file(path, cls)
        dataset = kwargs.pop("replay_buffer", None)
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if dataset is not None:
            model.set_dataset(dataset)
        return model

    def export_onnx(self, path: str | os.PathLike, overwrite: bool = False) -> pathlib.Path:
        """
        Write the policy's ``predict(obs, deterministic=True)`` as an ONNX file: a batch of observations in, actions
        in env units out (:func:`sb3_bcq.common.onnx_export.export_onnx`; for BCQ, Eq. 9 at its fixed latents).
        Needs the ``export`` extra.

        :param path: the ``.onnx`` file (written under a temporary name, then renamed into place)
        :param overwrite: replace an existing file (otherwise it is refused)
        :return: the path
        """
        policy = self.policy
        return export_onnx(policy, path, overwrite, metadata={"algorithm": type(self).__name__})

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        SB3's ``predict``, on ``num_threads`` torch threads where set (or another count someone chose), else on one
        (:func:`sb3_bcq.common.threads.inference_threads`): torch's default of one thread per core makes each
        action several times slower while another process keeps a core busy. During ``learn()`` the training's
        count stays.
        """
        with inference_threads(self.num_threads):
            return super().predict(observation, state, episode_start, deterministic)

    def save(self, path: str | pathlib.Path | io.BufferedIOBase, *args: Any, **kwargs: Any) -> None:
        """SB3's ``save``, with the mini-batch sampler's state: a loaded model resumes its sequence of batches."""
        if self._dataset_generator is not None:
            self._sampler_state = self._dataset_generator.get_state()
        super().save(path, *args, **kwargs)

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_dataset",
            "_dataset_generator",
            "_guard",
            "_pending_losses",
            "_deferred_optimizers",
            "_checked_version",
            "_loss_names",
        ]
