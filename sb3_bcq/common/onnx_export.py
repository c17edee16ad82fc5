"""ONNX export of a policy's deterministic action, in env units, for a batch of observations.

The exported graph is the policy's own ``_predict(obs, deterministic=True)`` (what SB3's ``predict`` calls) followed
by what ``predict`` does after it: a policy that squashes its output (``squash_output``, every continuous policy of
the package) is unscaled from [-1, 1] to [low, high], any other Box policy is clipped to the bounds, a Discrete
policy returns int64 action indices. For BCQ that graph is Eq. 9 with the fixed latents: the decoder at the 100
fixed latent draws, the perturbation model, the critic, and the argmax over each state's 100 candidates.

Needs the ``export`` extra (``onnx``; ``onnxruntime`` to run the file).
"""

from __future__ import annotations

import os
import pathlib
import warnings
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from torch import nn

from sb3_bcq.common.files import atomic_path, claimed_output

OBSERVATION_NAME = "observation"
ACTION_NAME = "action"
# Opset 17 is read by every onnxruntime of the last years; nothing in the policies needs a newer operator.
DEFAULT_OPSET = 17


class ActingGraph(nn.Module):
    """
    A policy's deterministic action in env units, as one module of tensors: (batch, *obs_shape) -> (batch,
    *action_shape) float32 for a Box action space, (batch,) int64 for a Discrete one.

    :param policy: an SB3 policy (the package's or SB3's) with a Box observation space
    """

    # A Box action space's bounds (registered buffers).
    low: th.Tensor
    high: th.Tensor

    def __init__(self, policy: BasePolicy) -> None:
        super().__init__()
        self.policy = policy
        self.action_space = policy.action_space
        if isinstance(self.action_space, spaces.Box):
            self.register_buffer("low", th.as_tensor(self.action_space.low, dtype=th.float32))
            self.register_buffer("high", th.as_tensor(self.action_space.high, dtype=th.float32))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        actions = self.policy._predict(obs, deterministic=True)
        if isinstance(self.action_space, spaces.Discrete):
            return actions.reshape(-1).long()
        actions = actions.reshape(-1, *(self.action_space.shape or ()))
        if self.policy.squash_output:
            return self.low + 0.5 * (actions + 1.0) * (self.high - self.low)  # SB3's unscale_action
        return th.maximum(th.minimum(actions, self.high), self.low)  # SB3's predict clips the others


def check_exportable(policy: Any) -> BasePolicy:
    """
    :param policy: what is to be exported
    :return: it, when it is an SB3 policy the export supports
    :raises ValueError: naming what is unsupported
    """
    if not isinstance(policy, BasePolicy):
        raise ValueError(f"ONNX export takes an SB3 policy, got {type(policy).__name__}")
    if not isinstance(policy.observation_space, spaces.Box):
        raise ValueError(f"ONNX export needs a Box observation space (an array), got {policy.observation_space}")
    if not isinstance(policy.action_space, spaces.Box | spaces.Discrete):
        raise ValueError(f"ONNX export supports Box and Discrete action spaces, got {policy.action_space}")
    return policy


def input_dtype(observation_space: spaces.Space) -> np.dtype:
    """
    The dtype of the exported graph's input: float32 for any floating observation space (the networks compute in
    float32 and SB3's preprocessing casts to it first, so a float64 observation acts the same), the space's own
    dtype otherwise (uint8 images, normalised inside the graph).
    """
    dtype = np.dtype(observation_space.dtype)
    return np.dtype(np.float32) if np.issubdtype(dtype, np.floating) else dtype


