"""The paper's datasets (Section 3.2, Appendices B-D), collected by SB3's own ``DDPG``.

One function per kind (:mod:`sb3_bcq.datasets.kinds`), the paper's behavioural DDPG
(:mod:`sb3_bcq.datasets.behavioral`), dataset folders with provenance in SB3's pickle and a pickle-free format
(:mod:`sb3_bcq.datasets.io`), and simulator states for true values (:mod:`sb3_bcq.datasets.simstate`).
The command line is ``python -m sb3_bcq.datasets --help``.
"""

from sb3_bcq.datasets.behavioral import (
    GaussianNoise,
    LateActionCritic,
    PaperDDPGPolicy,
    make_behavioral_ddpg,
    paper_learning_starts,
)
from sb3_bcq.datasets.io import Dataset, convert, load_dataset, load_provenance, load_sim_states, write_dataset
from sb3_bcq.datasets.kinds import (
    ConcurrentObserver,
    available_learners,
    evaluate,
    load_expert,
    make_fixed,
    make_imitation,
    make_noisy_expert,
    make_random,
    register_learner,
    run_concurrent,
    train_behavioral,
    train_experts,
)
from sb3_bcq.datasets.simstate import SimStateRecorder, SimStates, restore

__all__ = [
    "ConcurrentObserver",
    "Dataset",
    "GaussianNoise",
    "LateActionCritic",
    "PaperDDPGPolicy",
    "SimStateRecorder",
    "SimStates",
    "available_learners",
    "convert",
    "evaluate",
    "load_dataset",
    "load_expert",
    "load_provenance",
    "load_sim_states",
    "make_behavioral_ddpg",
    "make_fixed",
    "make_imitation",
    "make_noisy_expert",
    "make_random",
    "paper_learning_starts",
    "register_learner",
    "restore",
    "run_concurrent",
    "train_behavioral",
    "train_experts",
    "write_dataset",
]
