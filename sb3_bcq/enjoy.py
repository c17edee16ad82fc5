"""``python -m sb3_bcq.enjoy``: rl_zoo3's enjoy for the package's algorithms.

rl_zoo3's own arguments and behaviour (it runs ``-n`` env steps, prints each episode's return and length and their
means, renders unless ``--no-render``), with the package's algorithms registered, ``--algo bcq`` and
``-f logs`` as defaults (rl_zoo3's ``rl-trained-agents`` would download from the Hugging Face hub), and
``--env-kwargs`` values read as literals rather than ``eval()``-ed.

The model is loaded with no env and no dataset: the offline algorithms allocate no replay buffer when loaded (rl_zoo3
passes ``buffer_size=1`` only to the off-policy algorithms it knows, which includes ``ddpg``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import rl_zoo3.enjoy

from sb3_bcq.zoo import SafeStoreDict, register, replaced


def main(argv: Sequence[str] | None = None) -> None:
    """
    Run rl_zoo3's enjoy with the package's algorithms.

    :param argv: the arguments (default: ``sys.argv[1:]``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    register()
    # Defaults first: argparse keeps the last occurrence, so the user's own values win.
    zoo_argv = ["--algo", "bcq", "-f", "logs", *argv]
    with (
        replaced(rl_zoo3.enjoy, "StoreDict", SafeStoreDict),
        replaced(sys, "argv", ["python -m sb3_bcq.enjoy", *zoo_argv]),
    ):
        rl_zoo3.enjoy.enjoy()


__all__ = ["main"]

if __name__ == "__main__":
    main()
