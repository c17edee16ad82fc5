"""Named experiment sizes: ``tiny`` (tests), ``small`` (a 2-core CPU in hours), ``medium`` (one Hopper-v5 setting
in at most three hours on 2 cores), ``paper`` (Appendix C).

Every size in a grid comes from one :class:`Scale`; a grid file may override single fields (``overrides:``).

``paper``
    The paper's sizes as the issue states them: 1M-transition buffers (Batch 1: a DDPG trained for 1M steps; Batch 3:
    1M expert transitions), experts from 15 DDPG seeds of 1M steps keeping the best 5 (each seed's final model,
    ranked by its evaluation), Batch 4's 100k noisy transitions, Appendix B's 5000 random transitions, 300k
    iterations (the length of the x-axes of Figures 2-5), 5 seeds, the protocol of Appendix C (evaluation every
    5000 iterations over 10 episodes, value estimates every 2500 over mini-batches of 100, true values from 100
    buffer pairs). The concurrent setting runs its behavioural DDPG for as many steps as the others train (300k),
    since there one iteration is one env step; Appendix C's "1 million time steps" would give that setting alone 3.3
    times the iterations of the plotted range.

``small``
    A stated reduction that fits all four Hopper-v5 settings (fixed, concurrent, imitation, robust imitation) x the
    five algorithms (BCQ, offline DDPG, discretized DQN, BC, VAE-BC) x **3 seeds** on a 2-core CPU in about six
    and a quarter hours, eight and three quarters with the author's code beside BCQ (:file:`grids/hopper_small.yml`).
    (Measured for its earlier two-seed version: 9.1 task-hours for its 50 Hopper-v5 tasks, two at a time;
    docs/RESULTS.md.)

    The arithmetic, with the rates of :data:`RATES` (gradient steps per second, one torch thread, 400-300
    networks, batch 100, measured on the project's 2-core machine after the speed fixes): BCQ 22.2, offline DDPG
    51.6, DQN 126.9, BC 200.2, VAE-BC 103.8, together 0.0869 s per iteration for the five; the author's BCQ 17.4
    (0.0575 s); the behavioural DDPG and the expert TD3 140 env steps per second (their own training included; 65
    before subnormals were flushed). With S seeds, I iterations, T behavioural and T_e expert steps:

    - offline settings (fixed, imitation, noisy): 3 x S x I x 0.0869 s;
    - concurrent: each cell also runs its own behavioural DDPG, S x I x (0.0869 + 5/140) = S x I x 0.123 s;
    - data: fixed buffers S x T/140 s, experts K x T_e/140 s (with ``expert_keep_best``, plus K x T_e/F evaluations of
      E episodes, ~1 ms per step), imitation and noisy collection ~1 ms per transition;
    - protocol: the evaluations (ceil(I/5000) of 10 episodes) and true values (ceil(I/true_value_freq) of 100
      rollouts) at the assumed 500 steps an episode: BCQ's ~3 ms per step with its 100 candidates and ~2.7 ms per
      env-step of the lockstep rollouts add about 40% to its runs (16 s an evaluation, 135 s a true value); the
      others' 2 s and 10 s are negligible.

    The issue's example (T = T_e = 100k, I = 50k, S = 3) costs 3 x 3 x 50k x 0.0869 + 3 x 50k x 0.123 = 39.1k +
    18.4k s of training, plus ~6k s of data and ~12k s of protocol: ~76k CPU-seconds, 10.5 hours on 2 cores. It does
    not fit.
    The iterations are what BCQ needs most (in the paper it takes tens of thousands of iterations to reach the
    behavioural return on the fixed buffer), and seeds what the issue asks for (three, 0-2): ``small`` keeps **3
    seeds**, buffers of **100k** transitions (T = 100k env steps for the behavioural DDPGs), experts of **200k** env
    steps (T_e; their batches of 100k transitions), **25k iterations** for every algorithm and setting (concurrent: 25k
    env steps), and 4 experts of which the best 3 are kept, so that each seed imitates its own expert (seed i uses
    expert i % ``keep_experts``; the paper keeps 5 of 15 for its 5 seeds; with 2 of 3, seeds 0 and 2 would share one and
    their spread would understate the spread over demonstrators). Each expert is the best checkpoint of its run
    (``expert_keep_best``; the paper keeps the final model): a noise-free evaluation every ``expert_eval_freq`` =
    5000 env steps, 39 during the run and the final one, 10 episodes each, so at most 40 x 10 x 1000 = 400k policy
    steps per expert at ~1 ms each (an actor in Hopper, the collection rate of :data:`RATES`): 400 s at worst
    beside its 1.4k s of training, 200 s with the estimate's 500-step episodes, 0.8k s for the four; keeping a
    snapshot is a ~2 MB in-memory save (~50 ms) at each improvement. DDPG's evaluations swing (a 100k-step
    behavioural run scored 1220 at 70k steps and 260 at 80k, docs/RESULTS.md), and the experts chosen by their
    final evaluation scored 241-273, 231-1009 when regenerated. **The experts are TD3s** (``expert_algo="td3"``,
    :func:`~sb3_bcq.datasets.behavioral.make_expert_td3`: SB3's TD3 with the TD3 paper's settings, trained like
    the DDPG), a stated deviation from the paper's DDPG experts that issue 15 allows (the author advises either,
    sfujim/BCQ issue #11). The DDPG experts of 100k steps, each its best checkpoint, stayed below the 1000 that
    Batches 3 and 4 need: seeds 1000 and 1001 scored 239 and 865 (2026-12-16, commit 810a4be), and 1002 and 1003,
    stopped at 30k and 20k steps, had evaluated at 151-211 and 147-995. Longer DDPG training would put 0.2 h of
    wall clock per 100k steps on every run's critical path with no sign that it would get there (seed 1000 stayed
    at 160-240 from 10k to 100k steps). The TD3s' best checkpoints at 100k steps scored 1035 and 759 (seeds 1000
    and 1001, the same commit), also short of 1000, so the experts train for 200k steps. Batches 1 and 2 keep the
    paper's DDPG.
    Cost (:func:`estimate_seconds`, summed by ``--dry-run``): per run, BCQ 1126 + 80 + 405 = 1611 s, offline DDPG
    524 s, DQN 237 s, BC 135 s, VAE-BC 251 s (2758 s a seed and setting); offline training with its protocol
    3 x 3 x 2758 = 24.8k s, concurrent 11.0k s (BCQ's cell 1.8k s), data 9.3k s (fixed buffers 2.1k, experts
    6.5k with their evaluations, collection 0.6k): about 45.0k CPU-seconds, **6.3 hours on 2 cores** with the
    grid's two workers kept busy (the scheduler simulated on these estimates: 6.3 h; the longest chain of dependent
    tasks, an expert, its ranking, a batch and a BCQ run, 1.0 h). The author's code on the batches of the fixed,
    imitation and noisy settings (not concurrent: see :mod:`sb3_bcq.experiments.planning`) adds 9 runs of
    25k/17.4 + 80 + 3 x 160 = 2.0k s (it acts one state at a time): 18.0k s, **8.8 hours** in all. Appendix
    B's random study (:file:`grids/random_small.yml`, Figure 5, two envs) adds 12.8k s, 1.8 hours, 3.4 with the
    author's code.

    25k iterations are 8% of the paper's 300k. In Figures 3-4 most of BCQ's and the baselines' separation appears
    within the first 50k iterations, so the shape of the comparison should show; the late divergence of DDPG's and
    DQN's value estimates and anything slower will not. Three seeds give a band and an IQM, not a standard
    deviation to trust. The concurrent setting is the most reduced: its behavioural DDPG sees only 25k steps of
    Hopper.

``medium``
    One Hopper-v5 setting, robust imitation (Batch 4, ``noisy``: Figure 4, the paper's headline), x the five
    algorithms x 3 seeds with its data, in at most **three hours on 2 cores** (:file:`grids/noisy_medium.yml`, two
    workers). It grows the training, not the data. The iterations come first: small's 25k are 8% of the paper's
    300k, and Figure 4's claims (BCQ far above the noisy demonstrator, "in remarkably few iterations", where the
    deep RL and the imitation baselines stay poor) are about the learning curves. The data is already
    close to what the budget allows: the noisy batch is the paper's own size (100k transitions), and the experts
    lie on every run's critical path, 4 of them two at a time, so each 100k env steps more per expert would put
    2 x 714 s = 0.4 h of wall clock before any training.
    So every data field is small's (200k-step TD3 experts, 4 kept 3, the best checkpoint every 5000 steps, 100k noisy
    transitions, the same checkpoint cadence): the data tasks are the same tasks as small's, and a finished small
    grid's ``data/`` copied into a medium folder is reused as it is (the run then takes its training, ~1.9 h
    estimated). Measured (docs/RESULTS.md, issue 15): from small's copied data the 15 runs took 50 minutes of wall
    clock on the 2-core Intel Xeon (BCQ 907 s a run with the other core busy), so :data:`RATES` overstate this
    machine's times by about 2x and the estimates below are upper bounds.

    The arithmetic (:func:`estimate_seconds` with :data:`RATES`, I = **45k iterations**, 9 evaluations, value
    estimates every 2500, true values every **15k**: 3, as small has):

    - per seed: BCQ 45k/22.2 = 2027 s + 9 x 16 s + 3 x 135 s = 2576 s; offline DDPG 872 + 18 + 30 = 920 s; DQN
      355 + 18 + 30 = 403 s; BC 225 + 18 = 243 s; VAE-BC 434 + 18 = 452 s: 4594 s, and **13.8k s** for 3 seeds;
    - data: 4 experts x (200k/140 = 1429 s + 40 x 10 x 500 steps at 1 ms = 200 s) = 6.51k s, their ranking ~1 s,
      3 noisy batches of 100k transitions at 1 ms = 0.3k s: **6.8k s**;
    - total **20.6k CPU-seconds** (5.7 CPU-hours), **2.87 hours with 2 workers**: the experts two at a time
      (2 x 1629 s), then the batches and the 15 runs, longest first, both workers busy to the end (the scheduler
      simulated on these estimates, ``--dry-run``: 2.9 h). No task dominates: the longest chain, an expert, its
      ranking, a batch and a BCQ run, is 1629 + 1 + 100 + 2576 s = 1.2 h.
    - 50k iterations would need 3.01 h (over), 40k 2.76 h. The author's code (3 runs of 45k/17.4 = 2586 s +
      144 s + 3 x 160 s = 3.2k s) would add 9.6k CPU-seconds, 1.35 h: 4.2 h, over the budget; the grid leaves it
      out, and :file:`grids/noisy_medium_author.yml` adds it afterwards in the same folder, on the same batches.
    - The other settings are not budgeted at this size (concurrent steps follow the iterations, 45k): all four
      Hopper-v5 settings at ``medium`` would take about 10.8 h on 2 cores.

``tiny``
    Seconds-long runs for the tests: Pendulum-v1 or InvertedPendulum-v5, a few hundred steps, 32-32 networks.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass
from typing import Any

from sb3_bcq.datasets.behavioral import BEHAVIORAL_ALGOS

# Appendix C's protocol.
PAPER_EVAL_FREQ = 5_000
PAPER_EVAL_EPISODES = 10
PAPER_VALUE_FREQ = 2_500
PAPER_VALUE_BATCH = 100
PAPER_TRUE_VALUE_PAIRS = 100
PAPER_SEEDS = 5

RATES: dict[str, float] = {
    # Gradient steps per second, one torch thread, 400-300 networks, batch 100, Hopper-v5, subnormals flushed:
    # docs/benchmarks.md, 2026-12-16 (commit 151841b, the 2-core Intel Xeon, idle). offline_td3 and offline_sac
    # were measured earlier, while other work shared the cores.
    "bcq": 22.2,
    "offline_ddpg": 51.6,
    "offline_td3": 35.0,
    "offline_sac": 25.0,
    "dqn_discretized": 126.9,
    "bc": 200.2,
    "vae_bc": 103.8,
    # The author's early code (sfujim/BCQ 115f77d, sb3_bcq.experiments.author_code): 19.3 steps/s measured on two
    # threads (docs/benchmarks.md, same run); one thread is not measured, and its rate taken as ours scales (0.9x).
    "author_bcq": 17.4,
    # Behavioural DDPG (Appendix D's, Hopper-v5) or expert TD3: env steps per second, their own training included,
    # subnormals flushed, two runs sharing the 2 cores: 100k-step experts with 20 evaluations each took 715 and
    # 723 s (DDPG) and 707 s (TD3), 2026-12-16 (commit 810a4be, an Intel Xeon); before the flush, 65.
    "behavioral": 140.0,
    # Collecting a dataset with a fixed policy: transitions per second.
    "collect": 1_000.0,
}
"""Measured rates used by :func:`estimate_seconds` (see the module docstring)."""

# Seconds per policy step when acting, for the protocol's evaluations and true values (BCQ scores 100 candidates).
ACT_SECONDS = {"bcq": 3.2e-3, "author_bcq": 3.2e-3, "default": 4e-4}
# Seconds per env-step of the batched true-value rollouts (per rollout, the batched network call shared out).
ROLLOUT_SECONDS = {"bcq": 2.7e-3, "author_bcq": 3.2e-3, "default": 2e-4}  # the author's acts one state at a time
# Assumed average episode length of an evaluation and of a true-value rollout (Hopper's time limit is 1000).
ASSUMED_EPISODE_STEPS = 500


@dataclass(frozen=True)
class Scale:
    """
    The sizes of one experiment grid.

    :param name: the scale's name
    :param n_seeds: seeds per setting (5, Appendix C), used when a grid names no seeds
    :param behavioral_steps: env steps of the Batch 1 DDPG, the fixed buffer's size (1M)
    :param expert_steps: env steps of each expert DDPG (1M)
    :param n_experts: DDPG seeds trained for experts (15, Batch 3)
    :param keep_experts: best experts kept (5, Batch 3); seed i of a grid uses expert ``i % keep_experts``
    :param expert_keep_best: each expert DDPG saves the best of its noise-free evaluations every
        ``expert_eval_freq`` env steps and at the end (``n_eval_episodes`` episodes each), and the experts are ranked
        by that kept model's return (False: the final model, the paper's selection). It applies to the experts of
        the imitation and noisy settings (Batches 3 and 4) only: the behavioural DDPGs of the fixed and concurrent
        settings (Batches 1 and 2) stay the paper's, their data every transition they experienced.
    :param expert_eval_freq: env steps between those evaluations (5000)
    :param expert_algo: what the experts of Batches 3 and 4 train: ``"ddpg"`` (the paper's DDPG) or ``"td3"``
        (SB3's TD3 with the TD3 paper's settings, :func:`~sb3_bcq.datasets.behavioral.make_expert_td3`: a stated
        deviation where DDPG's experts stay weak in the scale's budget). Batches 1 and 2 are always DDPG's
    :param expert_first_seed: seed of the first expert, apart from the grid's seeds so that no expert replays a
        behavioural run
    :param imitation_size: Batch 3 transitions (1M)
    :param noisy_size: Batch 4 transitions (100k)
    :param random_size: Appendix B transitions (5000)
    :param iterations: gradient steps of every offline run (300k)
    :param concurrent_steps: env steps of the concurrent setting, one iteration each (300k, see the module docstring)
    :param eval_freq: evaluate every this many iterations (5000, Appendix C)
    :param n_eval_episodes: episodes per evaluation (10, Appendix C)
    :param value_freq: value estimates every this many iterations (2500, Appendix C)
    :param value_batch_size: pairs per value estimate (100, Appendix C)
    :param true_value_freq: true value every this many iterations (and at the last one); 0: never
    :param n_true_value_pairs: buffer pairs per true value (100, Appendix C)
    :param true_value_max_steps: cut each true-value rollout after this many steps (None: to the episode's end)
    :param eval_deterministic: the learners' ``predict`` flag in evaluations and true values (None: the paper's
        acting, fresh latents at each step for BCQ and VAE-BC, deterministic for the others; True: BCQ's fixed
        latents, what SB3's ``EvalCallback`` uses by default)
    :param checkpoint_freq: checkpoint the behavioural DDPGs every this many env steps (0: never)
    :param net_arch: hidden sizes of every network (None: the zoo configs', Figure 6's 400-300)
    :param learning_starts: uniform warm-up steps of the behavioural DDPGs (None: Appendix D's per env)
    :param description: one line on what the scale is for
    """

    name: str
    n_seeds: int = PAPER_SEEDS
    behavioral_steps: int = 1_000_000
    expert_steps: int = 1_000_000
    n_experts: int = 15
    keep_experts: int = 5
    expert_keep_best: bool = False
    expert_eval_freq: int = PAPER_EVAL_FREQ
    expert_algo: str = "ddpg"
    expert_first_seed: int = 1_000
    imitation_size: int = 1_000_000
    noisy_size: int = 100_000
    random_size: int = 5_000
    iterations: int = 300_000
    concurrent_steps: int = 300_000
    eval_freq: int = PAPER_EVAL_FREQ
    n_eval_episodes: int = PAPER_EVAL_EPISODES
    value_freq: int = PAPER_VALUE_FREQ
    value_batch_size: int = PAPER_VALUE_BATCH
    true_value_freq: int = 25_000
    n_true_value_pairs: int = PAPER_TRUE_VALUE_PAIRS
    true_value_max_steps: int | None = None
    eval_deterministic: bool | None = None
    checkpoint_freq: int = 50_000
    net_arch: tuple[int, ...] | None = None
    learning_starts: int | None = None
    description: str = ""

    def __post_init__(self) -> None:
        positive = (
            "n_seeds",
            "behavioral_steps",
            "expert_steps",
            "n_experts",
            "keep_experts",
            "expert_eval_freq",
            "imitation_size",
            "noisy_size",
            "random_size",
            "iterations",
            "concurrent_steps",
            "n_eval_episodes",
            "value_batch_size",
            "n_true_value_pairs",
        )
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"scale {self.name!r}: {name} must be a positive integer, got {value!r}")
        for name in ("eval_freq", "value_freq", "true_value_freq", "checkpoint_freq", "expert_first_seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(
                    f"scale {self.name!r}: {name} must be a non-negative integer (0: never), got {value!r}"
                )
        if not isinstance(self.expert_keep_best, bool):
            raise ValueError(
                f"scale {self.name!r}: expert_keep_best must be true or false, got {self.expert_keep_best!r}"
            )
        if self.expert_algo not in BEHAVIORAL_ALGOS:
            raise ValueError(
                f"scale {self.name!r}: expert_algo must be one of {', '.join(BEHAVIORAL_ALGOS)}, "
                f"got {self.expert_algo!r}"
            )
        if self.keep_experts > self.n_experts:
            raise ValueError(f"scale {self.name!r}: cannot keep {self.keep_experts} of {self.n_experts} experts")
        if self.true_value_max_steps is not None and self.true_value_max_steps <= 0:
            raise ValueError(f"scale {self.name!r}: true_value_max_steps must be positive or None")
        if self.net_arch is not None:
            object.__setattr__(self, "net_arch", tuple(int(size) for size in self.net_arch))
            if not self.net_arch or min(self.net_arch) <= 0:
                raise ValueError(f"scale {self.name!r}: net_arch must be positive layer sizes, got {self.net_arch}")

    def replace(self, **overrides: Any) -> Scale:
        """
        :param overrides: fields to change
        :return: a copy with those fields changed (its name marks it as changed)
        """
        fields = {field.name for field in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            close = {name: difflib.get_close_matches(name, sorted(fields), n=1) for name in unknown}
            hints = ", ".join(
                f"{name!r}" + (f" (did you mean {close[name][0]!r}?)" if close[name] else "") for name in unknown
            )
            raise ValueError(f"unknown scale field(s) {hints}; fields: {', '.join(sorted(fields))}")
        if not overrides:
            return self
        name = overrides.pop("name", None) or f"{self.name}+overrides"
        return dataclasses.replace(self, name=name, **overrides)

    def to_json(self) -> dict[str, Any]:
        """:return: the fields as JSON types"""
        record = dataclasses.asdict(self)
        record["net_arch"] = None if self.net_arch is None else list(self.net_arch)
        return record


_SMALL = Scale(
    name="small",
    n_seeds=3,
    behavioral_steps=100_000,
    expert_steps=200_000,
    n_experts=4,
    keep_experts=3,
    expert_keep_best=True,
    expert_eval_freq=5_000,
    expert_algo="td3",
    imitation_size=100_000,
    noisy_size=100_000,
    iterations=25_000,
    concurrent_steps=25_000,
    true_value_freq=10_000,
    checkpoint_freq=10_000,
    description="100k-transition buffers, 25k iterations, 3 seeds: four Hopper-v5 settings in ~6.3 h on 2 cores",
)

SCALES: dict[str, Scale] = {
    "paper": Scale(name="paper", description="Appendix C's sizes: 1M-transition buffers, 300k iterations, 5 seeds"),
    "small": _SMALL,
    # small's data (the same data tasks: a finished small grid's data/ is reused), longer training.
    "medium": dataclasses.replace(
        _SMALL,
        name="medium",
        iterations=45_000,
        concurrent_steps=45_000,
        true_value_freq=15_000,
        description="small's data, 45k iterations, 3 seeds: one Hopper-v5 setting in <= 3 h on 2 cores",
    ),
    "tiny": Scale(
        name="tiny",
        n_seeds=1,
        behavioral_steps=300,
        expert_steps=300,
        n_experts=2,
        keep_experts=1,
        imitation_size=300,
        noisy_size=300,
        random_size=400,
        iterations=200,
        concurrent_steps=300,
        eval_freq=100,
        n_eval_episodes=2,
        value_freq=50,
        value_batch_size=32,
        true_value_freq=100,
        n_true_value_pairs=8,
        checkpoint_freq=0,
        net_arch=(32, 32),
        learning_starts=100,
        description="seconds-long runs for the tests (Pendulum-v1, InvertedPendulum-v5)",
    ),
}
"""The named scales."""


def get_scale(name: str | Scale, overrides: dict[str, Any] | None = None) -> Scale:
    """
    :param name: a scale name (``tiny``, ``small``, ``medium``, ``paper``) or a :class:`Scale`
    :param overrides: fields to change
    :return: the scale
    """
    if isinstance(name, Scale):
        scale = name
    elif name in SCALES:
        scale = SCALES[name]
    else:
        raise ValueError(f"unknown scale {name!r}; named scales: {', '.join(SCALES)}")
    return scale.replace(**dict(overrides or {}))


def _protocol_seconds(algo: str, scale: Scale, iterations: int) -> float:
    """Evaluations and true values of one run (value estimates are one small forward pass: negligible)."""
    act = ACT_SECONDS.get(algo, ACT_SECONDS["default"])
    rollout = ROLLOUT_SECONDS.get(algo, ROLLOUT_SECONDS["default"])
    steps = ASSUMED_EPISODE_STEPS
    # The protocol records every `freq` iterations and after the last one (ProtocolCallback._due): ceil(I / freq).
    evaluations = -(-iterations // scale.eval_freq) if scale.eval_freq else 0
    seconds = evaluations * scale.n_eval_episodes * steps * act
    if scale.true_value_freq and algo not in ("bc", "vae_bc"):
        true_values = -(-iterations // scale.true_value_freq)
        horizon = min(steps, scale.true_value_max_steps or steps)
        seconds += true_values * scale.n_true_value_pairs * horizon * rollout
    return seconds


def _expert_selection_seconds(scale: Scale) -> float:
    """``expert_keep_best``'s evaluations of one expert, at the collection rate (a DDPG acting in the env)."""
    if not scale.expert_keep_best:
        return 0.0
    evaluations = scale.expert_steps // scale.expert_eval_freq
    return evaluations * scale.n_eval_episodes * ASSUMED_EPISODE_STEPS / RATES["collect"]


def estimate_seconds(kind: str, scale: Scale, algo: str | None = None) -> float:
    """
    A rough single-core estimate of one grid task, from :data:`RATES` (see the module docstring).

    :param kind: the task kind (``train``, ``concurrent``, ``fixed_data``, ``expert``, ``experts``,
        ``imitation_data``, ``noisy_data``, ``random_data``)
    :param scale: the grid's scale
    :param algo: the algorithm of a ``train`` or ``concurrent`` task
    :return: seconds
    """
    behavioral = RATES["behavioral"]
    if kind in ("train", "author_train"):
        assert algo is not None
        return scale.iterations / RATES.get(algo, RATES["bcq"]) + _protocol_seconds(algo, scale, scale.iterations)
    if kind == "concurrent":
        assert algo is not None
        steps = scale.concurrent_steps
        return steps / RATES.get(algo, RATES["bcq"]) + steps / behavioral + _protocol_seconds(algo, scale, steps)
    if kind == "fixed_data":
        return scale.behavioral_steps / behavioral
    if kind == "expert":
        return scale.expert_steps / behavioral + _expert_selection_seconds(scale)
    if kind == "imitation_data":
        return scale.imitation_size / RATES["collect"]
    if kind == "noisy_data":
        return scale.noisy_size / RATES["collect"]
    if kind == "random_data":
        return scale.random_size / RATES["collect"]
    return 1.0


__all__ = ["RATES", "SCALES", "Scale", "estimate_seconds", "get_scale"]