def export_onnx(
    policy: BasePolicy,
    path: str | os.PathLike,
    overwrite: bool = False,
    metadata: dict[str, str] | None = None,
    opset_version: int = DEFAULT_OPSET,
) -> pathlib.Path:
    """
    Write a policy's deterministic action (:class:`ActingGraph`) as an ONNX file with a dynamic batch dimension:
    input ``observation`` ``(batch, *obs_shape)`` of :func:`input_dtype`, output ``action``. The file is
    written under a temporary name and renamed into place once complete and checked by ``onnx.checker``.

    The graph is traced with torch's TorchScript-based exporter (``dynamo=False``): it is present in the torch this
    package pins, needs no ``onnxscript``, and exports a BCQ policy in under a second where torch.export took ten
    times longer here; the policies have no data-dependent control flow, so tracing records them exactly. Its
    deprecation warning is silenced here for that reason.

    :param policy: an SB3 policy with a Box observation space and a Box or Discrete action space
    :param path: the ``.onnx`` file
    :param overwrite: replace an existing file (otherwise it is refused)
    :param metadata: string pairs stored in the file's ``metadata_props`` (beside the spaces, always stored)
    :param opset_version: the ONNX opset
    :return: the path
    """
    try:
        import onnx
    except ImportError as error:
        raise ImportError("ONNX export needs the export extra: pip install 'sb3_bcq[export]'") from error
    policy = check_exportable(policy)
    path = pathlib.Path(path)
    observation_space = policy.observation_space
    assert isinstance(observation_space, spaces.Box)  # check_exportable refused any other
    dtype = input_dtype(observation_space)
    # Two observations: a batch of one could let the tracer fold the batch dimension into constants.
    example = th.as_tensor(
        np.random.default_rng(0).standard_normal((2, *observation_space.shape)).astype(dtype), device=policy.device
    )
    graph = ActingGraph(policy).to(policy.device)
    policy.set_training_mode(False)
    properties = {
        "observation_shape": str(list(observation_space.shape)),
        "observation_dtype": str(dtype),
        "action_space": repr(policy.action_space),
        **(metadata or {}),
    }
    with claimed_output(path, overwrite, folder=False), atomic_path(path) as tmp:
        with warnings.catch_warnings(), th.no_grad():
            warnings.filterwarnings("ignore", message=".*legacy TorchScript-based ONNX export.*")
            warnings.filterwarnings("ignore", message=".*feature will be removed.*")
            # Advanced indexing is exported as Gather, wrong only for negative indices; the policies index with
            # argmax results and aranges, never negative.
            warnings.filterwarnings("ignore", message=".*aten::index operator of advanced indexing.*")
            # A distribution's argument validation (SAC's Gaussian) is a check that passes, not data flow.
            warnings.filterwarnings("ignore", category=th.jit.TracerWarning, module="torch.distributions")
            th.onnx.export(
                graph,
                (example,),
                str(tmp),
                input_names=[OBSERVATION_NAME],
                output_names=[ACTION_NAME],
                dynamic_axes={OBSERVATION_NAME: {0: "batch"}, ACTION_NAME: {0: "batch"}},
                opset_version=opset_version,
                dynamo=False,
            )
        model = onnx.load(str(tmp))
        for key, value in properties.items():
            model.metadata_props.add(key=key, value=value)
        onnx.checker.check_model(model)
        onnx.save(model, str(tmp))
    return path


def predict_gap(policy: BasePolicy, path: str | os.PathLike, n_observations: int = 64, seed: int = 0) -> float:
    """
    Run an exported file with onnxruntime on random observations of the policy's space and compare it with the
    policy's ``predict(deterministic=True)``.

    :param policy: the policy that was exported
    :param path: the ``.onnx`` file
    :param n_observations: observations in the batch
    :param seed: seeds the observations
    :return: the largest absolute difference between the two actions
    """
    try:
        import onnxruntime
    except ImportError as error:
        raise ImportError("running an ONNX file needs the export extra: pip install 'sb3_bcq[export]'") from error
    space = policy.observation_space
    space.seed(seed)
    obs = np.stack([space.sample() for _ in range(n_observations)])
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    exported = session.run(None, {OBSERVATION_NAME: obs.astype(input_dtype(space))})[0]
    expected, _ = policy.predict(obs, deterministic=True)
    return float(np.max(np.abs(exported.astype(np.float64) - np.asarray(expected, dtype=np.float64))))
