from sb3_bcq.common.buffers import DatasetError, TensorDataset, load_buffer, load_npz, save_npz
from sb3_bcq.common.offline import OfflineAlgorithm

__all__ = ["DatasetError", "OfflineAlgorithm", "TensorDataset", "load_buffer", "load_npz", "save_npz"]
