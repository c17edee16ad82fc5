"""Progress bars: every long loop of the package shows SB3's bar (tqdm's rich one), without tqdm's notice that it
is experimental, which would otherwise print at every bar."""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from typing import Any

from stable_baselines3.common.callbacks import ProgressBarCallback
from tqdm import TqdmExperimentalWarning
from tqdm.rich import tqdm


def progress(iterable: Iterable[Any] | None = None, **kwargs: Any) -> tqdm:
    """
    tqdm's rich bar, as SB3's ``progress_bar=True`` shows it.

    :param iterable: what to iterate over (None: update the bar by hand)
    :param kwargs: tqdm's arguments (``total``, ``desc``, ``disable``, ``unit``...)
    :return: the bar
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TqdmExperimentalWarning)
        return tqdm(iterable, **kwargs)


class ProgressBar(ProgressBarCallback):
    """SB3's progress bar callback, made with :func:`progress`."""

    def _on_training_start(self) -> None:
        # Time steps done by an earlier learn() are not this run's.
        self.pbar = progress(total=self.locals["total_timesteps"] - self.model.num_timesteps)


class GradientStepProgressBar(ProgressBar):
    """SB3's progress bar advanced by one per gradient step, with or without an env (offline training)."""

    def _on_step(self) -> bool:
        self.pbar.update(1)
        return True
