"""Batch 1, the fixed buffer (Section 3.2, Appendix C): every transition of a DDPG trained with N(0, 0.5) noise."""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_bcq.common.arguments import positive_int, random_seed
from sb3_bcq.common.files import claimed_output
from sb3_bcq.datasets.behavioral import BehavioralSettings
from sb3_bcq.datasets.behavioral_run import DEFAULT_CHECKPOINT_FREQ, BehavioralRun, as_callbacks, run_config
from sb3_bcq.datasets.io import MODEL_NAME, PROVENANCE_NAME, DatasetResult, write_dataset

PAPER_FIXED_STD = 0.5  # Batch 1: "large amounts of Gaussian noise, N(0, 0.5)"


def make_fixed(
    env_id: str,
    steps: int,
    out: str | os.PathLike,
    seed: int = 0,
    exploration_std: float = PAPER_FIXED_STD,
    paper: bool = True,
    learning_starts: int | None = None,
    net_arch: list[int] | None = None,
    checkpoint_freq: int = DEFAULT_CHECKPOINT_FREQ,
    resume: bool = True,
    overwrite: bool = False,
    progress_bar: bool = True,
    callback: MaybeCallback = None,
    device: str = "cpu",
    ddpg_kwargs: dict[str, Any] | None = None,
) -> DatasetResult:
    """
    Batch 1 (fixed buffer): train a DDPG for ``steps`` steps with N(0, 0.5) exploration noise and keep every
    transition it experienced: its own SB3 replay buffer (``buffer_size = steps``, nothing overwritten) is the
    dataset, the trained DDPG is saved with it.

    Training checkpoints into ``<out>.partial/`` every ``checkpoint_freq`` steps, at an episode boundary; calling
    again with the same settings resumes from there. The folder is written only at the end, atomically.

    :param env_id: gymnasium id
    :param steps: env steps = transitions (1M)
    :param out: the dataset folder
    :param seed: seed of the DDPG, the env and the noise
    :param exploration_std: σ of the exploration noise (0.5, Batch 1)
    :param paper: Appendix D's DDPG (True) or SB3's stock settings
    :param learning_starts: uniformly random warm-up steps (None: 10k HalfCheetah, 1k otherwise)
    :param net_arch: hidden sizes (None: 400-300)
    :param checkpoint_freq: checkpoint every this many steps into ``<out>.partial`` (0: never)
    :param resume: resume from a checkpoint of the same settings (False: start over)
    :param overwrite: replace an existing folder
    :param progress_bar: show SB3's progress bar
    :param callback: further SB3 callbacks for ``learn``
    :param device: torch device
    :param ddpg_kwargs: further ``DDPG`` arguments
    :return: the dataset, with the trained DDPG
    """
    steps, seed, out = positive_int("steps", steps), random_seed("seed", seed), pathlib.Path(out)
    # buffer_size = steps: the dataset is every transition, none overwritten.
    behavioral = BehavioralSettings(
        buffer_size=steps,
        exploration_std=exploration_std,
        paper=paper,
        learning_starts=learning_starts,
        net_arch=net_arch,
        ddpg_kwargs=ddpg_kwargs,
    )
    config = run_config(env_id, behavioral, kind="fixed", steps=steps, seed=seed)
    with claimed_output(out, overwrite, folder=True):
        run = BehavioralRun(out, config, behavioral, checkpoint_freq=checkpoint_freq, resume=resume, device=device)
        run.setup()
        run.learn(as_callbacks(callback), progress_bar)
        provenance = {
            "env_id": env_id,
            "kind": "fixed",
            "paper": "Batch 1 (fixed buffer), Section 3.2 and Appendix C",
            "noise": run.noise_record(),
            "seeds": {"seed": seed},
            "behavioral": {**run.behavioral_record(), "file": MODEL_NAME},
            "sim_state": run.spec.to_json(),
        }
        # A scratch copy in the checkpoint folder, which write_dataset copies into the dataset it builds.
        model_file = run.partial / MODEL_NAME
        run.partial.mkdir(parents=True, exist_ok=True)  # a run without checkpoints has not made it yet
        run.model.save(model_file)
        buffer = run.replay_buffer
        write_dataset(out, buffer, provenance, run.extras(), overwrite=overwrite, model_file=model_file)
        run.finish()
    return DatasetResult(out, json.loads((out / PROVENANCE_NAME).read_text()), run.model)
