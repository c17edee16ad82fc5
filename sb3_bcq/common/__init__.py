from sb3_bcq.common.buffers import DatasetError, TensorDataset, load_buffer, load_npz, save_npz
from sb3_bcq.common.offline import OfflineAlgorithm
from sb3_bcq.common.policies import OfflinePolicy

__all__ = ["DatasetError", "OfflineAlgorithm", "OfflinePolicy", "TensorDataset", "load_buffer", "load_npz", "save_npz"]
