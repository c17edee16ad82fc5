from sb3_bcq.common.buffers import (
    DatasetError,
    LoadedDataset,
    TensorDataset,
    load_buffer,
    load_npz,
    read_dataset,
    save_npz,
)
from sb3_bcq.common.offline import OfflineAlgorithm
from sb3_bcq.common.policies import OfflinePolicy

__all__ = [
    "DatasetError",
    "LoadedDataset",
    "OfflineAlgorithm",
    "OfflinePolicy",
    "TensorDataset",
    "load_buffer",
    "load_npz",
    "read_dataset",
    "save_npz",
]
