"""One training iteration captured as a CUDA graph and replayed, so that launch overhead does not dominate at
batch 100 (issue 7's GPU lever).

A BCQ iteration is a few hundred small kernels (four forward/backward passes, four fused Adam steps, a soft
target update); at batch 100 a GPU finishes each faster than Python can launch it. Captured once, the whole
iteration is replayed with one launch. What the capture needs from the step it records:

- no host reads: non-finite losses are refused on the device (``OfflineAlgorithm._use_deferred_checks``);
- fused, capturable optimizers, whose step counters live on the device;
- a constant learning rate, since the rate is baked into the captured optimizer kernels;
- static inputs: the mini-batch indices are drawn outside the graph, from the dataset's own generator into a
  fixed tensor, so a captured run draws the same batches as an eager one; the rows are gathered inside it.

The dataset tensor must not move after capture: a buffer that grows (the concurrent setting) is re-packed into new
storage, so the graph is then dropped and training continues eagerly.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch as th
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples

from sb3_bcq.common.buffers import TensorDataset
from sb3_bcq.common.utils import require_fused

# Eager iterations on a side stream before the capture, as CUDA graphs require: they allocate the optimizers'
# state and the libraries' workspaces outside the graph's memory pool. They are real training steps.
WARMUP_STEPS = 3


class CapturedStep:
    """
    Replays one training iteration, ``step(batch) -> losses``, as a CUDA graph.

    :param step: the iteration; it trains on ``batch`` and returns its losses as one 1-d tensor
    :param dataset: the dataset the batches come from
    :param batch_size: the mini-batch size
    :param optimizers: the optimizers ``step`` steps (fused Adam, made capturable here)
    """

    def __init__(
        self,
        step: Callable[[ReplayBufferSamples | DictReplayBufferSamples], th.Tensor],
        dataset: TensorDataset,
        batch_size: int,
        optimizers: Sequence[th.optim.Optimizer],
    ) -> None:
        if dataset.device.type != "cuda":
            raise ValueError(f"CUDA graphs need a CUDA device, the dataset is on {dataset.device}")
        require_fused(optimizers, "CUDA graphs")
        for optimizer in optimizers:
            for group in optimizer.param_groups:
                group["capturable"] = True
        self.step = step
        self.dataset = dataset
        self.batch_size = batch_size
        self.index = th.zeros(batch_size, dtype=th.long, device=dataset.device)
        self._storage = (dataset.data.data_ptr(), dataset.data.shape)
        self._warmed_up = 0
        self.graph: th.cuda.CUDAGraph | None = None
        self.output: th.Tensor | None = None

    def matches(self, dataset: TensorDataset, batch_size: int) -> bool:
        """Whether the captured graph still reads ``dataset``'s current storage with this batch size."""
        return (
            dataset is self.dataset
            and batch_size == self.batch_size
            and (dataset.data.data_ptr(), dataset.data.shape) == self._storage
        )

    def __call__(self) -> th.Tensor:
        """Run one iteration on a freshly drawn mini-batch; returns a copy of its losses."""
        self.dataset.draw(self.batch_size, out=self.index)
        if self.graph is None:
            if self._warmed_up < WARMUP_STEPS:
                return self._warmup()
            self._capture()
        assert self.graph is not None and self.output is not None
        self.graph.replay()
        return self.output.clone()

    def _warmup(self) -> th.Tensor:
        side = th.cuda.Stream(device=self.dataset.device)
        side.wait_stream(th.cuda.current_stream(self.dataset.device))
        with th.cuda.stream(side):
            losses = self.step(self.dataset.gather(self.index))
        th.cuda.current_stream(self.dataset.device).wait_stream(side)
        self._warmed_up += 1
        return losses

    def _capture(self) -> None:
        graph = th.cuda.CUDAGraph()
        with th.cuda.graph(graph):
            self.output = self.step(self.dataset.gather(self.index))
        # Capturing records the kernels without running them: the replay that follows is this iteration's work.
        self.graph = graph
