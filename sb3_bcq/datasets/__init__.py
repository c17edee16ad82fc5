"""The paper's datasets (Section 3.2, Appendices B-D), collected by SB3's own ``DDPG``.

One module per job: the paper's behavioural DDPG and its settings (:mod:`sb3_bcq.datasets.behavioral`), its resumable
training run (:mod:`sb3_bcq.datasets.behavioral_run`), one trained agent saved (:mod:`sb3_bcq.datasets.training`),
Batch 3's experts (:mod:`sb3_bcq.datasets.experts`), the datasets a fixed policy collects (imitation, noisy
expert, random: :mod:`sb3_bcq.datasets.collected`), the fixed buffer (:mod:`sb3_bcq.datasets.fixed`), the
concurrent run (:mod:`sb3_bcq.datasets.concurrent`), Discrete BCQ's batches collected by SB3's DQN
(:mod:`sb3_bcq.datasets.discrete`), dataset folders with provenance in SB3's pickle and a
pickle-free format (:mod:`sb3_bcq.datasets.io`), simulator states for true values
(:mod:`sb3_bcq.datasets.simstate`), a dataset's newest transitions as a dataset
(:mod:`sb3_bcq.datasets.subset`), and data from elsewhere: logged arrays (:mod:`sb3_bcq.datasets.arrays`), Minari
in and out (:mod:`sb3_bcq.datasets.minari`), D4RL's HDF5 files (:mod:`sb3_bcq.datasets.d4rl`) and reference scores
(:mod:`sb3_bcq.datasets.imported`). The command line is ``python -m sb3_bcq.datasets --help``.
"""

from sb3_bcq.common.evaluation import ReferenceScores, evaluate
from sb3_bcq.datasets.arrays import from_arrays, import_npz
from sb3_bcq.datasets.behavioral import (
    GaussianNoise,
    LateActionCritic,
    PaperDDPGPolicy,
    make_behavioral_ddpg,
    make_expert_td3,
    paper_learning_starts,
)
from sb3_bcq.datasets.collected import make_imitation, make_noisy_expert, make_random
from sb3_bcq.datasets.concurrent import ConcurrentObserver, OfflineLearner, run_concurrent
from sb3_bcq.datasets.d4rl import load_d4rl
from sb3_bcq.datasets.discrete import make_discrete, train_behavioral_dqn
from sb3_bcq.datasets.experts import load_expert, train_experts
from sb3_bcq.datasets.fixed import make_fixed
from sb3_bcq.datasets.imported import add_reference_scores, reference_scores
from sb3_bcq.datasets.io import Dataset, convert, load_dataset, load_provenance, load_sim_states, write_dataset
from sb3_bcq.datasets.minari import export_minari, load_minari
from sb3_bcq.datasets.simstate import SimStateRecorder, SimStates, restore
from sb3_bcq.datasets.subset import take_last
from sb3_bcq.datasets.training import train_behavioral

__all__ = [
    "ConcurrentObserver",
    "Dataset",
    "GaussianNoise",
    "LateActionCritic",
    "OfflineLearner",
    "PaperDDPGPolicy",
    "ReferenceScores",
    "SimStateRecorder",
    "SimStates",
    "add_reference_scores",
    "convert",
    "evaluate",
    "export_minari",
    "from_arrays",
    "import_npz",
    "load_d4rl",
    "load_dataset",
    "load_expert",
    "load_minari",
    "load_provenance",
    "load_sim_states",
    "make_behavioral_ddpg",
    "make_discrete",
    "make_expert_td3",
    "make_fixed",
    "make_imitation",
    "make_noisy_expert",
    "make_random",
    "paper_learning_starts",
    "reference_scores",
    "restore",
    "run_concurrent",
    "take_last",
    "train_behavioral",
    "train_behavioral_dqn",
    "train_experts",
    "write_dataset",
]
