"""``python -m sb3_bcq.evaluate fqe --model MODEL.zip --dataset DIR``: off-policy evaluation of a saved policy.

Fitted Q Evaluation (:class:`sb3_bcq.evaluation.FQE`) learns Q^π of the model's policy from the dataset and prints
the estimated value of the dataset's initial states and of its state-action pairs. With ``--true-value`` it also
computes the Monte Carlo value of the same policy from the dataset's stored simulator states, with the estimator of
the experiments' true values (:class:`sb3_bcq.evaluation.true_values.TrueValueEstimator`), and prints both with their
gap:

- **state-action pairs**: pairs drawn from the dataset; the simulator is put back into each stored state, the
  stored action taken, then π followed (Appendix C's true value), beside FQE's Q at the same pairs;
- **initial states**: the dataset's episode starts, restored the same way, π's own first action taken, beside FQE's
  Q(s₀, π(s₀)) at the same states.

FQE bootstraps through time-limit ends (its Q is the value of an episode that a time limit does not cut), while the
rollouts stop at the env's time limit, counted from the stored step of the episode, as in the experiments;
``--mc-steps H`` instead runs every rollout H steps past its start whatever the env's time limit, the value FQE
estimates to within γ^H.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_bcq.common.buffers import DatasetError
from sb3_bcq.common.files import OutputBusyError, atomic_path, claimed_output
from sb3_bcq.common.model_files import ModelFileError
from sb3_bcq.datasets import Dataset, load_dataset
from sb3_bcq.evaluation import FQE, FQEEstimate, episode_starts, load_model, model_algorithms
from sb3_bcq.evaluation.true_values import PAPER_TRUE_VALUE_PAIRS, TrueValue, TrueValueEstimator

DEFAULT_STEPS = 10_000
# A time limit no rollout reaches: with --mc-steps the estimator's max_steps ends every rollout instead.
_UNLIMITED = 2**31 - 1


@dataclass(frozen=True)
class TrueValues:
    """
    Monte Carlo values of the evaluated policy beside FQE's, at the same states.

    :param initial: from restored episode starts, π's first action (``q``: FQE's Q(s₀, π(s₀)))
    :param pairs: from restored dataset pairs, the stored action first (``q``: FQE's Q(s, a))
    :param horizon: steps each rollout was cut at (None: the env's time limit)
    """

    initial: TrueValue
    pairs: TrueValue
    horizon: int | None


def _env_factory(env_id: str, horizon: int | None) -> Callable[[], gym.Env]:
    if horizon is None:
        return lambda: gym.make(env_id)
    return lambda: gym.make(env_id, max_episode_steps=_UNLIMITED)


def _start_pairs(fqe: FQE, buffer: ReplayBuffer, starts: np.ndarray) -> ReplayBuffer:
    """The episode starts with π's first action, as a buffer the estimator can draw pairs from."""
    rows, columns = np.divmod(starts, buffer.n_envs)
    obs = buffer.observations[rows, columns]
    assert fqe.evaluated is not None
    first = fqe.evaluated(th.as_tensor(obs, dtype=th.float32, device=fqe.device)).cpu().numpy()
    pairs = ReplayBuffer(len(starts), buffer.observation_space, buffer.action_space, device="cpu")
    pairs.observations[:, 0] = obs
    pairs.actions[:, 0] = first
    pairs.rewards[:, 0] = np.nan  # π's first reward is not in the data: the replay check means nothing here
    pairs.pos, pairs.full = 0, True
    return pairs


def true_values(
    fqe: FQE,
    dataset: Dataset,
    env_id: str,
    n_samples: int = PAPER_TRUE_VALUE_PAIRS,
    horizon: int | None = None,
    seed: int = 0,
) -> TrueValues:
    """
    The evaluated policy's Monte Carlo values from the dataset's stored simulator states (see the module
    docstring), each over ``n_samples`` states drawn with replacement, with the experiments' true-value estimator.

    :param fqe: a trained FQE with its evaluated policy attached
    :param dataset: its dataset, with simulator states
    :param env_id: the dataset's env
    :param n_samples: rollouts per value (100, Appendix C)
    :param horizon: cut every rollout after this many steps, ignoring the env's time limit (None: the env's time
        limit, counted from the stored step of the episode)
    :param seed: seeds the draws and the envs
    :return: the two values, FQE's beside each
    """
    states = dataset.sim_states
    if states is None:
        reason = (dataset.provenance.get("sim_state") or {}).get("reason") or "the dataset stores no simulator states"
        raise DatasetError(f"no true value for this dataset: {reason}")
    if not isinstance(dataset.buffer.action_space, spaces.Box):
        raise DatasetError("true values are computed for Box action spaces (the experiments' protocol)")
    evaluated = fqe._policy()

    def act(obs: np.ndarray) -> np.ndarray:
        return np.asarray(evaluated.predict(obs)[0])

    factory, gamma = _env_factory(env_id, horizon), float(fqe.gamma)
    pairs_estimator = TrueValueEstimator(factory, states, n_samples, horizon, seed=seed)
    starts = episode_starts(dataset.buffer)
    start_estimator = TrueValueEstimator(
        factory, None, n_samples, horizon, seed=seed + 1, restore=lambda env, i: states.restore(env, int(starts[i]))
    )
    try:
        pairs = pairs_estimator.estimate(fqe, dataset.buffer, gamma, act=act)
        initial = start_estimator.estimate(fqe, _start_pairs(fqe, dataset.buffer, starts), gamma, act=act)
    finally:
        pairs_estimator.close()
        start_estimator.close()
    return TrueValues(initial, pairs, horizon)


def _standard_error(value: TrueValue) -> float:
    return float(np.std(value.returns) / np.sqrt(len(value.returns)))


def report(estimate: FQEEstimate, truth: TrueValues | None = None) -> str:
    """:return: FQE's estimates (and the true values with their gaps) as text"""
    lines = [
        f"  initial states      Q(s0, pi(s0)) mean {estimate.initial_state_value:10.3f}   "
        f"(std {estimate.initial_state_std:.3f} over {estimate.n_initial_states} states)",
        f"  state-action pairs  Q(s, a) mean       {estimate.state_action_value:10.3f}   ({estimate.n_pairs} pairs)",
    ]
    if estimate.out_of_bounds:
        low, high = estimate.value_bounds
        lines.append(
            f"  WARNING: outside [{low:.3f}, {high:.3f}], the discounted returns the dataset's rewards can add up "
            "to: FQE has extrapolated to actions the dataset does not cover (or diverged); do not trust it"
        )
    if truth is not None:
        limit = "the env's time limit" if truth.horizon is None else f"{truth.horizon} steps"
        lines.append(
            f"true value (Monte Carlo from the stored simulator states, rollouts to {limit}, "
            f"{len(truth.pairs.returns)} draws each):"
        )
        for name, value in (("initial states", truth.initial), ("state-action pairs", truth.pairs)):
            gap = value.q_mean - value.mean
            relative = f" ({100 * gap / abs(value.mean):+.1f}%)" if value.mean != 0 else ""
            lines.append(
                f"  {name:<18}  FQE {value.q_mean:10.3f}   true {value.mean:10.3f} +- {_standard_error(value):.3f} "
                f"(s.e.)   gap {gap:+.3f}{relative}"
            )
        lines.append(f"  replayed first rewards differ from the dataset's by at most {truth.pairs.replay_error:.3g}")
    return "\n".join(lines)


def _net_arch(text: str) -> list[int]:
    try:
        sizes = [int(size) for size in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--net-arch takes comma-separated layer sizes, got {text!r}") from None
    if not sizes or min(sizes) < 1:
        raise argparse.ArgumentTypeError(f"--net-arch takes positive layer sizes, got {text!r}")
    return sizes


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sb3_bcq.evaluate", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    fqe = commands.add_parser("fqe", help="Fitted Q Evaluation of a saved policy from a dataset")
    fqe.add_argument("--model", required=True, help="the saved policy (an SB3 .zip of any algorithm of ours or SB3's)")
    fqe.add_argument("--dataset", required=True, help="the dataset folder")
    fqe.add_argument(
        "--algo", choices=sorted(model_algorithms()), help="the model's algorithm (default: from the file)"
    )
    fqe.add_argument("--env", help="the dataset's env id (default: its provenance's)")
    fqe.add_argument("--steps", type=int, default=DEFAULT_STEPS, help=f"gradient steps ({DEFAULT_STEPS})")
    fqe.add_argument("--gamma", type=float, default=0.99, help="discount (0.99)")
    fqe.add_argument("--learning-rate", type=float, default=1e-3, help="Adam learning rate (1e-3)")
    fqe.add_argument("--batch-size", type=int, default=256, help="mini-batch size (256)")
    fqe.add_argument("--target-update-interval", type=int, default=20, help="gradient steps per iteration (20)")
    fqe.add_argument("--tau", type=float, default=1.0, help="target update rate (1: a copy per iteration)")
    fqe.add_argument("--net-arch", type=_net_arch, default=None, help="Q's hidden layers, e.g. 256,256 (default)")
    fqe.add_argument(
        "--stochastic",
        action="store_true",
        help="evaluate the stochastic policy, a fresh action sample at every call (default: its deterministic action)",
    )
    fqe.add_argument("--seed", type=int, default=0, help="seed of FQE and of the true-value draws (0)")
    fqe.add_argument("--device", default="auto", help="torch device (auto)")
    fqe.add_argument("--save", help="save the trained FQE as this .zip")
    fqe.add_argument("--overwrite", action="store_true", help="replace an existing --save file")
    fqe.add_argument("--true-value", action="store_true", help="also compute the Monte Carlo value and the gap")
    fqe.add_argument(
        "--samples", type=int, default=PAPER_TRUE_VALUE_PAIRS, help="rollouts per true value (100, Appendix C)"
    )
    fqe.add_argument(
        "--mc-steps", type=int, default=None, help="rollout length, ignoring the env's time limit (default: to it)"
    )
    fqe.add_argument("--progress-bar", action="store_true", help="show SB3's progress bar")
    return parser


def run_fqe(args: argparse.Namespace) -> str:
    """Train FQE as ``args`` say; :return: the report"""
    if args.steps < 1:
        raise ValueError(f"--steps must be positive, got {args.steps}")
    folder = pathlib.Path(args.dataset)
    dataset = load_dataset(folder)
    env_id = args.env or dataset.provenance.get("env_id")
    if args.true_value and not env_id:
        raise ValueError("--true-value needs the env: the dataset's provenance does not name it, pass --env")
    model = load_model(args.model, args.algo, device=args.device)
    fqe = FQE(
        model,
        dataset.buffer,
        learning_rate=args.learning_rate,
        batch_size=args.batch_size,
        tau=args.tau,
        gamma=args.gamma,
        target_update_interval=args.target_update_interval,
        deterministic=not args.stochastic,
        policy_kwargs=None if args.net_arch is None else {"net_arch": args.net_arch},
        seed=args.seed,
        device=args.device,
    )
    fqe.dataset_path, fqe.evaluated_path = str(folder), str(args.model)
    if args.save:
        # Refused now rather than after training.
        with claimed_output(args.save, args.overwrite, folder=False):
            pass
    fqe.learn(args.steps, progress_bar=args.progress_bar)
    estimate = fqe.estimate()
    truth = (
        true_values(fqe, dataset, env_id, args.samples, args.mc_steps, args.seed)
        if args.true_value and env_id
        else None
    )
    if args.save:
        with claimed_output(args.save, args.overwrite, folder=False), atomic_path(args.save) as tmp:
            fqe.save(tmp)
    mode = "stochastic" if args.stochastic else "deterministic"
    header = (
        f"FQE of {type(model).__name__} ({args.model}, {mode} actions) on {folder} ({estimate.n_pairs} transitions, "
        f"{estimate.n_initial_states} initial states), {args.steps} gradient steps, gamma {estimate.gamma}:"
    )
    return "\n".join([header, report(estimate, truth)])


def main(argv: Sequence[str] | None = None) -> int:
    """
    :param argv: the arguments (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        print(run_fqe(args))
    except (ValueError, FileExistsError, FileNotFoundError, ModelFileError, OutputBusyError) as error:
        parser.exit(2, f"{parser.prog} {args.command}: error: {error}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
